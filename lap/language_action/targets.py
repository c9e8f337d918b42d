"""The interface of what the VLM is taught: a `TargetFormat`. Each method's own format lives in its module
(lap.methods.lap.LapText, lap.methods.vla0.Vla0Digits, lap.methods.pi05_fast.FastTokens,
lap.methods.pi0.NoTarget); lap.methods.registry.make_target_format builds the one of a method.

Legend: H action horizon, D action dim (7).

The interface the loader uses:

    fmt.name                                   the format's name (error messages)
    fmt.kind                                   "text": supervise fmt.target_text(sample)
                                               "ids":  supervise fmt.target_ids(chunk)
                                               "none": no VLM target (flow matching only)
    fmt.prompt(instruction, frame, state_tokens) -> str    the prompt this family is trained with
    fmt.target_text(sample: LASample) -> str   (kind "text")
    fmt.target_ids(chunk [H, D]) -> list[int]  (kind "ids"; chunk normalized to [-1, 1]; ids in
                                               [0, fmt.vocab_size), which the loader maps into the text
                                               tokenizer's reserved top ids)

Calling a method of another kind raises ValueError. Decoding model output back to actions:
`LapText.decode_text` -> motion [7], `Vla0Digits.decode_text` -> chunk [H, D], `FastTokens.decode`
-> chunk [H, D] (normalized; unnormalize with the checkpoint's stats).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from lap.language_action.geometry import validate_finite
from lap.language_action.prompt import build_prompt
from lap.types import LASample


class TargetFormat:
    """Base: the LAP prompt, and errors for the methods a format's kind does not have."""

    name: str = ""
    kind: Literal["text", "ids", "none"] = "none"

    def prompt(self, instruction: str, frame: str, state_tokens: str | None) -> str:
        return build_prompt(instruction, frame, state_tokens)

    def target_text(self, sample: LASample) -> str:
        raise ValueError(f"target format {self.name!r} (kind {self.kind!r}) has no text target")

    def target_ids(self, chunk: np.ndarray) -> list[int]:
        raise ValueError(f"target format {self.name!r} (kind {self.kind!r}) has no token-id target")


def check_chunk(chunk: np.ndarray, horizon: int, dim: int, fmt: str) -> np.ndarray:
    """`chunk`, finite and of shape [horizon, dim]; ValueError naming the format otherwise."""
    chunk = validate_finite(chunk, name=f"{fmt} chunk")
    if chunk.shape != (horizon, dim):
        raise ValueError(f"{fmt} chunk: expected shape [{horizon}, {dim}], got {list(chunk.shape)}")
    return chunk
