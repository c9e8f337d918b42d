"""What a run reads from the shards directory: tokenizers, statistics, and its loaders.

Training reads the `train` split through the streaming loader (lap/data/loader.py) with this rank's
share and the saved position; an optimizer step takes `accumulation` micro-batches from it.
Validation reads each of `val` and `eval/<embodiment>` from its start, without augmentation.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from lap.config import LoaderConfig
from lap.data.collate import Collator
from lap.data.loader import LoaderState, ShardLoader
from lap.data.shard_files import load_manifest
from lap.language_action import TargetFormat
from lap.methods import registry as methods
from lap.methods.pi05_fast import FastTokens
from lap.train.job import TrainJob, load_text_tokenizer, tokenizer_dir
from lap.train.parallel import Runtime
from lap.types import Batch, Tokenizer

NORM_STATS = Path("stats") / "global.json"


@dataclasses.dataclass(frozen=True)
class Assets:
    """The shards' side of a run: tokenizers, target format, statistics and manifest."""

    shards_dir: Path
    manifest: dict[str, Any]
    tokenizer: Tokenizer
    target_format: TargetFormat
    norm_stats_path: Path

    @property
    def fast_tokenizer(self) -> FastTokens | None:
        return self.target_format if isinstance(self.target_format, FastTokens) else None


def load_assets(job: TrainJob) -> Assets:
    shards = Path(job.train.shards_dir)
    manifest = load_manifest(shards)
    stats = shards / NORM_STATS
    if not stats.is_file():
        raise ValueError(f"{stats}: missing (the shards stage copies the normalization statistics there)")
    return Assets(
        shards_dir=shards,
        manifest=manifest,
        tokenizer=load_text_tokenizer(tokenizer_dir(job)),
        target_format=methods.make_target_format(
            job.method, shards_dir=shards, lang=job.language_action, horizon=job.model.action_horizon
        ),
        norm_stats_path=stats,
    )


def loader_config(job: TrainJob) -> LoaderConfig:
    """The loader section with the micro-batch size; VQA rows only for a method that co-trains on them."""
    size = job.train.micro_batch_size or job.loader.batch_size
    return job.loader.model_copy(update={"batch_size": size, "vqa": methods.get(job.method).vqa_rows})


def make_collator(job: TrainJob, assets: Assets) -> Collator:
    return Collator(
        assets.tokenizer,
        assets.target_format,
        max_token_len=job.model.max_token_len,
        action_horizon=job.model.action_horizon,
        state_bins=job.language_action.state_bins,
        prompt_state=job.language_action.prompt_state,
        truncation=job.loader.truncation,
        pad_multiple=None if job.model.compile else job.loader.pad_multiple,
    )


def accumulation(job: TrainJob, world_size: int) -> int:
    """Micro-batches per optimizer step on each rank: global batch / (micro batch x world size)."""
    micro = job.train.micro_batch_size or job.loader.batch_size
    total = job.train.global_batch_size or micro * world_size
    if total % (micro * world_size):
        raise ValueError(
            f"train.global_batch_size {total} is not a multiple of micro_batch_size {micro} x {world_size} ranks"
        )
    return total // (micro * world_size)


class TrainBatches:
    """This rank's training micro-batches, grouped per optimizer step, with the time spent waiting for them."""

    def __init__(self, job: TrainJob, assets: Assets, runtime: Runtime, position: dict[str, int] | None) -> None:
        self.loader = ShardLoader(
            assets.shards_dir,
            make_collator(job, assets),
            loader_config(job),
            split="train",
            rank=runtime.rank,
            world_size=runtime.world_size,
            state=LoaderState.from_dict(position) if position else None,
            device=runtime.device,
        )
        self.accumulation = accumulation(job, runtime.world_size)
        self._it: Iterator[Batch] | None = None
        self.last_wait_s = 0.0

    @property
    def position(self) -> dict[str, int]:
        """Where the next step starts (LoaderState as a dict): saved in checkpoints."""
        return self.loader.state.to_dict()

    @property
    def num_truncated(self) -> int:
        return self.loader.num_truncated

    def next_step(self) -> list[Batch]:
        """The micro-batches of the next optimizer step (last_wait_s: how long they took to arrive)."""
        if self._it is None:
            self._it = iter(self.loader)
        start = time.perf_counter()
        batches = [next(self._it) for _ in range(self.accumulation)]
        self.last_wait_s = time.perf_counter() - start
        return batches


def validation_splits(job: TrainJob, manifest: dict[str, Any]) -> list[str]:
    """train.val_splits, else val and every eval/<embodiment> split that has rows."""
    splits = manifest["splits"]
    if job.train.val_splits is not None:
        unknown = [s for s in job.train.val_splits if s not in splits]
        if unknown:
            raise ValueError(f"train.val_splits {unknown} are not splits of the shards: {sorted(splits)}")
        return list(job.train.val_splits)
    names = ["val"] + sorted(s for s in splits if s.startswith("eval/"))
    return [s for s in names if s in splits and splits[s]["rows"] > 0]


def validation_loader(job: TrainJob, assets: Assets, split: str, runtime: Runtime) -> ShardLoader:
    """One pass over a split from its start: every rank the same number of full batches (collectives match)."""
    return ShardLoader(
        assets.shards_dir,
        make_collator(job, assets),
        loader_config(job).model_copy(update={"shuffle": False, "num_workers": 0}),
        split=split,
        rank=runtime.rank,
        world_size=runtime.world_size,
        epochs=1,
        drop_last=True,
        device=runtime.device,
        augment=False,
    )
