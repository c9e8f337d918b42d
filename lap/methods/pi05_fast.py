"""pi0.5 with FAST tokens: the VLM writes the chunk's FAST tokens (cross-entropy), the flow expert writes the
chunk, knowledge insulation on.

Legend: H action horizon, D action dim (7).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import scipy.fft
from tokenizers import Tokenizer, models, trainers

from lap.language_action.targets import TargetFormat, check_chunk
from lap.methods.method import Method, TargetInputs
from lap.types import ACTION_DIM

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
        chunk = check_chunk(chunk, self.horizon, self.dim, "fast")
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


def _target(inputs: TargetInputs) -> TargetFormat:
    """The checkpoint's own tokenizer when given, else the shards' (tokenizers/fast), else an untrained one."""
    if inputs.fast is not None:
        return inputs.fast
    if inputs.shards_dir is None:
        return FastTokens()
    return FastTokens.load(Path(inputs.shards_dir) / "tokenizers" / "fast")


METHOD = Method(
    name="pi05_fast",
    summary="FAST-token CE + expert + KI",
    vlm_target="ids",
    answer_tokens=64,
    make_target=_target,
    pretrain_overrides={"language_loss_weight": 0.6},  # lambda of the paper's replicated baselines
)
