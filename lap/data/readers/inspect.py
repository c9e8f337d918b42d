"""`lap inspect`: what a dataset directory holds and what the model would be taught from it.

Prints the schema, episode count, fps, the per-episode training variety a simulator dataset records
(lap/data/readers/variety.py), a sample of instructions and the first language-actions of an episode, for an
RLDS builder directory or a LeRobot dataset (or a directory of them). The entry is a built-in one or one of
params.yaml's `data.entries`; `--suggest` proposes one (lap/data/readers/suggest.py).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np

from lap.data.entry import DatasetEntry
from lap.data.readers import rlds
from lap.data.readers.lerobot import LeRobotDataset
from lap.data.readers.sources import SIDE_META, SkipCounter, SkipPolicy, detect_format, iter_raw, lerobot_roots
from lap.data.readers.standardize import instructions, standardize_counted
from lap.data.readers.variety import episode_variety, variety_lines
from lap.data.table import TABLE, get_entry
from lap.language_action.config import LanguageActionConfig
from lap.language_action.motion import window_motion, window_steps_for
from lap.language_action.text import motion_to_text


def guess_entry(path: Path, fmt: str) -> str | None:
    """The table entry for a source when it can be told from the files: the simulator's side file, or an
    RLDS dataset whose name is an entry."""
    if fmt == "lerobot":
        return "sim" if all((root / SIDE_META).is_file() for root in lerobot_roots(path)) else None
    name = rlds.load_builder(path)[0].get("name")
    return name if name in TABLE else None


def _rlds_schema(path: Path) -> Iterator[str]:
    info, leaves = rlds.load_builder(path)
    yield f"RLDS dataset {info.get('name')} {info.get('version', '')} ({path})"
    for split in rlds.split_names(path):
        shards = rlds.list_shards(path, split, info)
        present, episodes = sum(s.path.is_file() for s in shards), sum(s.num_episodes for s in shards)
        yield f"  split {split}: {episodes} episodes in {len(shards)} shards ({present} present)"
    yield "  features:"
    for leaf in leaves:
        where = "step" if leaf.in_steps else "episode"
        enc = f" {leaf.encoding}" if leaf.encoding != "none" else ""
        yield f"    {leaf.key:<48} {where:<7} {leaf.kind:<6} {leaf.dtype}{list(leaf.shape)}{enc}"


def _lerobot_schema(path: Path) -> Iterator[str]:
    for root in lerobot_roots(path):
        ds = LeRobotDataset(root)
        info = ds.info
        yield (
            f"LeRobot {ds.version} dataset {root}: {ds.num_episodes} episodes, {info.get('total_frames')} frames, "
            f"{ds.fps} fps, robot_type {ds.robot_type}, {len(ds.tasks)} tasks"
        )
        for name, feature in ds.features.items():
            yield f"    {name:<48} {feature['dtype']:<8} {feature['shape']}"
        rows = episode_variety(ds)
        if rows is not None:
            yield from variety_lines(rows)


def _instruction_sample(path: Path, fmt: str, entry: DatasetEntry | None, split: str, count: int) -> list[str]:
    found: list[str] = []
    for raw in itertools.islice(iter_raw(path, fmt, split, with_images=False), 50):
        if entry is not None:
            texts = instructions(entry, raw)
        else:
            keys = [k for k in (*raw.steps, *raw.metadata) if "instruction" in k or k == "task"]
            values = [raw.steps.get(k, raw.metadata.get(k)) for k in keys]
            texts = [str(v if isinstance(v, str) else v[0]) for v in values if len(v)]
        found.extend(t for t in texts if t.strip() and t not in found)
        if len(found) >= count:
            break
    return found[:count]


def _language_actions(
    path: Path, entry: DatasetEntry, split: str, count: int, cfg: LanguageActionConfig
) -> Iterator[str]:
    counter = SkipCounter()
    policy = SkipPolicy(max_skip_fraction=1.0)
    for raw in iter_raw(path, entry.format, split, with_images=False):
        for ep in standardize_counted(entry, raw, policy, counter, with_images=False):
            steps = window_steps_for(ep.fps, cfg)
            yield f"episode {ep.episode_id}: {len(ep)} steps, {ep.fps:g} fps, embodiment {ep.embodiment}"
            yield f"  instruction {ep.instruction!r}; first language-actions ({steps}-step window):"
            for frame in ("base", "end_effector"):
                motion = window_motion(ep.ee_pos, ep.ee_rot, ep.gripper, steps, frame=frame, alignment=ep.alignment)
                for t, text in enumerate(motion_to_text(motion[:count], cfg)):
                    yield f"    {frame:<12} t={t:<3} {text}"
            return
    yield f"no episode of {path} standardizes with entry {entry.name!r}: skipped {dict(counter.skipped_episodes)}"


def export_episode(path: str | Path, entry: DatasetEntry, out: str | Path, *, split: str = "train") -> str:
    """Write the first episode that standardizes with `entry` as an .npz track for `lap describe` (ee_pos,
    ee_rot, gripper, fps, alignment); returns its episode id."""
    policy = SkipPolicy(max_skip_fraction=1.0)
    for raw in iter_raw(path, entry.format, split, with_images=False):
        for ep in standardize_counted(entry, raw, policy, SkipCounter(), with_images=False):
            np.savez(out, ee_pos=ep.ee_pos, ee_rot=ep.ee_rot, gripper=ep.gripper, fps=ep.fps, alignment=ep.alignment)
            return ep.episode_id
    raise ValueError(f"no episode of {path} standardizes with entry {entry.name!r}")


def inspect_source(
    path: str | Path,
    *,
    entry: str | None = None,
    split: str = "train",
    num_instructions: int = 5,
    num_actions: int = 5,
    cfg: LanguageActionConfig | None = None,
    entries: Mapping[str, DatasetEntry] | None = None,
) -> Iterator[str]:
    """Lines of the report for the dataset at `path`; `entries`: params.yaml's data.entries, besides the built-in."""
    path = Path(path)
    chosen = get_entry(entry, entries) if entry is not None else None  # fail before printing anything
    fmt = detect_format(path)
    yield from _rlds_schema(path) if fmt == "rlds" else _lerobot_schema(path)
    if chosen is None and (guessed := guess_entry(path, fmt)) is not None:
        chosen = get_entry(guessed)
    if chosen is not None:
        fps = f" (fps {chosen.fps:g})" if chosen.fps else ""
        pose = "forward kinematics of " + chosen.kinematics.model if chosen.kinematics else "a stored pose"
        yield f"standardization entry: {chosen.name}{fps}, end-effector pose from {pose}"
    yield f"sample of instructions ({split}):"
    for text in _instruction_sample(path, fmt, chosen, split, num_instructions):
        yield f"    {text}"
    if chosen is None:
        yield (
            "no standardization entry known for this source: pass --entry NAME (docs/data.md), or let "
            "--suggest propose one (docs/your-data.md)"
        )
        return
    yield from _language_actions(path, chosen, split, num_actions, cfg or LanguageActionConfig())
