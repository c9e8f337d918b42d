"""The stats stage over episodes: per-dataset and global normalization statistics, and the episode index.

One task per block (lap/data/shards/blocks.py) reads its episodes without images and feeds two streaming
sketches (lap.language_action.RunningStats, bounded memory): the 10-D state and the action chunks
flattened over steps x horizon ([T * H, 7]), as the reference (section 4). Held-out episodes feed
per-embodiment sketches instead, so unseen embodiments never shape the training normalization.
Validation episodes are included, as the reference computes its statistics before the split.

Outputs under `stats.out_dir`:
    <source>.json              NormStats of the source's non-held-out episodes ("state", "actions")
    global.json                the mixture's statistics (sources with weight > 0), `global_method`
    held_out/<embodiment>.json statistics of each held-out embodiment (for fine-tuning and reports)
    episodes.parquet           every kept episode: source, block, id, steps, embodiment, split
    manifest.json              counts per source (seen, kept, skipped by reason, steps per split),
                               checksums, source versions, the parameters and their fingerprint
Beside it, `<out_dir>_metrics.json` (outputs/stats_metrics.json): the wall time, which differs on every run.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import time
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from lap.data.config import DataConfig, SourceConfig, StatsConfig
from lap.data.readers.sources import SkipCounter
from lap.data.readers.standardize import kept_steps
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
from lap.data.shards.samples import episode_chunks, episode_state
from lap.files import atomic_write_bytes, atomic_write_json, clear_dir, sha256_file, timings_path
from lap.hashing import config_fingerprint
from lap.language_action import NormStats, RunningStats, global_stats
from lap.tasks import run_tasks
from lap.types import ACTION_DIM, STATE_DIM

logger = logging.getLogger(__name__)

MANIFEST = "manifest.json"
EPISODES = "episodes.parquet"
GLOBAL = "global.json"
FORMAT = "lap.stats/1"
_OUTPUT_NAMES = {MANIFEST, EPISODES, GLOBAL, "held_out"}


@dataclasses.dataclass(frozen=True)
class _Task:
    block: Block
    data: DataConfig
    num_bins: int
    convention: str = "exact"


class _Sketch:
    """State and action sketches of one group of episodes."""

    def __init__(self, num_bins: int) -> None:
        self.state = RunningStats(STATE_DIM, num_bins=num_bins, name="state")
        self.actions = RunningStats(ACTION_DIM, num_bins=num_bins, name="actions")
        self.episodes = 0

    def to_dict(self) -> dict[str, Any]:
        return {"state": self.state.to_dict(), "actions": self.actions.to_dict(), "episodes": self.episodes}


def block_stats(task: _Task) -> dict[str, Any]:
    """One block: sketches of its training episodes and of each held-out embodiment, counts, episode rows."""
    block, data = task.block, task.data
    source = next(s for s in data.sources if s.name == block.source)
    counter = SkipCounter()
    train = _Sketch(task.num_bins)
    held: dict[str, _Sketch] = collections.defaultdict(lambda: _Sketch(task.num_bins))
    episodes = []
    for ep in read_block(block, skip_policy(data, source, task.convention), counter, with_images=False):
        split = episode_split(block.source, ep, data, block)
        sketch = held[ep.embodiment] if split.startswith("eval/") else train
        sketch.state.update(episode_state(ep))
        sketch.actions.update(episode_chunks(ep, data.action_horizon, task.convention).reshape(-1, ACTION_DIM))
        sketch.episodes += 1
        episodes.append(
            {
                "source": block.source,
                "block": block.id,
                "episode_id": ep.episode_id,
                "num_steps": kept_steps(ep),  # the steps that become samples (statistics: every step)
                "embodiment": ep.embodiment,
                "split": split,
            }
        )
    return {
        "block": block.id,
        "counts": counter.as_dict(),
        "train": train.to_dict() if train.episodes else None,
        "held_out": {emb: s.to_dict() for emb, s in sorted(held.items())},
        "episodes": episodes,
    }


def _merged(parts: list[dict[str, Any]]) -> tuple[dict[str, RunningStats], int]:
    sketches: dict[str, RunningStats] = {}
    for part in parts:
        for key in ("state", "actions"):
            stats = RunningStats.from_dict(part[key])
            sketches[key] = sketches[key].merge(stats) if key in sketches else stats
    return sketches, sum(p["episodes"] for p in parts)


def _steps_by_split(episodes: list[dict[str, Any]]) -> dict[str, int]:
    out: collections.Counter = collections.Counter()
    for row in episodes:
        out[row["split"]] += row["num_steps"]
    return dict(sorted(out.items()))


def _save(stats: NormStats, path: Path) -> dict[str, str]:
    tmp = path.with_name(f".{path.name}.partial")
    stats.save(tmp)
    atomic_write_bytes(path, tmp.read_bytes())
    tmp.unlink()
    return {
        "file": path.name if path.parent.name != "held_out" else f"held_out/{path.name}",
        "sha256": sha256_file(path),
    }


def _episodes_table(rows: list[dict[str, Any]]) -> pa.Table:
    schema = pa.schema(
        [
            ("source", pa.string()),
            ("block", pa.string()),
            ("episode_id", pa.string()),
            ("num_steps", pa.int64()),
            ("embodiment", pa.string()),
            ("split", pa.string()),
        ]
    )
    return pa.Table.from_pylist(rows, schema=schema)


def _source_entry(
    source: SourceConfig, parts: list[dict[str, Any]], data: DataConfig, out: Path
) -> tuple[dict[str, Any], NormStats | None]:
    """A source's manifest entry and its statistics (None when all its kept episodes are held out)."""
    counts = merge_skip_counts(p["counts"] for p in parts)
    check_skips(source.name, counts, data.max_skip_fraction)
    episodes = [row for p in parts for row in p["episodes"]]
    entry: dict[str, Any] = {
        "weight": source.weight,
        "counts": counts,
        "steps_by_split": _steps_by_split(episodes),
        "blocks": len(parts),
        "versions": source_versions(source, data.entry_for(source)),
    }
    trained = [p["train"] for p in parts if p["train"] is not None]
    if not trained:
        return entry, None
    sketches, num_episodes = _merged(trained)
    stats = NormStats.from_running(sketches, num_trajectories=num_episodes)
    entry["stats"] = _save(stats, out / f"{source.name}.json")
    return entry, stats


def _held_out_stats(results: list[dict[str, Any]], out: Path) -> dict[str, Any]:
    parts: dict[str, list[dict[str, Any]]] = collections.defaultdict(list)
    for r in results:
        for emb, sketch in r["held_out"].items():
            parts[emb].append(sketch)
    entries = {}
    for emb, sketches in sorted(parts.items()):
        merged, num_episodes = _merged(sketches)
        stats = NormStats.from_running(merged, num_trajectories=num_episodes)
        entries[emb] = {**_save(stats, out / "held_out" / f"{emb}.json"), "episodes": num_episodes}
    return entries


def _write_episodes(results: list[dict[str, Any]], out: Path) -> dict[str, Any]:
    rows = [row for r in results for row in r["episodes"]]
    tmp = out / f".{EPISODES}.partial"
    pq.write_table(_episodes_table(rows), tmp)
    atomic_write_bytes(out / EPISODES, tmp.read_bytes())
    tmp.unlink()
    return {"file": EPISODES, "sha256": sha256_file(out / EPISODES), "count": len(rows)}


def run_stats(data: DataConfig, cfg: StatsConfig, *, convention: str = "exact") -> dict[str, Any]:
    """Compute and write every statistics file and the manifest (module docstring); returns the manifest.

    `convention` is language_action.convention: the chunks the action statistics are taken over follow it,
    and the manifest records it (the shards stage refuses statistics of the other convention).

    Everything is written into `<out_dir>.partial`, which then replaces out_dir: a reader sees the old
    statistics or the new ones, never a mixture, and no file of a source no longer in the mixture stays.
    """
    start = time.perf_counter()
    final = Path(cfg.out_dir)
    out = final.with_name(final.name + ".partial")
    clear_dir(out, _OUTPUT_NAMES | {f"{s.name}.json" for s in data.sources}, "stats scratch")
    blocks = list_mixture_blocks(data)
    logger.info("stats: %d sources, %d blocks", len(data.sources), len(blocks))
    tasks = [_Task(block=b, data=data, num_bins=cfg.num_bins, convention=convention) for b in blocks]
    results = run_tasks(
        block_stats, tasks, executor=cfg.executor, num_cpus=cfg.num_cpus, desc="stats", progress=cfg.progress
    )
    sources, weighted = {}, {}
    for source in data.sources:
        parts = [r for b, r in zip(blocks, results, strict=True) if b.source == source.name]
        sources[source.name], stats = _source_entry(source, parts, data, out)
        if stats is not None and source.weight > 0:
            weighted[source.name] = stats
    if not weighted:
        raise ValueError(f"mixture {data.mixture!r}: no source with weight > 0 has training (non-held-out) episodes")
    glob = global_stats(weighted, cfg.global_method)
    manifest: dict[str, Any] = {
        "format": FORMAT,
        "data_fingerprint": config_fingerprint(data),
        "language_action_convention": convention,
        "params": {"data": data.model_dump(mode="json"), "stats": cfg.model_dump(mode="json")},
        "global": {**_save(glob, out / GLOBAL), "sources": sorted(weighted), "method": cfg.global_method},
        "held_out": _held_out_stats(results, out),
        "sources": sources,
        "blocks": [{"id": b.id, "source": b.source, "path": b.path, "start": b.start, "stop": b.stop} for b in blocks],
        "episodes": _write_episodes(results, out),
    }
    atomic_write_json(out / MANIFEST, manifest)
    ours = (final / MANIFEST).is_file()  # an earlier stats output: its per-source files may go too
    stale = {p.name for p in final.glob("*.json")} if ours else set()
    clear_dir(final, _OUTPUT_NAMES | stale, "stats output")
    out.rename(final)
    timing = {"seconds": round(time.perf_counter() - start, 3)}
    atomic_write_json(timings_path(final), timing)  # beside the output: the same statistics keep their hash
    return manifest | timing


def summary_lines(manifest: dict[str, Any]) -> list[str]:
    """One line per source (episodes kept, steps per split) and one for the global statistics."""
    lines = []
    for name, source in manifest["sources"].items():
        counts = source["counts"]
        lines.append(
            f"{name}: {counts['episodes_kept']} of {counts['episodes_seen']} episodes kept "
            f"(skipped {counts['skipped_episodes'] or 'none'}), steps by split {source['steps_by_split']}"
        )
    g = manifest["global"]
    lines.append(
        f"global ({g['method']}) over {', '.join(g['sources'])}; held out: {sorted(manifest['held_out'])}"
        + (f"; {manifest['seconds']:.1f} s" if "seconds" in manifest else "")
    )
    return lines


def load_stats_manifest(stats_dir: str | Path, data: DataConfig, convention: str | None = None) -> dict[str, Any]:
    """The stats stage's manifest, checked against the data section (and language_action.convention, when
    given) it must have been made with."""
    path = Path(stats_dir) / MANIFEST
    if not path.is_file():
        raise ValueError(f"{path}: missing; run the stats stage first (python -m pipelines.stats)")
    manifest = json.loads(path.read_text())
    if manifest.get("format") != FORMAT:
        raise ValueError(f"{path}: format {manifest.get('format')!r}, expected {FORMAT!r}")
    if manifest["data_fingerprint"] != config_fingerprint(data):
        raise ValueError(f"{path}: made with a different `data` section than the one given; rerun the stats stage")
    made_with = manifest.get("language_action_convention", "exact")
    if convention is not None and made_with != convention:
        raise ValueError(
            f"{path}: statistics of language_action.convention {made_with!r}, but {convention!r} is asked for; "
            "rerun the stats stage with the same convention"
        )
    return manifest
