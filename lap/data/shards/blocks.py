"""Work blocks over a mixture's sources, the episode split, skip accounting and source versions (the Ray
task runner is lap/tasks.py, atomic writes and checksums lap/files.py, stable hashes lap/hashing.py).

A source (params `data.mixtures`) is a directory or a glob of directories. Each is cut into blocks:
`block_episodes` episodes of one LeRobot dataset, or one shard file of an RLDS builder. A block is
the unit of work of the stats and shards stages (one Ray task each), so the same code spreads over
a cluster. Blocks are listed in a fixed order, and so are the episodes inside a block.

Split of an episode: `eval/<embodiment>` when its embodiment is held out (meta/lap.json `held_out`,
or `data.held_out_embodiments`), else `val` when a hash of (split_seed, source, episode id) falls
below `val_fraction` or, in a LeRobot dataset, is among the dataset's `val_episodes` smallest (so that every
dataset, one arm of the simulator, has that many whole validation episodes), else `train`. Pieces of one
recording (keep ranges) share its split.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import glob
import hashlib
import json
import logging
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from lap.data.config import DataConfig, SourceConfig
from lap.data.entry import DatasetEntry
from lap.data.errors import DatasetError
from lap.data.readers import rlds
from lap.data.readers.lerobot import LeRobotDataset
from lap.data.readers.sources import (
    EXCLUDED,
    SkipCounter,
    SkipPolicy,
    detect_format,
    lerobot_episode_key,
    lerobot_raw,
    lerobot_roots,
    load_keep_ranges,
)
from lap.data.readers.standardize import standardize_counted
from lap.files import sha256_file
from lap.hashing import stable_unit
from lap.types import Episode

logger = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Block:
    """A slice of one source: episodes [start, stop) of a LeRobot dataset, or one RLDS shard file."""

    source: str  # SourceConfig.name
    entry: DatasetEntry  # the source's standardization entry (built-in or from params.yaml)
    format: str  # "lerobot" or "rlds"
    path: str  # LeRobot dataset root, or the RLDS builder directory
    split: str  # split of the source that is read
    start: int  # LeRobot: first episode index; RLDS: shard index
    stop: int  # LeRobot: one past the last episode; RLDS: shard index + 1
    num_episodes: int

    @property
    def id(self) -> str:
        """Stable and filesystem-safe: source, a hash of the path, and the start index."""
        digest = hashlib.sha1(self.path.encode()).hexdigest()[:10]
        return f"{self.source}-{digest}-{self.start:07d}"

    @property
    def label(self) -> str:
        return f"{self.source}: {self.path} [{self.start}, {self.stop})"


def _expand(source: SourceConfig) -> list[Path]:
    if glob.has_magic(source.path):
        parts = [Path(p) for p in sorted(glob.glob(source.path)) if Path(p).is_dir()]
    else:
        parts = [Path(source.path)] if Path(source.path).is_dir() else []
    if not parts:
        raise ValueError(f"source {source.name!r}: no directory matches path {source.path!r}")
    return parts


def list_blocks(source: SourceConfig, block_episodes: int, entry: DatasetEntry) -> list[Block]:
    """The blocks of a source read with `entry`, in a fixed order (sorted directories, then episode or shard order)."""
    blocks = []
    common = {"source": source.name, "entry": entry, "split": source.split}
    for part in _expand(source):
        fmt = detect_format(part)
        if fmt != entry.format:
            raise ValueError(f"source {source.name!r}: {part} is {fmt}, but entry {entry.name!r} reads {entry.format}")
        if fmt == "rlds":
            for shard in rlds.list_shards(part, source.split):
                blocks.append(
                    Block(
                        **common,
                        format=fmt,
                        path=str(part),
                        start=shard.index,
                        stop=shard.index + 1,
                        num_episodes=shard.num_episodes,
                    )
                )
            continue
        for root in lerobot_roots(part):
            episodes = LeRobotDataset(root).split_range(source.split)
            for lo in range(episodes.start, episodes.stop, block_episodes):
                hi = min(lo + block_episodes, episodes.stop)
                blocks.append(Block(**common, format=fmt, path=str(root), start=lo, stop=hi, num_episodes=hi - lo))
    return blocks


def list_mixture_blocks(cfg: DataConfig) -> list[Block]:
    """Every block of every source of the selected mixture."""
    return [b for source in cfg.sources for b in list_blocks(source, cfg.block_episodes, cfg.entry_for(source))]


def skip_policy(cfg: DataConfig, source: SourceConfig, convention: str = "exact") -> SkipPolicy:
    """convention "reference": entries the reference filters after windowing (DROID) keep their episodes whole
    with the kept steps marked (Episode.metadata["keep_steps"]), instead of being cut into the kept pieces."""
    from lap.language_action import reference_convention

    keep = load_keep_ranges(source.keep_ranges) if source.keep_ranges else None
    after = convention == "reference" and reference_convention.keep_ranges_after_windows(source.entry)
    return SkipPolicy(
        max_skip_fraction=cfg.max_skip_fraction,
        skip_invalid=cfg.skip_invalid,
        success_only=cfg.success_only,
        keep_ranges=keep,
        keep_after_windows=after,
    )


def _count_unreadable(counter: SkipCounter, episode: str, num_steps: int, exc: DatasetError) -> None:
    """An episode whose files do not decode, skipped under `skip_invalid` (its steps as its data file holds them,
    not a metadata `length` nothing backs)."""
    counter.seen(num_steps)
    counter.skip("unreadable", episode, num_steps)
    logger.warning("skipped (skip_invalid): %s", exc)


def read_block(block: Block, policy: SkipPolicy, counter: SkipCounter, *, with_images: bool) -> Iterator[Episode]:
    """The standardized episodes of a block; skips are counted in `counter`.

    An episode the reader cannot decode (a corrupt video, frame table or record: DatasetError) fails the
    block, or with `policy.skip_invalid` is counted as an "unreadable" skip; a file broken beyond the episode
    (a TFRecord frame, the dataset's metadata) always fails.
    """
    entry = block.entry
    if block.format == "lerobot":
        dataset = LeRobotDataset(block.path)
        for index in range(block.start, block.stop):
            try:
                raw = lerobot_raw(dataset, index, videos=with_images)
            except DatasetError as exc:
                if not policy.skip_invalid:
                    raise
                _count_unreadable(counter, f"{block.path}:{index}", dataset.rows_present(index), exc)
                continue
            yield from standardize_counted(entry, raw, policy, counter, with_images=with_images)
        return
    info, leaves = rlds.load_builder(block.path)
    shard = rlds.list_shards(block.path, block.split, info)[block.start]
    skip = (lambda source, exc: _count_unreadable(counter, source, 0, exc)) if policy.skip_invalid else None
    for raw in rlds.iter_shard(shard, leaves, decode_images=with_images, on_bad_record=skip):
        yield from standardize_counted(entry, raw, policy, counter, with_images=with_images)


# --------------------------------------------------------------------------------------------------
# Splits and skip accounting
# --------------------------------------------------------------------------------------------------


def recording_id(episode_id: str) -> str:
    """The recording a piece belongs to: keep-range pieces ("<id>#<start>-<stop>") share their recording's id."""
    return episode_id.split("#", 1)[0]


def is_held_out(episode: Episode, cfg: DataConfig) -> bool:
    flag = episode.metadata.get("held_out", False)
    if not isinstance(flag, bool):
        raise ValueError(
            f"{episode.dataset} episode {episode.episode_id}: held_out must be true or false, got {flag!r}"
        )
    return flag or episode.embodiment in cfg.held_out_embodiments


def episode_split(source: str, episode: Episode, cfg: DataConfig, block: Block | None = None) -> str:
    """ "train", "val" or "eval/<embodiment>" (module docstring); `block` (the episode's) for val_episodes."""
    if is_held_out(episode, cfg):
        return f"eval/{episode.embodiment}"
    recording = recording_id(episode.episode_id)
    if stable_unit("split", cfg.split_seed, source, recording) < cfg.val_fraction:
        return "val"
    if not cfg.val_episodes or block is None or block.format != "lerobot":
        return "train"
    chosen = _val_recordings(block.path, block.split, source, cfg.split_seed, cfg.val_episodes)
    return "val" if recording in chosen else "train"


@functools.lru_cache(maxsize=256)
def _val_recordings(root: str, split: str, source: str, split_seed: int, count: int) -> frozenset[str]:
    """The `count` recordings of a LeRobot dataset with the smallest split hash (its episode keys, as
    lap.data.readers.sources.lerobot_episode_key writes them)."""
    keys = [lerobot_episode_key(Path(root).name, i) for i in LeRobotDataset(root).split_range(split)]
    return frozenset(sorted(keys, key=lambda key: stable_unit("split", split_seed, source, key))[:count])


def merge_skip_counts(parts: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """Sum SkipCounter.as_dict() records (blocks of one source); the first example of each reason is kept."""
    total = SkipCounter()
    for part in parts:
        total.episodes_seen += part["episodes_seen"]
        total.episodes_kept += part["episodes_kept"]
        total.steps_seen += part["steps_seen"]
        total.steps_kept += part["steps_kept"]
        total.skipped_episodes.update(part["skipped_episodes"])
        total.skipped_steps.update(part["skipped_steps"])
        for reason, example in part["examples"].items():
            total.examples.setdefault(reason, example)
    out = total.as_dict()
    # Steps a reader drops without a reason of its own (an entry's drop_first_steps) are named here,
    # so that seen = kept + skipped holds exactly.
    unnamed = out["steps_seen"] - out["steps_kept"] - sum(out["skipped_steps"].values())
    if unnamed:
        out["skipped_steps"] = dict(collections.Counter(out["skipped_steps"]) + {"entry_drop_first_steps": unnamed})
    return out


def check_skips(source: str, counts: dict[str, Any], max_skip_fraction: float) -> None:
    skipped = sum(n for reason, n in counts["skipped_episodes"].items() if reason != EXCLUDED)
    seen = counts["episodes_seen"]
    if seen and skipped / seen > max_skip_fraction:
        raise ValueError(
            f"source {source!r}: skipped {skipped} of {seen} episodes ({skipped / seen:.1%} > max_skip_fraction "
            f"{max_skip_fraction:.1%}): {counts['skipped_episodes']}; first of each: {counts['examples']}"
        )


# --------------------------------------------------------------------------------------------------
# Source versions
# --------------------------------------------------------------------------------------------------


def source_versions(source: SourceConfig, entry: DatasetEntry | None = None) -> list[dict[str, Any]]:
    """What identifies each directory of a source: format version and checksums of its metadata files (and of
    the kinematic model file its entry computes poses with)."""
    out = []
    if entry is not None and entry.kinematics is not None:
        model = Path(entry.kinematics.model)
        out.append({"path": str(model), "format": "kinematics_model", "sha256": sha256_file(model)})
    for part in _expand(source):
        if detect_format(part) == "rlds":
            info = part / "dataset_info.json"
            version = json.loads(info.read_text()).get("version")
            out.append({"path": str(part), "format": "rlds", "version": version, "info_sha256": sha256_file(info)})
            continue
        for root in lerobot_roots(part):
            info = root / "meta/info.json"
            side = root / "meta/lap.json"
            out.append(
                {
                    "path": str(root),
                    "format": "lerobot",
                    "version": json.loads(info.read_text()).get("codebase_version"),
                    "info_sha256": sha256_file(info),
                    "lap_meta_sha256": sha256_file(side) if side.is_file() else None,
                }
            )
    return out
