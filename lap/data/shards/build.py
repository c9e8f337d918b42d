"""The shards stage: mixture, splits, a full global shuffle in bounded memory, Parquet shards and a manifest.

Layout of `shards.out_dir`:
    train/shard-00000.parquet ...        training rows, globally shuffled
    val/shard-*.parquet                  validation episodes (hash of the episode id, val_fraction)
    eval/<embodiment>/shard-*.parquet    held-out embodiments, every step once
    stats/                               a copy of the statistics the rows were normalized with (its
                                         manifest without the stats stage's wall time)
    tokenizers/fast, tokenizers/text     FAST (fitted on training chunks) and the BPE text tokenizer
    manifest.json                        counts that account for every input step, realized vs target
                                         mixture, files with row groups and sha256, params, versions
Beside it, `<out_dir>_metrics.json` (outputs/shards_metrics.json): the wall time and rows per second,
kept out of the output so that an unchanged shard set keeps its hash.

The shuffle is exact, not a buffer: every row gets a 64-bit key hashed from (seed, source,
episode, t, copy), which is a uniformly random permutation. Pass 1 (one task per block) builds the
block's rows, splits them into buckets by key range (bucket = floor(key * B / 2^64), B growing with
the data so a bucket stays near rows_per_bucket rows) and writes one Arrow file per block and split,
sorted by key. Pass 2 (one task per output shard) reads the buckets that overlap its row range from
every block file, sorts them by key and writes rows [k R, (k + 1) R) of the sorted order. Memory is a
block in pass 1 and a shard plus two buckets in pass 2, whatever the input size.

Resume: every file is written to a temporary name and renamed; a block (pass 1) or shard (pass 2) is
done when its marker exists, written after its data. A rerun after a crash (same parameters: the
work directory carries their fingerprint) skips finished work and redoes the rest; every draw is a
hash, so the redone part is byte-identical to what an uninterrupted run writes.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import json
import logging
import math
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from lap.data.config import DataConfig, ShardsConfig
from lap.data.readers.sources import SkipCounter
from lap.data.readers.standardize import keep_mask
from lap.data.rows import samples_to_table, shard_schema
from lap.data.shard_files import FORMAT, MANIFEST, iter_rows, load_manifest, shard_name
from lap.data.shards.accounting import mixture_report, source_accounting, split_records
from lap.data.shards.blocks import (
    Block,
    check_skips,
    episode_split,
    list_mixture_blocks,
    merge_skip_counts,
    read_block,
    skip_policy,
    source_versions,
)
from lap.data.shards.mixture import SourcePlan, plan_mixture
from lap.data.shards.samples import SampleSpec, episode_base, episode_samples, row_hash
from lap.data.shards.stats import EPISODES, GLOBAL, load_stats_manifest
from lap.data.shards.tokenizers import TokenizerTrainer, save_tokenizers
from lap.files import atomic_write_json, clear_dir, remove_temporary_files, sha256_file, timings_path
from lap.hashing import config_fingerprint
from lap.language_action import NormStats
from lap.language_action.config import LanguageActionConfig
from lap.tasks import run_tasks, task_runtime
from lap.types import Episode, LASample

__all__ = [  # the stage, and the shard-file helpers other packages import from here
    "FORMAT", "MANIFEST", "Plan", "bucket_of", "build_block", "build_shards", "iter_rows", "load_manifest",
    "make_plan", "shard_name", "shuffle_keys", "write_shard",
]  # fmt: skip

logger = logging.getLogger(__name__)

_KEY_PURPOSE = {False: 100, True: 101}  # robot rows, VQA rows
OUTPUT_NAMES = {"train", "val", "eval", "stats", "tokenizers", MANIFEST, "contact_sheet.png"}
"""What the stage writes into out_dir (and what it may therefore delete there)."""
_BINARY = ("image_primary", "image_wrist", "image_primary_2")


# --------------------------------------------------------------------------------------------------
# Keys and buckets
# --------------------------------------------------------------------------------------------------


def shuffle_keys(samples: list[LASample], seed: int) -> np.ndarray:
    """uint64 [N]: the rows' shuffle keys, a hash of (seed, source, episode, t, copy, VQA or not)."""
    keys = np.empty(len(samples), dtype=np.uint64)
    by_episode: dict[tuple[str, str], list[int]] = collections.defaultdict(list)
    for i, s in enumerate(samples):
        by_episode[(s.dataset, s.episode_id)].append(i)
    for (source, episode_id), idx in by_episode.items():
        base = episode_base(seed, source, episode_id, what="shuffle")
        rows = [samples[i] for i in idx]
        t = np.array([s.t for s in rows])
        copy = np.array([s.copy for s in rows])
        purpose = np.array([_KEY_PURPOSE[s.is_vqa] for s in rows])
        keys[idx] = row_hash(base, t, copy, purpose)
    return keys


def bucket_of(keys: np.ndarray, num_buckets: int) -> np.ndarray:
    """int64 [N]: floor(key * B / 2^64), from the top 32 bits (monotone in key, so buckets are key ranges)."""
    return ((np.asarray(keys, dtype=np.uint64) >> np.uint64(32)) * np.uint64(num_buckets) >> np.uint64(32)).astype(
        np.int64
    )


# --------------------------------------------------------------------------------------------------
# The plan: mixture rates, each training episode's first step index, buckets per split
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True)
class Plan:
    sources: dict[str, SourcePlan]
    offsets: dict[str, dict[str, int]]  # block id -> episode id -> index of its first training step in the source
    buckets: dict[str, int]  # split -> number of shuffle buckets
    expected_rows: dict[str, float]  # split -> rows expected (VQA included)


def make_plan(data: DataConfig, cfg: ShardsConfig, episodes: pa.Table) -> Plan:
    """From the stats stage's episode index (block and episode order = the order pass 1 reads them)."""
    offsets: dict[str, dict[str, int]] = collections.defaultdict(dict)
    train_steps: collections.Counter = collections.Counter()
    split_steps: collections.Counter = collections.Counter()
    for row in episodes.to_pylist():
        split_steps[row["split"]] += row["num_steps"]
        if row["split"] == "train":
            offsets[row["block"]][row["episode_id"]] = train_steps[row["source"]]
            train_steps[row["source"]] += row["num_steps"]
    sources = plan_mixture(data, train_steps, num_samples=cfg.num_samples, seed=cfg.seed)
    vqa = cfg.vqa_fraction / (1 - cfg.vqa_fraction)
    expected = {split: n * (1 + vqa) for split, n in split_steps.items() if split != "train"}
    expected["train"] = sum(p.rows for p in sources.values()) * (1 + vqa)
    buckets = {split: max(1, math.ceil(n / cfg.rows_per_bucket)) for split, n in expected.items()}
    return Plan(sources=sources, offsets=dict(offsets), buckets=buckets, expected_rows=expected)


# --------------------------------------------------------------------------------------------------
# Pass 1: a block's rows, bucketed
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True)
class _BlockTask:
    block: Block
    data: DataConfig
    shards: ShardsConfig
    lang: LanguageActionConfig
    source: SourcePlan
    offsets: dict[str, int]
    buckets: dict[str, int]
    stats_file: str
    work: str


def _new_tally() -> dict[str, Any]:
    keys = ("steps", "rows", "vqa_rows", "idle_rows", "embodiment_rows")
    return {**{k: collections.Counter() for k in keys}, "train_selected": 0, "excluded_by_mixture": 0}


def _tally_episode(tally: dict[str, Any], split: str, copies: np.ndarray, samples: list[LASample]) -> None:
    tally["steps"][split] += len(copies)
    if split == "train":
        tally["train_selected"] += int((copies > 0).sum())
        tally["excluded_by_mixture"] += int((copies == 0).sum())
    for s in samples:
        tally["vqa_rows" if s.is_vqa else "rows"][split] += 1
        tally["idle_rows"][split] += s.idle
        tally["embodiment_rows"][f"{split}|{s.embodiment}"] += 1


def _episode_rows(
    task: _BlockTask, ep: Episode, split: str, spec: SampleSpec, norm: NormStats
) -> tuple[np.ndarray, list[LASample]]:
    keep = keep_mask(ep)  # reference DROID: the whole episode, only the steps in its keep ranges become rows
    if split != "train":
        kept = np.ones(int(keep.sum()), dtype=np.int64)
    elif ep.episode_id in task.offsets:
        kept = task.source.copies(task.offsets[ep.episode_id], int(keep.sum()))
    else:
        raise ValueError(
            f"{task.block.label}: episode {ep.episode_id} is not in the stats stage's episode index "
            "(the data changed since the stats stage ran); rerun the stats stage"
        )
    copies = np.zeros(len(ep), dtype=np.int64)
    copies[keep] = kept
    return kept, episode_samples(ep, source=task.block.source, copies=copies, spec=spec, norm=norm)


def build_block(task: _BlockTask) -> dict[str, Any]:
    """Pass 1 for one block; returns (and writes, as its marker) the block's counts and bucket sizes."""
    work = Path(task.work)
    marker = work / "blocks" / f"{task.block.id}.json"
    if marker.is_file():
        return json.loads(marker.read_text())
    source = next(s for s in task.data.sources if s.name == task.block.source)
    spec = SampleSpec.from_config(task.data, task.shards, task.lang)
    norm = NormStats.load(task.stats_file)
    counter, tally = SkipCounter(), _new_tally()
    tables: dict[str, list[pa.Table]] = collections.defaultdict(list)
    for ep in read_block(task.block, skip_policy(task.data, source, task.lang.convention), counter, with_images=True):
        split = episode_split(task.block.source, ep, task.data, task.block)
        copies, samples = _episode_rows(task, ep, split, spec, norm)
        _tally_episode(tally, split, copies, samples)
        if samples:
            tables[split].append(samples_to_table(samples, shuffle_keys(samples, task.shards.seed), spec.horizon))
    bucket_counts = {}
    for split, parts in sorted(tables.items()):
        path = work / "blocks" / split / f"{task.block.id}.arrow"
        bucket_counts[split] = _write_bucketed(pa.concat_tables(parts), task.buckets[split], path)
    result = {
        "block": task.block.id,
        "source": task.block.source,
        "counts": counter.as_dict(),
        **{k: dict(v) if isinstance(v, collections.Counter) else v for k, v in tally.items()},
        "buckets": bucket_counts,
    }
    atomic_write_json(marker, result)
    return result


def _write_bucketed(table: pa.Table, num_buckets: int, path: Path) -> list[int]:
    """One Arrow IPC file with one record batch per bucket (rows sorted by key); returns the rows per bucket."""
    keys = table.column("key").to_numpy()
    bucket = bucket_of(keys, num_buckets)
    table = table.take(pa.array(np.lexsort((keys, bucket)))).combine_chunks()
    counts = np.bincount(bucket, minlength=num_buckets)
    starts = np.cumsum(counts) - counts
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial")
    with pa.OSFile(str(tmp), "wb") as sink, pa.ipc.new_file(sink, table.schema) as writer:
        for start, count in zip(starts.tolist(), counts.tolist(), strict=True):
            part = table.slice(start, count)
            writer.write_batch(
                pa.RecordBatch.from_arrays(
                    [c.chunk(0) if c.num_chunks else pa.array([], c.type) for c in part.columns], schema=table.schema
                )
            )
    tmp.replace(path)
    return counts.tolist()


# --------------------------------------------------------------------------------------------------
# Pass 2: output shards
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True)
class _ShardTask:
    split: str
    index: int
    skip: int  # rows of the sorted bucket range that belong to earlier shards
    num_rows: int
    pieces: list[tuple[str, int, int]]  # (block file, first bucket, end bucket) of the blocks with rows there
    out: str
    work: str
    rows_per_group: int


def write_shard(task: _ShardTask) -> dict[str, Any]:
    """Pass 2 for one output shard; returns (and writes, as its marker) its file record."""
    rel = shard_name(task.split, task.index)
    marker = Path(task.work) / "shards" / f"{rel}.json"
    path = Path(task.out) / rel
    if marker.is_file() and path.is_file():
        record = json.loads(marker.read_text())
        if record["bytes"] == path.stat().st_size and record["sha256"] == sha256_file(path):
            return record
    groups = _write_sorted(task, path)
    record = {
        "path": rel,
        "rows": task.num_rows,
        "bytes": path.stat().st_size,
        "sha256": sha256_file(path),
        "row_groups": groups,
    }
    atomic_write_json(marker, record)
    return record


def _write_sorted(task: _ShardTask, path: Path) -> list[list[int]]:
    """Rows [skip, skip + num_rows) of the pieces' key order, written one row group at a time: memory holds
    the buckets of the range (read batch by batch) and one row group; returns [rows, VQA rows] per group."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial")
    groups = []
    with contextlib.ExitStack() as stack:
        tables = []
        for file, b_lo, b_hi in task.pieces:
            reader = pa.ipc.open_file(stack.enter_context(pa.OSFile(file, "rb")))
            tables.append(pa.Table.from_batches([reader.get_batch(b) for b in range(b_lo, b_hi)]))
        piece = np.repeat(np.arange(len(tables)), [t.num_rows for t in tables])
        local = np.concatenate([np.arange(t.num_rows) for t in tables])
        keys = np.concatenate([t.column("key").to_numpy() for t in tables])
        order = np.argsort(keys, kind="stable")[task.skip : task.skip + task.num_rows]
        names = tables[0].schema.names
        writer = stack.enter_context(
            pq.ParquetWriter(
                tmp,
                tables[0].schema,
                compression={n: ("none" if n in _BINARY else "zstd") for n in names},
                write_statistics=[n for n in names if n not in _BINARY],
            )
        )
        for lo in range(0, task.num_rows, task.rows_per_group):
            group = _gather(tables, piece, local, order[lo : lo + task.rows_per_group])
            writer.write_table(group, row_group_size=task.rows_per_group)
            groups.append([group.num_rows, int(pc.sum(group.column("is_vqa")).as_py() or 0)])
    tmp.replace(path)
    return groups


def _gather(tables: list[pa.Table], piece: np.ndarray, local: np.ndarray, rows: np.ndarray) -> pa.Table:
    """tables' rows `rows` (indices into their concatenation), in that order, as one contiguous table."""
    parts, positions = [], []
    for k in np.unique(piece[rows]):
        where = np.flatnonzero(piece[rows] == k)
        parts.append(tables[k].take(pa.array(local[rows[where]])))
        positions.append(where)
    gathered = pa.concat_tables(parts).combine_chunks()
    return gathered.take(pa.array(np.argsort(np.concatenate(positions))))


def _shard_tasks(split: str, blocks: list[dict[str, Any]], cfg: ShardsConfig, work: Path) -> list[_ShardTask]:
    """Cut the split's sorted order into rows_per_shard pieces and say where each one's buckets are."""
    counts = np.array([b["buckets"][split] for b in blocks], dtype=np.int64)  # [M, B]
    bucket_total = counts.sum(axis=0)
    bucket_start = np.cumsum(bucket_total) - bucket_total
    total = int(bucket_total.sum())
    tasks = []
    for index, lo in enumerate(range(0, total, cfg.rows_per_shard)):
        hi = min(lo + cfg.rows_per_shard, total)
        b_lo = int(np.searchsorted(bucket_start + bucket_total, lo, side="right"))
        b_hi = int(np.searchsorted(bucket_start, hi, side="left"))  # one past the last bucket used
        pieces = [
            (str(work / "blocks" / split / f"{b['block']}.arrow"), b_lo, b_hi)
            for m, b in enumerate(blocks)
            if counts[m, b_lo:b_hi].sum()
        ]
        tasks.append(
            _ShardTask(
                split=split,
                index=index,
                skip=lo - int(bucket_start[b_lo]),
                num_rows=hi - lo,
                pieces=pieces,
                out=cfg.out_dir,
                work=str(work),
                rows_per_group=cfg.rows_per_group,
            )
        )
    return tasks


# --------------------------------------------------------------------------------------------------
# The stage
# --------------------------------------------------------------------------------------------------


def _fingerprint(data: DataConfig, cfg: ShardsConfig, lang: LanguageActionConfig, stats: dict[str, Any]) -> str:
    # Executor, CPUs and progress bars do not change a single byte of the output.
    kept = cfg.model_dump(mode="json", exclude={"executor", "num_cpus", "progress"})
    return config_fingerprint(data, kept, lang, stats["global"]["sha256"], stats["episodes"]["sha256"], FORMAT)


def _prepare_dirs(cfg: ShardsConfig, fingerprint: str) -> Path:
    """The work directory for these parameters: kept when it matches (resume), else both dirs start empty."""
    work, out = Path(cfg.resolved_work_dir), Path(cfg.out_dir)
    stamp = work / "fingerprint.json"
    if stamp.is_file() and json.loads(stamp.read_text()).get("fingerprint") == fingerprint:
        logger.info("shards: resuming in %s", work)
        remove_temporary_files(work, out)  # left by the killed run (a shard, a marker, the manifest)
        return work
    if work.exists() or out.exists():
        logger.info("shards: starting afresh in %s (earlier output made with other parameters or incomplete)", out)
    clear_dir(work, {"fingerprint.json", "blocks", "shards"}, "shards work")
    clear_dir(out, OUTPUT_NAMES, "shards output")
    atomic_write_json(stamp, {"fingerprint": fingerprint})
    return work


def _copy_stats(stats_dir: Path, out: Path) -> None:
    target = out / "stats"
    if target.exists():
        shutil.rmtree(target)
    shutil.copytree(stats_dir, target, ignore=shutil.ignore_patterns(EPISODES, ".*"))


def _block_tasks(
    data: DataConfig, cfg: ShardsConfig, lang: LanguageActionConfig, plan: Plan, work: Path
) -> list[_BlockTask]:
    stats_file = str(Path(cfg.stats_dir) / GLOBAL)
    return [
        _BlockTask(
            block=b,
            data=data,
            shards=cfg,
            lang=lang,
            source=plan.sources[b.source],
            offsets=plan.offsets.get(b.id, {}),
            buckets=plan.buckets,
            stats_file=stats_file,
            work=str(work),
        )
        for b in list_mixture_blocks(data)
    ]


def _run_passes(
    cfg: ShardsConfig, block_tasks: list[_BlockTask], work: Path
) -> tuple[list[dict[str, Any]], list[_ShardTask], list[dict[str, Any]]]:
    """Pass 1 then pass 2, on one Ray instance (or in process); returns block results, shard tasks, records."""
    run = functools.partial(run_tasks, executor=cfg.executor, num_cpus=cfg.num_cpus, progress=cfg.progress)
    with task_runtime(cfg.executor, cfg.num_cpus):
        logger.info("shards: pass 1 over %d blocks", len(block_tasks))
        results = run(build_block, block_tasks, desc="shards pass 1")
        splits = sorted({split for r in results for split in r["buckets"]})
        shard_tasks = [
            t for split in splits for t in _shard_tasks(split, [r for r in results if split in r["buckets"]], cfg, work)
        ]
        logger.info("shards: pass 2 writing %d shards", len(shard_tasks))
        records = run(write_shard, shard_tasks, desc="shards pass 2")
    return results, shard_tasks, records


def build_shards(
    data: DataConfig,
    cfg: ShardsConfig,
    lang: LanguageActionConfig,
    *,
    text_tokenizer_trainer: TokenizerTrainer | None = None,
) -> dict[str, Any]:
    """Run the stage (module docstring) and return its manifest."""
    start = time.perf_counter()
    stats_dir, out = Path(cfg.stats_dir), Path(cfg.out_dir)
    stats = load_stats_manifest(stats_dir, data, lang.convention)
    fingerprint = _fingerprint(data, cfg, lang, stats)
    work = _prepare_dirs(cfg, fingerprint)
    plan = make_plan(data, cfg, pq.read_table(stats_dir / EPISODES))
    logger.info("shards: buckets per split %s", plan.buckets)
    results, shard_tasks, records = _run_passes(cfg, _block_tasks(data, cfg, lang, plan, work), work)
    manifest = _manifest(data, cfg, lang, stats, plan, results, shard_tasks, records)
    train_files = manifest["splits"]["train"]["files"]
    manifest["tokenizers"] = save_tokenizers(out, train_files, data, cfg, text_tokenizer_trainer)
    _copy_stats(stats_dir, out)
    manifest["fingerprint"] = fingerprint
    atomic_write_json(out / MANIFEST, manifest)
    timing = _timing(manifest, time.perf_counter() - start)
    atomic_write_json(timings_path(out), timing)
    shutil.rmtree(work)
    return manifest | timing


def _timing(manifest: dict[str, Any], seconds: float) -> dict[str, Any]:
    rows = sum(s["rows"] for s in manifest["splits"].values())
    return {"seconds": round(seconds, 3), "rows": rows, "rows_per_second": round(rows / max(seconds, 1e-9), 1)}


def _manifest(
    data: DataConfig,
    cfg: ShardsConfig,
    lang: LanguageActionConfig,
    stats: dict[str, Any],
    plan: Plan,
    results: list[dict[str, Any]],
    tasks: list[_ShardTask],
    records: list[dict[str, Any]],
) -> dict[str, Any]:
    by_source: dict[str, list[dict[str, Any]]] = collections.defaultdict(list)
    for r in results:
        by_source[r["source"]].append(r)
    sources = {}
    for source in data.sources:
        sources[source.name] = source_accounting(source.name, by_source[source.name], plan.sources[source.name])
        check_skips(source.name, merge_skip_counts(p["counts"] for p in by_source[source.name]), data.max_skip_fraction)
        sources[source.name]["versions"] = source_versions(source, data.entry_for(source))
    written = [(t.split, r) for t, r in zip(tasks, records, strict=True)]
    splits = split_records(sorted({t.split for t in tasks} | {"train"}), written)
    for split, entry in splits.items():
        written = sum(s["rows"].get(split, 0) + s["vqa_rows"].get(split, 0) for s in sources.values())
        if written != entry["rows"]:
            raise RuntimeError(f"split {split!r}: {entry['rows']} rows in the shard files, {written} rows built")
        entry["idle_rows"] = sum(s["idle_rows"].get(split, 0) for s in sources.values())
    return {
        "format": FORMAT,
        "action_horizon": data.action_horizon,
        "image_size": cfg.image_size,
        "schema": shard_schema(data.action_horizon).to_string(show_schema_metadata=False),
        "mixture": mixture_report(sources),
        "splits": splits,
        "sources": sources,
        "stats": {"dir": "stats", "global_sha256": stats["global"]["sha256"], "method": stats["global"]["method"]},
        "language_action_convention": lang.convention,
        "plan": {"buckets": plan.buckets, "expected_rows": plan.expected_rows},
        "params": {
            "data": data.model_dump(mode="json"),
            "shards": cfg.model_dump(mode="json"),
            "language_action": lang.model_dump(mode="json"),
        },
    }
