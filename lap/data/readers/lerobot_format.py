"""The LeRobot dataset layout (v2.0/v2.1 and v3.0) shared by the reader and the writer.

Paths, feature declarations and the statistics LeRobot keeps in meta/stats.json and per episode.
See docs/data.md for the format and where each rule comes from (lerobot `datasets/utils.py`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import string
from pathlib import Path
from typing import Any

import numpy as np

from lap.data.errors import DatasetError
from lap.data.readers.jsonfile import read_json

CODEBASE_VERSION = "v3.0"
SUPPORTED_VERSIONS = ("v2.0", "v2.1", "v3.0")

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
EPISODES_PATH = EPISODES_DIR + "/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
LEGACY_EPISODES_PATH = "meta/episodes.jsonl"
LEGACY_TASKS_PATH = "meta/tasks.jsonl"

DEFAULT_CHUNK_SIZE = 1000
"""Files per chunk directory."""
DEFAULT_DATA_FILE_SIZE_MB = 100
DEFAULT_VIDEO_FILE_SIZE_MB = 200

# Columns every LeRobot frame table carries, whatever the user features are.
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
NUMERIC_DTYPES = ("float32", "float64", "int32", "int64", "uint8", "bool")
FPS_TOLERANCE = 0.01
"""Relative difference allowed between info.json's fps, the timestamps' frame period and a video's frame rate."""
TEMPLATE_FIELDS = {
    ("v3.0", "data_path"): ("chunk_index", "file_index"),
    ("v3.0", "video_path"): ("video_key", "chunk_index", "file_index"),
    ("v2.x", "data_path"): ("episode_chunk", "episode_index"),
    ("v2.x", "video_path"): ("episode_chunk", "video_key", "episode_index"),
}
"""The fields each path template of info.json may name (LeRobot's DEFAULT_*_PATH of each version)."""
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}


@dataclasses.dataclass(frozen=True)
class FeatureSpec:
    """One user feature: `video` (uint8 [H, W, 3] frames, stored as mp4) or a numeric vector."""

    dtype: str  # "video" or one of NUMERIC_DTYPES
    shape: tuple[int, ...]  # per frame: (H, W, 3) for video, (N,) for vectors
    names: tuple[str, ...] | None = None  # optional per-dimension names (vectors)

    def __post_init__(self) -> None:
        object.__setattr__(self, "shape", tuple(int(s) for s in self.shape))
        if self.dtype == "video":
            if len(self.shape) != 3 or self.shape[2] != 3 or self.shape[0] % 2 or self.shape[1] % 2:
                raise ValueError(f"video feature shape must be (H, W, 3) with even H and W, got {self.shape}")
        elif self.dtype in NUMERIC_DTYPES:
            if len(self.shape) != 1 or self.shape[0] < 1:
                raise ValueError(f"{self.dtype} feature shape must be (N,) with N >= 1, got {self.shape}")
        else:
            raise ValueError(f"feature dtype must be 'video' or one of {NUMERIC_DTYPES}, got {self.dtype!r}")

    @property
    def is_video(self) -> bool:
        return self.dtype == "video"

    def to_info(self) -> dict[str, Any]:
        names = list(self.names) if self.names else (["height", "width", "channels"] if self.is_video else None)
        return {"dtype": self.dtype, "shape": list(self.shape), "names": names}


# -- reading meta/info.json -------------------------------------------------------------------------


def _is_count(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def is_number(value: Any) -> bool:
    """A JSON number (not a bool), finite."""
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _check_feature(path: Path, name: str, feature: Any, fps: float) -> None:
    where = f"{path}: features.{name}"
    if not isinstance(feature, dict) or not isinstance(feature.get("dtype"), str):
        raise DatasetError(f"{where}: expected an object with a dtype string, got {feature!r:.80}")
    shape = feature.get("shape")
    if not isinstance(shape, list) or not shape or not all(_is_count(d) for d in shape):
        raise DatasetError(f"{where}: shape must be a non-empty list of sizes, got {shape!r:.60}")
    info = feature.get("info")
    video_fps = info.get("video.fps") if isinstance(info, dict) else None
    if video_fps is not None and (not is_number(video_fps) or abs(video_fps / fps - 1) > FPS_TOLERANCE):
        raise DatasetError(f"{where}: info video.fps is {video_fps!r:.40}, but fps is {fps:g}")


def load_info(root: Path) -> dict[str, Any]:
    """meta/info.json, checked for what the reader relies on: version, fps, features, path templates.

    Raises DatasetError naming the file and the field (`fps: "ten"` is an error here, not a numpy traceback
    later)."""
    path = root / INFO_PATH
    if not path.is_file():
        raise DatasetError(f"{root}: no {INFO_PATH} (not a LeRobot dataset, or its writer never finalized)")
    info = read_json(path)
    if not isinstance(info, dict):
        raise DatasetError(f"{path}: expected a JSON object, got {type(info).__name__}")
    version = info.get("codebase_version", "")
    if version not in SUPPORTED_VERSIONS:
        raise DatasetError(f"{path}: codebase_version {version!r:.40}, expected one of {SUPPORTED_VERSIONS}")
    fps = info.get("fps")
    if not is_number(fps) or fps <= 0:
        raise DatasetError(f"{path}: fps must be a positive number (frames per second), got {fps!r:.40}")
    features = info.get("features")
    if not isinstance(features, dict) or not features:
        raise DatasetError(f"{path}: features must be a non-empty object, got {features!r:.60}")
    for name, feature in features.items():
        _check_feature(path, name, feature, fps)
    templates = ["data_path"] + (["video_path"] if any(f["dtype"] == "video" for f in features.values()) else [])
    for key in templates:
        if not isinstance(info.get(key), str):
            raise DatasetError(f"{path}: {key} must be a path template string, got {info.get(key)!r:.60}")
        _check_template(path, key, info[key], TEMPLATE_FIELDS["v3.0" if version == "v3.0" else "v2.x", key])
    if version != CODEBASE_VERSION and not (_is_count(info.get("chunks_size")) and info["chunks_size"] > 0):
        raise DatasetError(f"{path}: chunks_size must be a positive integer, got {info.get('chunks_size')!r:.40}")
    if not isinstance(info.get("robot_type"), str | None):
        raise DatasetError(f"{path}: robot_type must be a string, got {info['robot_type']!r:.40}")
    if not isinstance(info.get("splits"), dict | None):
        raise DatasetError(f"{path}: splits must be an object of 'start:stop' ranges, got {info['splits']!r:.60}")
    return info


def _check_template(path: Path, key: str, template: str, fields: tuple[str, ...]) -> None:
    """A path template names only `fields`, plainly (no `{chunk_index.attr}` or `{x[0]}`), and formats."""
    try:
        names = [name for _, name, _, _ in string.Formatter().parse(template) if name is not None]
    except ValueError as exc:
        raise DatasetError(f"{path}: {key} {template!r:.80}: not a format template: {exc}") from None
    unknown = [name for name in names if name not in fields]
    if unknown:
        raise DatasetError(f"{path}: {key} {template!r:.80}: field {unknown[0]!r:.40}, expected only {fields}")
    try:
        template.format(**{name: "key" if name == "video_key" else 0 for name in fields})
    except (ValueError, TypeError, LookupError, AttributeError) as exc:  # "{chunk_index:zz}", "{x:>{nope}}"
        raise DatasetError(f"{path}: {key} {template!r:.80}: does not format with integer indices: {exc!r}") from None


def check_episode_rows(rows: Any, path: Path, keys: tuple[str, ...] = ()) -> list[dict[str, Any]]:
    """Episode metadata rows (episodes.jsonl, meta/episodes/*.parquet) in file order, each with an integer
    episode_index and length (and `keys`)."""
    for n, row in enumerate(rows):
        if not isinstance(row, dict) or not all(_is_count(row.get(k)) for k in ("episode_index", "length")):
            raise DatasetError(f"{path}: row {n}: expected episode_index and length as counts, got {row!r:.100}")
        missing = [k for k in keys if row.get(k) is None]
        if missing:
            raise DatasetError(f"{path}: row {n}: episode {row['episode_index']}: no {missing}")
    return list(rows)


def index_episodes(files: list[tuple[Path, list[dict[str, Any]]]], info: dict[str, Any], root: Path) -> list[dict]:
    """The episode rows of every metadata file, sorted: each episode_index once, and every one of
    0 .. total_episodes - 1 present (info.json's total_episodes, or the number of rows when it has none).

    A repeated row would be read twice and the episode it displaces never; a DatasetError names the file, the
    row, the field and what was expected."""
    first: dict[int, tuple[Path, int]] = {}
    for path, rows in files:
        for n, row in enumerate(rows):
            index = row["episode_index"]
            if index in first:
                seen_path, seen_n = first[index]
                raise DatasetError(
                    f"{path}: row {n}: episode_index {index} repeats {seen_path} row {seen_n}; expected each "
                    "episode once"
                )
            first[index] = (path, n)
    total = info.get("total_episodes")
    expected = total if _is_count(total) else len(first)
    where = f"{root / INFO_PATH}'s total_episodes {total}" if _is_count(total) else f"{len(first)} rows"
    for index, (path, n) in first.items():
        if index >= expected:
            raise DatasetError(f"{path}: row {n}: episode_index {index}, expected 0 .. {expected - 1} ({where})")
    if len(first) < expected:
        gap = next(i for i in range(expected) if i not in first)
        names = ", ".join(str(p) for p, _ in files) if len(files) <= 3 else f"{files[0][0].parent.parent}/*"
        raise DatasetError(
            f"{names}: no row with episode_index {gap}: expected episodes 0 .. {expected - 1} ({where}), "
            f"found {len(first)}"
        )
    return sorted((row for _, rows in files for row in rows), key=lambda r: r["episode_index"])


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write to a sibling temporary file, then rename: readers never see a half-written file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_json_atomic(path: Path, obj: Any) -> None:
    write_bytes_atomic(path, (json.dumps(obj, indent=4) + "\n").encode())


def _image_sample(frames_THW3: np.ndarray) -> np.ndarray:
    """A bounded subsample (at most ~32 frames of ~64 x 64 pixels) as float64 in [0, 1]: image
    statistics are per channel, so a few hundred thousand values pin them down."""
    step_t = max(1, frames_THW3.shape[0] // 32)
    step_px = max(1, max(frames_THW3.shape[1:3]) // 64)
    return frames_THW3[::step_t, ::step_px, ::step_px].astype(np.float64) / 255.0


def episode_stats(values: np.ndarray, spec: FeatureSpec | None) -> dict[str, np.ndarray]:
    """LeRobot's per-episode statistics: per-dimension for vectors, per-channel [3, 1, 1] for video."""
    if spec is not None and spec.is_video:
        flat = _image_sample(values).reshape(-1, 3)
        shape = (3, 1, 1)
    else:
        flat = values.reshape(values.shape[0], -1).astype(np.float64)
        shape = flat.shape[1:]
    quantiles = np.quantile(flat, list(QUANTILES.values()), axis=0)  # one partition for all five
    stats = {
        "min": flat.min(axis=0),
        "max": flat.max(axis=0),
        "mean": flat.mean(axis=0),
        "std": flat.std(axis=0),
        **dict(zip(QUANTILES, quantiles, strict=True)),
    }
    out = {k: v.reshape(shape) for k, v in stats.items()}
    out["count"] = np.array([values.shape[0]], dtype=np.int64)
    return out


def aggregate_stats(per_episode: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Dataset statistics from per-episode ones: exact min/max/mean/std; count-weighted mean quantiles.

    Pooled quantiles would need every value at once; like lerobot, the aggregate quantiles are an
    approximation (exact for a single episode).
    """
    counts = np.array([s["count"][0] for s in per_episode], dtype=np.float64)
    w = (counts / counts.sum()).reshape(-1, *([1] * per_episode[0]["mean"].ndim))
    means = np.stack([s["mean"] for s in per_episode])
    mean = (w * means).sum(axis=0)
    second = (w * (np.stack([s["std"] for s in per_episode]) ** 2 + means**2)).sum(axis=0)
    out = {
        "min": np.stack([s["min"] for s in per_episode]).min(axis=0),
        "max": np.stack([s["max"] for s in per_episode]).max(axis=0),
        "mean": mean,
        "std": np.sqrt(np.maximum(second - mean**2, 0.0)),
        "count": np.array([int(counts.sum())], dtype=np.int64),
    }
    for k in QUANTILES:
        out[k] = (w * np.stack([s[k] for s in per_episode])).sum(axis=0)
    return out


def stats_to_json(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {key: {k: v.tolist() for k, v in feat.items()} for key, feat in stats.items()}
