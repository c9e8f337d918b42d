"""Shared pieces of the training tests (this module holds no tests itself): real shards, small jobs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from lap.config import Params, deep_merge
from lap.train import driver
from lap.train.job import TrainJob
from tests.helpers.shards import cached_build

FAST_TRAIN = {
    "executor": "local",
    "num_steps": 4,
    "log_every": 1,
    "val_every": None,
    "val_batches": 1,
    "checkpoint_every": 2,
    "micro_batch_size": 4,
    "global_batch_size": 8,
    "num_threads": 1,
    "optim": {"lr": 1e-3, "warmup_steps": 2},
    "ema": {"start_step": 2, "decay": 0.5},
}
"""A few steps of the tiny preset on the fixture shards, at world size 1."""


def built_shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Shards built once per session from generated sim-like sources (tests/helpers/shards.py)."""
    _, out, _ = cached_build(tmp_path_factory)
    return out / "shards"


def make_params(root: Path, shards: Path, *, tracking_uri: str | None = None, **sections: Any) -> Params:
    """Params with the fixture shards, checkpoints under root/runs and (optionally) MLflow at tracking_uri."""
    train = deep_merge(FAST_TRAIN, {"shards_dir": str(shards), "ray": {"storage_path": str(root / "runs")}})
    raw: dict[str, Any] = {
        "tracking": {"enabled": tracking_uri is not None, "uri": tracking_uri, "log_system_metrics": False},
        "pretrain": train,
        "finetune": deep_merge(train, {"num_episodes": [2]}),
    }
    return Params.model_validate(deep_merge(raw, sections))


def make_job(root: Path, shards: Path, method: str = "lap", **pretrain: Any) -> TrainJob:
    params = make_params(root, shards, pretrain=pretrain)
    return driver.pretrain_job(params, method, base_dir=root)
