"""What the VLM is taught for each model family: LAP text, VLA-0 digits, FAST tokens, or nothing (pi0).

Legend: H action horizon, D action dim (7).

The interface the loader uses (every format is a `TargetFormat`):

    fmt.name                                   "lap" | "vla0" | "fast" | "none"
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

import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Literal

import numpy as np
import scipy.fft
from tokenizers import Tokenizer, models, trainers

from lap.language_action.config import LanguageActionConfig
from lap.language_action.geometry import validate_finite
from lap.language_action.prompt import build_prompt, clean_instruction
from lap.language_action.text import parse_motion
from lap.types import ACTION_DIM, LASample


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


def _check_chunk(chunk: np.ndarray, horizon: int, dim: int, fmt: str) -> np.ndarray:
    chunk = validate_finite(chunk, name=f"{fmt} chunk")
    if chunk.shape != (horizon, dim):
        raise ValueError(f"{fmt} chunk: expected shape [{horizon}, {dim}], got {list(chunk.shape)}")
    return chunk


# --------------------------------------------------------------------------------------------------
# LAP and pi0
# --------------------------------------------------------------------------------------------------


class LapText(TargetFormat):
    """The language-action written when the shard was built (sample.target_text)."""

    name, kind = "lap", "text"

    def __init__(self, cfg: LanguageActionConfig | None = None) -> None:
        self.cfg = cfg or LanguageActionConfig()

    def target_text(self, sample: LASample) -> str:
        return sample.target_text

    def decode_text(self, text: str) -> np.ndarray:
        """[7] motion the text states (gripper NaN when the text has no gripper clause)."""
        t, r, g = parse_motion(text, cfg=self.cfg)
        return np.concatenate([t, r, [np.nan if g is None else g]])


class NoTarget(TargetFormat):
    """pi0: flow matching only; the prompt is still the LAP prompt (as the reference's pi0_replicated)."""

    name, kind = "none", "none"


# --------------------------------------------------------------------------------------------------
# VLA-0: the chunk as integers
# --------------------------------------------------------------------------------------------------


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
        chunk = np.clip(_check_chunk(chunk, self.horizon, self.dim, "vla0"), -1.0, 1.0)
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


# --------------------------------------------------------------------------------------------------
# FAST: DCT along time, scale and round, BPE
# --------------------------------------------------------------------------------------------------

_FAST_CODEPOINT_BASE = 0x100  # integers are written as characters from here (no whitespace/control chars)


class FastTokens(TargetFormat):
    """FAST action tokens of a normalized [H, D] chunk.

    Encoding: DCT-II (orthonormal) along time for each dimension, multiply by `scale`, round to
    integers, flatten low frequencies first ([H, D] row-major), write each integer as one character,
    BPE-encode. For chunks in [-1, 1] every coefficient is within +-sqrt(H), so the integer alphabet is
    fixed by (H, scale) and every chunk is encodable. Decoding inverts each step exactly except the
    rounding, whose error (|delta| <= 0.5 / scale per coefficient) the orthonormal inverse DCT preserves
    in L2, hence per dimension ||err||_2 <= 0.5 sqrt(H) / scale: max |err| <= `max_error` and the RMS
    over the chunk <= 0.5 / scale.
    """

    name, kind = "fast", "ids"

    def __init__(self, *, horizon: int = 16, dim: int = ACTION_DIM, scale: float = 10.0, vocab_size: int = 1024):
        self.horizon, self.dim, self.scale, self.vocab_size = horizon, dim, float(scale), vocab_size
        self.max_coef = math.ceil(math.sqrt(horizon) * self.scale)
        if 2 * self.max_coef + 1 > vocab_size:
            raise ValueError(
                f"fast: vocab_size {vocab_size} is smaller than the integer alphabet ({2 * self.max_coef + 1} "
                f"symbols for horizon {horizon}, scale {scale:g})"
            )
        self._tokenizer: Tokenizer | None = None

    @property
    def max_error(self) -> float:
        """Bound on max |decode(encode(x)) - x| for chunks in [-1, 1]."""
        return 0.5 * math.sqrt(self.horizon) / self.scale

    def _symbols(self, chunk: np.ndarray) -> str:
        chunk = _check_chunk(chunk, self.horizon, self.dim, "fast")
        if np.abs(chunk).max() > 1.0:
            raise ValueError("fast chunk: expected normalized values in [-1, 1]")
        coef = np.rint(scipy.fft.dct(chunk, type=2, norm="ortho", axis=0) * self.scale).astype(np.int64)
        return "".join(map(chr, (coef.ravel() + self.max_coef + _FAST_CODEPOINT_BASE).tolist()))

    def fit(self, chunks: Iterable[np.ndarray]) -> FastTokens:
        """Train the BPE on training chunks ([H, D] each, or one [N, H, D] array)."""
        alphabet = [chr(_FAST_CODEPOINT_BASE + i) for i in range(2 * self.max_coef + 1)]
        trainer = trainers.BpeTrainer(
            vocab_size=self.vocab_size, initial_alphabet=alphabet, special_tokens=[], show_progress=False
        )
        tokenizer = Tokenizer(models.BPE())
        symbols = [self._symbols(c) for c in chunks]
        if not symbols:
            raise ValueError("fast: fit needs at least one chunk")
        tokenizer.train_from_iterator(symbols, trainer=trainer)
        self._tokenizer = tokenizer
        return self

    def _fitted(self) -> Tokenizer:
        if self._tokenizer is None:
            raise ValueError("fast: the tokenizer is not trained; call fit(chunks) or FastTokens.load(dir)")
        return self._tokenizer

    def encode(self, chunk: np.ndarray) -> list[int]:
        return self._fitted().encode(self._symbols(chunk)).ids

    def target_ids(self, chunk: np.ndarray) -> list[int]:
        return self.encode(chunk)

    def decode(self, ids: list[int], horizon: int | None = None, dim: int | None = None) -> np.ndarray:
        """[H, D] normalized chunk; raises ValueError on unknown ids or a wrong number of coefficients."""
        horizon, dim = horizon or self.horizon, dim or self.dim
        tok = self._fitted()
        pieces = [tok.id_to_token(int(i)) for i in ids]
        if None in pieces:
            raise ValueError(f"fast ids: {ids[pieces.index(None)]} is not in the vocabulary ({tok.get_vocab_size()})")
        coef = np.array([ord(ch) - _FAST_CODEPOINT_BASE - self.max_coef for ch in "".join(pieces)], dtype=np.float64)
        if coef.size != horizon * dim:
            raise ValueError(f"fast ids: decode to {coef.size} coefficients, expected {horizon} x {dim}")
        return scipy.fft.idct(coef.reshape(horizon, dim) / self.scale, type=2, norm="ortho", axis=0)

    def save(self, directory: str | Path) -> Path:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        self._fitted().save(str(directory / "tokenizer.json"))
        meta = {"horizon": self.horizon, "dim": self.dim, "scale": self.scale, "vocab_size": self.vocab_size}
        (directory / "fast.json").write_text(json.dumps(meta, indent=1))
        return directory

    @classmethod
    def load(cls, directory: str | Path) -> FastTokens:
        directory = Path(directory)
        for name in ("fast.json", "tokenizer.json"):
            if not (directory / name).is_file():
                raise ValueError(f"{directory}: not a saved FAST tokenizer (missing {name})")
        meta = json.loads((directory / "fast.json").read_text())
        out = cls(horizon=meta["horizon"], dim=meta["dim"], scale=meta["scale"], vocab_size=meta["vocab_size"])
        out._tokenizer = Tokenizer.from_file(str(directory / "tokenizer.json"))
        return out


def make_target_format(
    name: str, *, cfg: LanguageActionConfig | None = None, fast_dir: str | Path | None = None
) -> TargetFormat:
    """The format for a model family: "lap", "vla0", "fast" (loaded from fast_dir if given) or "none"."""
    if name == "lap":
        return LapText(cfg)
    if name == "vla0":
        return Vla0Digits()
    if name == "fast":
        return FastTokens.load(fast_dir) if fast_dir is not None else FastTokens()
    if name == "none":
        return NoTarget()
    raise ValueError(f"target format: expected 'lap', 'vla0', 'fast' or 'none', got {name!r}")
