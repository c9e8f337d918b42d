"""The tokenizers the shards stage fits on its training rows: FAST (pi05_fast) and the BPE text tokenizer."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from lap.data.config import DataConfig, ShardsConfig
from lap.data.shard_files import iter_rows
from lap.files import sha256_file
from lap.methods.pi05_fast import FastTokens
from lap.methods.vla0 import Vla0Digits
from lap.types import ACTION_DIM

TokenizerTrainer = Callable[[Iterable[str], int, int], Any]
"""(texts, vocab_size, num_reserved) -> a tokenizer with save(directory) (lap.model.tokenizer.train_tokenizer)."""


def bpe_trainer(cfg: ShardsConfig) -> TokenizerTrainer:
    """The byte-level BPE trainer of the shards' text tokenizer, splitting digits as cfg.text_split_digits says."""

    def train(texts: Iterable[str], vocab_size: int, num_reserved: int) -> Any:
        from lap.model.tokenizer import train_tokenizer  # lazy: `tokenizers` is only needed when one is trained

        return train_tokenizer(texts, vocab_size, num_reserved=num_reserved, split_digits=cfg.text_split_digits)

    return train


def fit_fast(out_dir: Path, files: list[dict[str, Any]], data: DataConfig, cfg: ShardsConfig) -> FastTokens:
    """FAST fitted on the first fast_fit_rows training chunks (robot rows)."""
    rows = iter_rows(out_dir, files, ["actions", "is_vqa"], cfg.fast_fit_rows)
    chunks = [
        np.asarray(r["actions"], np.float64).reshape(data.action_horizon, ACTION_DIM) for r in rows if not r["is_vqa"]
    ]
    fast = FastTokens(horizon=data.action_horizon, dim=ACTION_DIM, scale=cfg.fast_scale, vocab_size=cfg.fast_vocab_size)
    return fast.fit(chunks)


def training_texts(out_dir: Path, files: list[dict[str, Any]], data: DataConfig, cfg: ShardsConfig) -> Iterator[str]:
    """Prompts and targets of the first text_fit_rows training rows; every 8th robot row also in VLA-0 form."""
    vla0 = Vla0Digits(horizon=min(10, data.action_horizon))
    columns = ["prompt", "target_text", "instruction", "actions", "is_vqa"]
    for i, row in enumerate(iter_rows(out_dir, files, columns, cfg.text_fit_rows)):
        yield row["prompt"]
        yield row["target_text"]
        if i % 8 == 0 and not row["is_vqa"]:
            chunk = np.asarray(row["actions"], np.float64).reshape(data.action_horizon, ACTION_DIM)
            yield vla0.prompt(row["instruction"])
            yield vla0.encode(chunk[: vla0.horizon])


def save_tokenizers(
    out: Path, files: list[dict[str, Any]], data: DataConfig, cfg: ShardsConfig, trainer: TokenizerTrainer | None
) -> dict[str, Any]:
    record: dict[str, Any] = {}
    fast_dir = fit_fast(out, files, data, cfg).save(out / "tokenizers" / "fast")
    record["fast"] = {
        "dir": "tokenizers/fast",
        "vocab_size": cfg.fast_vocab_size,
        "scale": cfg.fast_scale,
        "sha256": sha256_file(fast_dir / "tokenizer.json"),
    }
    if trainer is not None:
        reserved = 128 + cfg.fast_vocab_size
        text = trainer(training_texts(out, files, data, cfg), cfg.text_vocab_size, reserved)
        text.save(out / "tokenizers" / "text")
        record["text"] = {
            "dir": "tokenizers/text",
            "vocab_size": cfg.text_vocab_size,
            "num_reserved": reserved,
            "sha256": sha256_file(out / "tokenizers" / "text" / "tokenizer.json"),
        }
    return record
