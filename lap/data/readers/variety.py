"""The per-episode training variety a dataset records in its meta/episodes/ parquet (the simulator writes it:
lap/sim/variety.py): gripper model, wrist camera offset and tilt, link colours, mount height, control rate and
action convention.
Read and checked here; `lap inspect` summarizes it.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterator
from typing import Any

from lap.data.conventions import ACTION_CONVENTION, ACTION_CONVENTIONS
from lap.data.errors import DatasetError
from lap.data.readers.lerobot import LeRobotDataset
from lap.data.readers.lerobot_format import EPISODES_DIR

__all__ = ["ACTION_CONVENTION", "ACTION_CONVENTIONS", "COLUMNS", "episode_variety", "variety_lines"]

FIELDS = (
    "gripper",
    "wrist_camera_offset_m",
    "wrist_camera_tilt_deg",
    "link_colour_seed",
    "link_rgba_mean",
    "mount_height_m",
    "fps",
    "action_convention",
)
"""What each episode records, in meta/episodes/ order."""
COLUMNS = {field: f"lap/{field}" for field in FIELDS}
"""Field -> meta/episodes/ column."""
_VECTORS = {"wrist_camera_offset_m": 3, "wrist_camera_tilt_deg": 2, "link_rgba_mean": 4}


def _check(field: str, value: Any) -> str | None:
    """What is wrong with one field's value, or None."""
    if field in ("gripper", "action_convention"):
        return None if isinstance(value, str) and value else "a non-empty string"
    if field == "fps":
        return None if isinstance(value, int) and value > 0 else "a positive integer"
    if field == "link_colour_seed":
        return None if value is None or (isinstance(value, int) and value >= 0) else "null or an integer >= 0"
    if field == "mount_height_m":
        return None if isinstance(value, float | int) and math.isfinite(value) else "a finite number"
    n = _VECTORS[field]
    ok = isinstance(value, list) and len(value) == n
    ok = ok and all(isinstance(v, float | int) and math.isfinite(v) for v in value)
    return None if ok else f"a list of {n} finite numbers"


def episode_variety(dataset: LeRobotDataset) -> list[dict[str, Any]] | None:
    """Each episode's variety (field -> value, COLUMNS' fields), or None when the dataset records none (no
    lap/gripper column: not the simulator's, or recorded before it wrote variety)."""
    if COLUMNS["gripper"] not in dataset.episode_meta(0):
        return None
    out = []
    for i in range(dataset.num_episodes):
        row = dataset.episode_meta(i)
        values = {}
        for field, column in COLUMNS.items():
            where = f"{dataset.root / EPISODES_DIR}: episode {i}: field {column!r}"
            if column not in row:
                raise DatasetError(f"{where}: missing (episode 0 has it; expected every episode to)")
            expected = _check(field, row[column])
            if expected is not None:
                raise DatasetError(f"{where}: expected {expected}, got {row[column]!r:.80}")
            values[field] = row[column]
        out.append(values)
    return out


def _counts(values: list[Any]) -> str:
    return ", ".join(f"{v} x{n}" for v, n in sorted(Counter(values).items(), key=lambda kv: (-kv[1], str(kv[0]))))


def _ranges(vectors: list[list[float]], axes: str, unit: str) -> str:
    parts = [f"{a} [{min(v[k] for v in vectors):+.4f}, {max(v[k] for v in vectors):+.4f}]" for k, a in enumerate(axes)]
    return ", ".join(parts) + f" {unit}"


def variety_lines(rows: list[dict[str, Any]]) -> Iterator[str]:
    """The report of `lap inspect`: distinct values with episode counts, or each axis's min/max."""
    yield f"  training variety ({len(rows)} episodes, meta/episodes/ lap/* columns):"
    yield f"    {'gripper':<22} {_counts([r['gripper'] for r in rows])}"
    yield f"    {'wrist camera offset':<22} {_ranges([r['wrist_camera_offset_m'] for r in rows], 'xyz', 'm')}"
    yield f"    {'wrist camera tilt':<22} {_ranges([r['wrist_camera_tilt_deg'] for r in rows], 'xy', 'deg')}"
    colours = ["nominal" if r["link_colour_seed"] is None else "jittered" for r in rows]
    rgba = _ranges([r["link_rgba_mean"] for r in rows], "rgba", "(mean over the link geoms)")
    yield f"    {'link colours':<22} {_counts(colours)}; {rgba}"
    mount = [r["mount_height_m"] for r in rows]
    yield f"    {'mount height change':<22} [{min(mount):+.4f}, {max(mount):+.4f}] m"
    yield f"    {'fps':<22} {_counts([r['fps'] for r in rows])}"
    yield f"    {'action convention':<22} {_counts([r['action_convention'] for r in rows])}"
