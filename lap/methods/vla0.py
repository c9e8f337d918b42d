"""VLA-0: no expert; the VLM writes the chunk as H x D integers, and the policy's chunk is that greedy answer
decoded (NaN rows where it does not decode: the policy then holds).

Legend: B batch, H action horizon, D action dim (7).
"""

from __future__ import annotations

import contextlib
from typing import Any

import numpy as np

from lap.language_action.prompt import clean_instruction
from lap.language_action.targets import TargetFormat, check_chunk
from lap.methods.method import Method, TargetInputs
from lap.types import ACTION_DIM, Batch, LASample, Tokenizer


class Vla0Digits(TargetFormat):
    """H x D normalized actions as H*D integers round((a + 1) / 2 * bins), space separated."""

    name, kind = "vla0", "text"

    REFERENCE_MAX_TOKEN_LEN = 390
    """The reference's vla0_replicated max_token_len (language_action.convention: reference)."""

    def __init__(
        self, *, horizon: int = 10, dim: int = ACTION_DIM, bins: int = 1000, convention: str = "exact"
    ) -> None:
        self.horizon, self.dim, self.bins, self.convention = horizon, dim, bins, convention

    def prompt(self, instruction: str, frame: str = "base", state_tokens: str | None = None) -> str:
        """No state and no frame: the VLA-0 prompt names only the output format and the task.

        convention "reference": the reference's wording (prompt_utils/prompt.py VLA0_CHUNKED_PROMPT_FORMAT)."""
        n = self.horizon * self.dim
        tail = (
            f"representing the {self.horizon} timesteps sequentially. "
            "Provide only space-separated numbers. Nothing else."
            if self.convention == "reference"
            else "timestep after timestep, separated by spaces. Nothing else."
        )
        head = (
            f"Analyze the input image and predict robot actions for the next {self.horizon} timesteps. "
            f"Each action has {self.dim} dimensions. Output a single sequence of {n} integers "
            f"(0-{self.bins} each), {tail}"
        )
        return f"{head}\nTask: {clean_instruction(instruction, self.convention)}\n"

    def encode(self, chunk: np.ndarray) -> str:
        chunk = np.clip(check_chunk(chunk, self.horizon, self.dim, "vla0"), -1.0, 1.0)
        return " ".join(map(str, np.rint((chunk + 1.0) / 2.0 * self.bins).astype(np.int64).ravel().tolist()))

    def target_text(self, sample: LASample) -> str:
        """The first `horizon` steps of the sample's normalized chunk."""
        if sample.actions.shape[0] < self.horizon:
            raise ValueError(
                f"vla0: sample {sample.dataset}/{sample.episode_id}/t={sample.t} has a chunk of "
                f"{sample.actions.shape[0]} steps, need {self.horizon}"
            )
        return self.encode(sample.actions[: self.horizon])

    def decode_text(self, text: str) -> np.ndarray:
        """[H, D] normalized chunk from exactly H*D integers in [0, bins]."""
        parts = text.split()
        n = self.horizon * self.dim
        if len(parts) != n:
            raise ValueError(f"vla0 text: expected {n} integers, got {len(parts)} in {text[:80]!r}")
        bad = [p for p in parts if not (p.isascii() and p.isdigit()) or int(p) > self.bins]
        if bad:
            raise ValueError(f"vla0 text: {bad[0]!r} is not an integer in [0, {self.bins}]")
        return np.array([int(p) for p in parts], dtype=np.float64).reshape(self.horizon, self.dim) / self.bins * 2 - 1


def answer_chunks(
    model: Any, tokenizer: Tokenizer, batch: Batch, fmt: TargetFormat
) -> tuple[np.ndarray, dict[int, str]]:
    """Greedy answers decoded as normalized chunks [B, H, D]; NaN rows where an answer is not H x D integers."""
    assert isinstance(fmt, Vla0Digits)
    ids = model.generate(batch, max_new_tokens=model.config.max_token_len).cpu().tolist()
    texts = {b: tokenizer.decode(row).strip() for b, row in enumerate(ids)}
    chunks = np.full((len(ids), fmt.horizon, fmt.dim), np.nan)
    for b, text in texts.items():
        with contextlib.suppress(ValueError):  # the policy reports it (text_error) and answers with a hold
            chunks[b] = fmt.decode_text(text)
    return chunks, texts


def _target(inputs: TargetInputs) -> Vla0Digits:
    convention = inputs.lang.convention if inputs.lang is not None else "exact"
    return Vla0Digits(horizon=inputs.horizon, dim=inputs.dim, convention=convention)


METHOD = Method(
    name="vla0",
    summary="VLM only, digit targets decoded autoregressively",
    vlm_target="text",
    has_expert=False,
    answer_tokens=300,
    make_target=_target,
    answer_chunks=answer_chunks,
    # 4-step chunks (the actions closed loop executes per query) and 256 text tokens: the reference's 10 steps
    # make a longer sequence and slower steps; lambda 0.6 as the paper's replicated baselines.
    pretrain_overrides={"action_horizon": 4, "max_token_len": 256, "language_loss_weight": 0.6},
    # vla0_replicated: its 10-step chunk and the 390 tokens of its 10 x 7 integers and prompt.
    reference_overrides={
        "action_horizon": 10,
        "max_token_len": Vla0Digits.REFERENCE_MAX_TOKEN_LEN,
        "language_loss_weight": 0.6,
    },
)
