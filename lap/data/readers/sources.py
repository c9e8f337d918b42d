"""Raw episodes from a source directory, whatever its format, and the accounting of skipped ones.

An RLDS source is a prepared TFDS directory (dataset_info.json); a LeRobot source is a dataset
(meta/info.json) or a directory of them (the simulator writes one per embodiment and task). Both
yield `RawEpisode`s, so standardization sees one shape. Skips are counted by reason and bounded.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import json
import logging
import os
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from lap import PROJECT_NAME
from lap.data.errors import DatasetError
from lap.data.readers import rlds
from lap.data.readers.jsonfile import read_json
from lap.data.readers.lerobot import LeRobotDataset, is_lerobot_dataset
from lap.data.readers.lerobot_format import INFO_PATH
from lap.data.readers.raw import RawEpisode

logger = logging.getLogger(__name__)

SIDE_META = "meta/lap.json"
EXCLUDED = "excluded"
EPISODE_META = "episode_meta"
"""RawEpisode.metadata key of a LeRobot episode's lap/* meta/episodes/ columns (column -> value)."""
"""Skip reason of episodes an entry leaves out on purpose (keep_episodes): counted, but not toward the skip limit."""


class SkipLimitError(ValueError):
    """More episodes were skipped than the policy allows; the message carries the counts by reason."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class SkipPolicy:
    """Which episodes may be skipped (each one counted) instead of failing the run."""

    max_skip_fraction: float = 0.05  # of the episodes seen; beyond it the iteration raises SkipLimitError
    skip_invalid: bool = False  # count episodes that fail validation (non-finite pose, ...) or decoding, not raise
    success_only: bool = True  # apply the entry's success filter (DROID)
    keep_ranges: Mapping[str, Sequence[tuple[int, int]]] | None = None  # entry key -> [start, stop) step ranges
    keep_after_windows: bool = False  # reference convention (DROID): keep the episode whole, mark the kept steps


@dataclasses.dataclass
class SkipCounter:
    """Episodes and steps seen, kept and skipped (by reason); what a stage writes to its manifest."""

    episodes_seen: int = 0
    episodes_kept: int = 0
    steps_seen: int = 0
    steps_kept: int = 0
    skipped_episodes: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    skipped_steps: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    examples: dict[str, str] = dataclasses.field(default_factory=dict)  # reason -> first episode skipped for it

    def seen(self, num_steps: int) -> None:
        self.episodes_seen += 1
        self.steps_seen += num_steps

    def kept(self, num_steps: int) -> None:
        self.episodes_kept += 1
        self.steps_kept += num_steps

    def skip(self, reason: str, episode: str, num_steps: int, *, whole_episode: bool = True) -> None:
        if whole_episode:
            self.skipped_episodes[reason] += 1
        self.skipped_steps[reason] += num_steps
        self.examples.setdefault(reason, episode)
        logger.debug("skipped %s (%s, %d steps)", episode, reason, num_steps)

    @property
    def skip_fraction(self) -> float:
        skipped = sum(n for reason, n in self.skipped_episodes.items() if reason != EXCLUDED)
        return skipped / self.episodes_seen if self.episodes_seen else 0.0

    def check(self, max_skip_fraction: float, what: str) -> None:
        if self.skip_fraction > max_skip_fraction:
            raise SkipLimitError(
                f"{what}: skipped {sum(self.skipped_episodes.values())} of {self.episodes_seen} episodes "
                f"({self.skip_fraction:.1%} > max_skip_fraction {max_skip_fraction:.1%}): "
                f"{dict(self.skipped_episodes)}; first of each: {self.examples}"
            )

    def as_dict(self) -> dict[str, Any]:
        return {
            "episodes_seen": self.episodes_seen,
            "episodes_kept": self.episodes_kept,
            "steps_seen": self.steps_seen,
            "steps_kept": self.steps_kept,
            "skipped_episodes": dict(self.skipped_episodes),
            "skipped_steps": dict(self.skipped_steps),
            "skip_fraction": self.skip_fraction,
            "examples": dict(self.examples),
        }


# -- LeRobot ----------------------------------------------------------------------------------------


def _looks_like_lerobot(directory: Path, subdirs: list[str]) -> bool:
    """A directory with LeRobot's own subdirectories: meta/, or data/ with chunk-* inside."""
    return "meta" in subdirs or ("data" in subdirs and any((directory / "data").glob("chunk-*")))


def _walk(source_dir: Path) -> Iterator[tuple[Path, list[str]]]:
    """(directory, its subdirectories) at and below `source_dir`, symlinked directories followed.

    Each real directory is visited once (a link to an ancestor ends there, no loop). A dataset reached
    twice (two links to it) would be read twice, and a link that points nowhere may have been a dataset:
    both are a DatasetError naming the links."""
    seen: dict[Path, Path] = {}

    def fail(exc: OSError) -> None:
        raise DatasetError(f"{exc.filename}: cannot list the source directory: {exc.strerror}")

    for top, subdirs, files in os.walk(source_dir, followlinks=True, onerror=fail):
        here = Path(top)
        for name in files:
            if (here / name).is_symlink() and not (here / name).exists():
                link = here / name
                raise DatasetError(f"{link}: a symbolic link to {os.readlink(link)}, which does not exist")
        real = here.resolve()
        if real in seen:
            subdirs.clear()
            if is_lerobot_dataset(here):
                raise DatasetError(
                    f"{here}: the same dataset as {seen[real]} (links to {real}): its episodes would be read "
                    "twice; keep one path to each dataset in a source"
                )
            continue
        seen[real] = here
        yield here, subdirs


def lerobot_roots(source_dir: str | Path) -> list[Path]:
    """The LeRobot datasets at or below `source_dir`, sorted; symlinked dataset directories are followed.

    A directory below it that has LeRobot's layout (meta/, data/chunk-*) but no meta/info.json (a writer that
    never finalized, a deleted file) is a DatasetError naming it: skipping it would lose its episodes in silence.
    """
    source_dir = Path(source_dir)
    if is_lerobot_dataset(source_dir):
        return [source_dir]
    roots, unfinished = [], []
    for here, subdirs in _walk(source_dir):
        if is_lerobot_dataset(here):
            roots.append(here)
        elif _looks_like_lerobot(here, subdirs):
            unfinished.append(here)
        else:
            continue
        subdirs.clear()  # a dataset's own data/, meta/ and videos/ hold no further datasets
    if unfinished:
        raise DatasetError(
            f"{unfinished[0]}: has a LeRobot layout (meta/ or data/chunk-*) but no {INFO_PATH}: its writer never "
            f"finalized or the file was deleted; finish or remove it ({len(unfinished)} such directories below "
            f"{source_dir}, {len(roots)} complete datasets)"
        )
    if not roots:
        raise DatasetError(f"{source_dir}: no LeRobot dataset (meta/info.json) at or below this directory")
    return sorted(roots)


def _side_meta(root: Path) -> dict[str, Any] | None:
    path = root / SIDE_META
    if not path.is_file():
        return None
    side = read_json(path)
    if not isinstance(side, dict):
        raise DatasetError(f"{path}: expected a JSON object, got {type(side).__name__}")
    return side


def lerobot_episode_key(name: str, index: int) -> str:
    """The episode key (the standardized episode's id) of episode `index` of the LeRobot dataset `name`."""
    return f"{name}:{index}"


def lerobot_raw(dataset: LeRobotDataset, index: int, *, videos: bool = True, name: str | None = None) -> RawEpisode:
    """One LeRobot episode as a RawEpisode: frame features as steps, task and side meta as metadata.

    Its episode key is "<name>:<index>", `name` defaulting to the dataset directory's name.
    """
    episode = dataset.episode(index, videos=videos)
    steps = {k: v for k, v in episode.items() if k != "task" and k not in ("episode_index", "index", "task_index")}
    metadata: dict[str, Any] = {"task": episode["task"], "episode_index": index, "fps": dataset.fps}
    metadata["episode_key"] = lerobot_episode_key(name or dataset.root.name, index)
    metadata["robot_type"] = dataset.robot_type
    metadata["feature_names"] = feature_names(dataset.features)
    lap_columns = {k: v for k, v in dataset.episode_meta(index).items() if k.startswith(f"{PROJECT_NAME}/")}
    if lap_columns:  # the simulator's per-episode lap/* columns (lap/data/readers/variety.py), for the entry
        metadata[EPISODE_META] = lap_columns
    side = _side_meta(dataset.root)
    if side is not None:
        metadata[PROJECT_NAME] = side
    return RawEpisode(metadata=metadata, steps=steps, source=f"{dataset.root}:{index}")


def feature_names(features: Mapping[str, Mapping[str, Any]]) -> dict[str, list[str]]:
    """Column names of the LeRobot features that have them (info.json `names`: a list, or {"motors": [...]})."""
    out = {}
    for key, feature in features.items():
        names = feature.get("names")
        if isinstance(names, Mapping) and len(names) == 1:
            names = next(iter(names.values()))
        if isinstance(names, list) and names and all(isinstance(n, str) for n in names):
            out[key] = names
    return out


def iter_lerobot(
    source_dir: str | Path, split: str = "train", *, worker: tuple[int, int] = (0, 1), videos: bool = True
) -> Iterator[RawEpisode]:
    rank, world = worker
    position = 0
    source_dir = Path(source_dir)
    for root in lerobot_roots(source_dir):
        # Keys relative to the source: MolmoAct's household/train and tabletop/train stay distinct.
        name = root.name if root == source_dir else root.relative_to(source_dir).as_posix()
        with LeRobotDataset(root) as dataset:
            for index in dataset.split_range(split):
                if position % world == rank:
                    yield lerobot_raw(dataset, index, videos=videos, name=name)
                position += 1


# -- any format -------------------------------------------------------------------------------------


def detect_format(source_dir: str | Path) -> str:
    """ "rlds" (dataset_info.json) or "lerobot" (meta/info.json at or below)."""
    source_dir = Path(source_dir)
    if (source_dir / "dataset_info.json").is_file():
        return "rlds"
    if any(is_lerobot_dataset(here) or "meta" in subdirs for here, subdirs in _walk(source_dir)):
        return "lerobot"  # symlinked datasets included (lerobot_roots follows them too)
    raise DatasetError(f"{source_dir}: neither an RLDS builder directory nor a LeRobot dataset")


def iter_raw(
    source_dir: str | Path,
    fmt: str,
    split: str = "train",
    *,
    worker: tuple[int, int] = (0, 1),
    with_images: bool = True,
) -> Iterator[RawEpisode]:
    """Raw episodes of one split of a source, `worker=(rank, world)` taking its share."""
    if fmt == "rlds":
        return rlds.iter_raw_episodes(source_dir, split, worker=worker, decode_images=with_images)
    if fmt == "lerobot":
        return iter_lerobot(source_dir, split, worker=worker, videos=with_images)
    raise ValueError(f"source format must be 'rlds' or 'lerobot', got {fmt!r}")


def slice_raw(raw: RawEpisode, start: int, stop: int) -> RawEpisode:
    """Steps [start, stop) of an episode; the source gains a `#start-stop` suffix."""
    steps = {k: v[start:stop] for k, v in raw.steps.items()}
    metadata = dict(raw.metadata)
    if "episode_key" in metadata:
        metadata["episode_key"] = f"{metadata['episode_key']}#{start}-{stop}"
    return RawEpisode(metadata=metadata, steps=steps, source=f"{raw.source}#{start}-{stop}")


def disjoint_ranges(ranges: Sequence[tuple[int, int]]) -> bool:
    """Sorted [start, stop) ranges with 0 <= start < stop that do not overlap."""
    return all(0 <= a < b for a, b in ranges) and all(b0 <= a1 for (_, b0), (a1, _) in itertools.pairwise(ranges))


def load_keep_ranges(path: str | Path) -> dict[str, list[tuple[int, int]]]:
    """A keep-ranges file: {"<key>": [[start, stop], ...]} with [start, stop) step ranges (openpi's DROID filter)."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: cannot read keep ranges: {exc}") from None
    out = {}
    for key, ranges in raw.items():
        pairs = sorted((int(a), int(b)) for a, b in ranges)
        if not disjoint_ranges(pairs):
            raise ValueError(
                f"{path}: {key}: expected disjoint [start, stop) ranges with 0 <= start < stop, got {ranges}"
            )
        out[key] = pairs
    return out
