"""The streaming loader over lap shards: rank- and worker-sharded, deterministic, exactly resumable.

Legend: B batch, V camera views, H, W image size, L tokens, A action horizon, D action dim, S state dim.

Order. The unit of reading is a Parquet row group (shards.rows_per_group rows). In epoch e the units
are permuted by (seed, e); rank r of R takes every R-th unit from position r; the rows of each unit
are permuted by (seed, e, unit). The rank's stream is the concatenation of its units, and batch i
covers stream positions [i B, (i + 1) B). Training (drop_last) cuts every rank's stream to the
shortest rank's length rounded down to B, so all ranks take the same number of steps; ranks never
share a unit, so their samples are disjoint. DataLoader worker k of K builds batches i = k mod K,
and the DataLoader hands them out in order.

Resume. `LoaderState(epoch, index)` is the position after the last batch handed out (index: stream
positions consumed in the epoch; two integers, JSON-ready). A loader started from that state yields
exactly the batches an uninterrupted run would have yielded next, with the same augmentation.

Collation: lap/data/collate.py (`Collator`).
"""

from __future__ import annotations

import collections
import dataclasses
import gc
import logging
import time
import weakref
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch

from lap.data.augment import augment_batch, augmentation_seed, make_generator
from lap.data.collate import Collator
from lap.data.config import LoaderConfig
from lap.data.shard_files import load_manifest
from lap.types import Batch

logger = logging.getLogger(__name__)

# --------------------------------------------------------------------------------------------------
# Units, epochs and positions
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Unit:
    """One Parquet row group of a split."""

    path: str
    group: int
    rows: int
    vqa_rows: int


def list_units(shards_dir: str | Path, split: str) -> list[Unit]:
    """The row groups of a split, in manifest order."""
    manifest = load_manifest(shards_dir)
    if split not in manifest["splits"]:
        raise ValueError(f"{shards_dir}: no split {split!r}; splits: {sorted(manifest['splits'])}")
    return [
        Unit(str(Path(shards_dir) / f["path"]), g, rows, vqa)
        for f in manifest["splits"][split]["files"]
        for g, (rows, vqa) in enumerate(f["row_groups"])
    ]


@dataclasses.dataclass(frozen=True)
class LoaderState:
    """Where a rank is: the epoch and the stream positions it has consumed in it."""

    epoch: int = 0
    index: int = 0

    def to_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "index": self.index}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> LoaderState:
        return cls(epoch=int(d["epoch"]), index=int(d["index"]))


def _rng(*parts: int) -> np.random.Generator:
    return np.random.default_rng([int(p) & (2**63 - 1) for p in parts])


class EpochPlan:
    """The units, in order, that one rank reads in one epoch, and the length of its stream."""

    def __init__(
        self, units: Sequence[Unit], *, epoch: int, rank: int, world_size: int, cfg: LoaderConfig, drop_last: bool
    ) -> None:
        order = _rng(cfg.seed, epoch).permutation(len(units)) if cfg.shuffle else np.arange(len(units))
        size = np.array([u.rows if cfg.vqa else u.rows - u.vqa_rows for u in units], dtype=np.int64)
        totals = [int(size[order[r::world_size]].sum()) for r in range(world_size)]
        self.epoch, self.unit_ids = epoch, order[rank::world_size]
        self.sizes = size[self.unit_ids]
        self.starts = np.cumsum(self.sizes) - self.sizes
        self.num_rows = min(totals) // cfg.batch_size * cfg.batch_size if drop_last else totals[rank]

    def pieces(self, lo: int, hi: int) -> Iterator[tuple[int, int, int]]:
        """(unit id, first row, end row) covering stream positions [lo, hi)."""
        u = int(np.searchsorted(self.starts, lo, side="right")) - 1
        while lo < hi:
            start, end = int(self.starts[u]), int(self.starts[u] + self.sizes[u])
            take = min(hi, end)
            yield int(self.unit_ids[u]), lo - start, take - start
            lo, u = take, u + 1


class _UnitReader:
    """Reads a unit's rows in their per-epoch order; keeps the last two units (a batch may straddle them)."""

    def __init__(self, units: Sequence[Unit], cfg: LoaderConfig) -> None:
        self.units, self.cfg = units, cfg
        self._files: dict[str, pq.ParquetFile] = {}
        self._cache: collections.OrderedDict[tuple[int, int], pa.Table] = collections.OrderedDict()

    def table(self, unit_id: int, epoch: int) -> pa.Table:
        key = (unit_id, epoch)
        if key not in self._cache:
            unit = self.units[unit_id]
            if unit.path not in self._files:
                self._files[unit.path] = pq.ParquetFile(unit.path)
            table = self._files[unit.path].read_row_group(unit.group)
            if not self.cfg.vqa:
                table = table.filter(pc.invert(table.column("is_vqa")))
            if self.cfg.shuffle:
                table = table.take(pa.array(_rng(self.cfg.seed, epoch, unit_id).permutation(table.num_rows)))
            self._cache[key] = table
            while len(self._cache) > 2:
                self._cache.popitem(last=False)
        return self._cache[key]


class _ImageRing:
    """Shared-memory image buffers that DataLoader workers decode into, handed to the training process in place.

    A tensor a worker returns is copied into a new shared-memory segment, and creating and first touching
    one per batch cost about half as much as decoding the batch (benchmarks/loader.py): the workers then
    ran at a third of their decode rate. Here each worker owns `slots` buffers made once, and the training
    process gets its batch's pixels as a tensor over the buffer itself (no copy: at 224 px a copy was 13% of
    the CPU of a 2-worker run). The slot is freed when the last tensor over it is gone (a finalizer on the
    array the tensor's storage holds, so a slice of the images kept elsewhere keeps the slot too); a worker
    reuses it only then (`busy`). With slots = prefetch + 2 and a consumer that holds a batch or two, the
    worker never waits; a consumer that keeps many batches makes it wait up to WAIT_S per batch and then
    send that batch's pixels the slow way (acquire returns None).
    """

    WAIT_S = 0.02

    def __init__(self, num_workers: int, slots: int, batch_size: int, image_shape: tuple[int, ...]) -> None:
        shape = (num_workers, slots, batch_size, 2, *image_shape)
        self.images = torch.zeros(shape, dtype=torch.uint8).share_memory_()
        self.busy = torch.zeros((num_workers, slots), dtype=torch.int32).share_memory_()
        self.slots = slots

    def acquire(self, worker: int, count: int) -> tuple[int, np.ndarray] | None:
        """The slot for this worker's `count`-th batch and its buffer, once the training process has freed it;
        None when it is still in use after WAIT_S."""
        slot = count % self.slots
        deadline = time.monotonic() + self.WAIT_S
        while int(self.busy[worker, slot]):
            if time.monotonic() > deadline:
                return None
            time.sleep(0.0005)
        self.busy[worker, slot] = 1
        return slot, self.images[worker, slot].numpy()

    def take(self, worker: int, slot: int, rows: int) -> torch.Tensor:
        """The batch's pixels, in place; the slot is freed once no tensor refers to them."""
        view = self.images[worker, slot, :rows].numpy()  # a new array object: the tensor's storage holds it
        weakref.finalize(view, self._free, worker, slot)
        return torch.from_numpy(view)

    def _free(self, worker: int, slot: int) -> None:
        self.busy[worker, slot] = 0


class _Stream(torch.utils.data.IterableDataset):
    """The rank's batches from a start position; in a DataLoader worker, only that worker's share."""

    def __init__(
        self,
        units: list[Unit],
        collator: Collator,
        cfg: LoaderConfig,
        *,
        rank: int,
        world_size: int,
        start: LoaderState,
        epochs: int | None,
        drop_last: bool,
        ring: _ImageRing | None = None,
    ) -> None:
        super().__init__()
        self.units, self.collator, self.cfg = units, collator, cfg
        self.rank, self.world_size, self.start = rank, world_size, start
        self.epochs, self.drop_last = epochs, drop_last
        self.ring = ring

    def plan(self, epoch: int) -> EpochPlan:
        return EpochPlan(
            self.units, epoch=epoch, rank=self.rank, world_size=self.world_size, cfg=self.cfg, drop_last=self.drop_last
        )

    def batch_ranges(self) -> Iterator[tuple[EpochPlan, int, int]]:
        """(plan, lo, hi) of every batch from the start position on, across epochs."""
        epoch, index, B = self.start.epoch, self.start.index, self.cfg.batch_size
        while self.epochs is None or epoch < self.start.epoch + self.epochs:
            plan = self.plan(epoch)
            if plan.num_rows == 0 and self.epochs is None:
                raise ValueError(
                    f"rank {self.rank}: no full batch of {B} in an epoch (too few rows for "
                    f"{self.world_size} ranks); lower loader.batch_size"
                )
            while index < plan.num_rows:
                hi = min(index + B, plan.num_rows)
                if hi - index < B and self.drop_last:
                    break
                yield plan, index, hi
                index = hi
            epoch, index = epoch + 1, 0

    def __iter__(self) -> Iterator[tuple[Batch, dict[str, int]]]:
        info = torch.utils.data.get_worker_info()
        worker, num_workers = (info.id, info.num_workers) if info is not None else (0, 1)
        reader = _UnitReader(self.units, self.cfg)
        ring = self.ring if info is not None else None
        for i, (plan, lo, hi) in enumerate(self.batch_ranges()):
            if i % num_workers != worker:
                continue
            parts = [reader.table(u, plan.epoch).slice(a, b - a) for u, a, b in plan.pieces(lo, hi)]
            before = self.collator.num_truncated
            meta = {"epoch": plan.epoch, "start": lo, "end": hi}
            acquired = None if ring is None else ring.acquire(worker, i // num_workers)
            if acquired is None:
                batch = self.collator(pa.concat_tables(parts).to_pylist())
            else:
                slot, out = acquired
                batch = self.collator(pa.concat_tables(parts).to_pylist(), images_out=out)
                batch = _as_arrays(dataclasses.replace(batch, images=None))  # the pixels stay in the ring
                meta |= {"worker": worker, "slot": slot}
            yield batch, meta | {"truncated": self.collator.num_truncated - before}


def _as_arrays(batch: Batch) -> dict[str, np.ndarray | None]:
    """A batch's small tensors as numpy arrays: they cross to the training process through the pipe (a
    returned tensor would get a shared-memory segment of its own, each costing more than its bytes)."""
    return {f.name: None if (t := getattr(batch, f.name)) is None else t.numpy() for f in dataclasses.fields(batch)}


def _from_arrays(arrays: dict[str, Any], images: torch.Tensor) -> Batch:
    return Batch(**{k: None if v is None else torch.from_numpy(v) for k, v in arrays.items()} | {"images": images})


def _as_is(item: Any) -> Any:
    """The DataLoader's collate_fn: items are batches already (its default would make arrays tensors)."""
    return item


def _freeze_inherited(_worker_id: int) -> None:
    """A forked loader worker starts with copies of every object of the parent, some of which need
    threads that fork did not copy: a PyAV decoder left in a reference cycle (a LeRobot reader from
    earlier work) that this process's garbage collector frees blocks forever in dav1d's
    pthread_cond_destroy. Freezing the inherited objects keeps the worker from freeing any of them;
    the parent owns them and frees them itself."""
    gc.freeze()


class ShardLoader:
    """Batches of one split for one rank, from `state` on (see the module docstring).

    Iterating yields Batches on `device`; the training split is augmented there (unless `augment` is
    False). `state` after each batch is the position to save in a checkpoint.
    """

    def __init__(
        self,
        shards_dir: str | Path,
        collator: Collator,
        cfg: LoaderConfig,
        *,
        split: str = "train",
        rank: int = 0,
        world_size: int = 1,
        state: LoaderState | None = None,
        epochs: int | None = None,
        drop_last: bool | None = None,
        device: torch.device | str = "cpu",
        augment: bool | None = None,
    ) -> None:
        if not 0 <= rank < world_size:
            raise ValueError(f"rank must be in [0, world_size), got rank {rank}, world_size {world_size}")
        self.units = list_units(shards_dir, split)
        size = load_manifest(shards_dir).get("image_size")
        self.image_shape = (size, size, 3) if size else None  # resized with padding to a square
        self.collator, self.cfg, self.split = collator, cfg, split
        self.rank, self.world_size = rank, world_size
        self.state = state or LoaderState()
        self.epochs = epochs
        self.drop_last = split == "train" if drop_last is None else drop_last
        self.device = torch.device(device)
        self.augment = (cfg.augment and split == "train") if augment is None else augment
        self.num_truncated = 0

    def _stream(self, ring: _ImageRing | None = None) -> _Stream:
        return _Stream(
            self.units,
            self.collator,
            self.cfg,
            rank=self.rank,
            world_size=self.world_size,
            start=self.state,
            epochs=self.epochs,
            drop_last=self.drop_last,
            ring=ring,
        )

    def steps_in_epoch(self, epoch: int) -> int:
        """Batches this rank yields in a whole epoch (the same on every rank when drop_last)."""
        plan = self._stream().plan(epoch)
        return -(-plan.num_rows // self.cfg.batch_size)

    def __iter__(self) -> Iterator[Batch]:
        workers = self.cfg.num_workers
        ring = None
        if workers and self.image_shape is not None:
            ring = _ImageRing(workers, self.cfg.prefetch_batches + 2, self.cfg.batch_size, self.image_shape)
        loader = torch.utils.data.DataLoader(
            self._stream(ring),
            batch_size=None,
            num_workers=workers,
            prefetch_factor=self.cfg.prefetch_batches if workers else None,
            worker_init_fn=_freeze_inherited if workers else None,
            collate_fn=_as_is,
        )
        if workers:
            gc.collect()  # garbage is freed here, not in a forked worker (see _freeze_inherited)
        for batch, meta in loader:
            if "slot" in meta:
                batch = _from_arrays(batch, ring.take(meta["worker"], meta["slot"], len(batch["tokens"])))
            self.state = LoaderState(meta["epoch"], meta["end"])
            self._count_truncated(meta["truncated"])
            batch = batch.to(self.device)
            if self.augment:
                seed = augmentation_seed(self.cfg.seed, meta["epoch"], meta["start"])
                batch = augment_batch(batch, self.cfg, make_generator(self.device, seed))
            yield batch

    def _count_truncated(self, n: int) -> None:
        if n and not self.num_truncated:
            logger.warning("loader: token sequences are being cut at max_token_len %d", self.collator.max_token_len)
        self.num_truncated += n
