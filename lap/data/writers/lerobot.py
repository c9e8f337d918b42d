"""Write LeRobot v3.0 datasets (what the simulator records its demonstrations through).

Many episodes share one data parquet file and one mp4 per camera, rolled over at the LeRobot size
limits. Every file is written under a `.partial` name and renamed when complete; meta/info.json is
written last, so a dataset without it is incomplete. Legend: T frames in an episode.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from lap.data.readers import lerobot_format as fmt
from lap.data.readers.lerobot_format import FeatureSpec
from lap.data.video import VideoAppender, VideoEncoder, probe_video

logger = logging.getLogger(__name__)


def _next_file(chunk: int, file: int, chunk_size: int) -> tuple[int, int]:
    return (chunk + 1, 0) if file == chunk_size - 1 else (chunk, file + 1)


def _size(path: Path) -> int:
    return path.stat().st_size if path.exists() else 0


def _column(values: np.ndarray, spec: FeatureSpec) -> pa.Array:
    """Shape (1,) features are scalar columns and longer vectors fixed-size lists, as LeRobot stores them."""
    flat = pa.array(np.ascontiguousarray(values).reshape(-1))
    return flat if spec.shape == (1,) else pa.FixedSizeListArray.from_arrays(flat, spec.shape[0])


class _RollingParquet:
    """The current data parquet file; a new one starts once it passes the size limit."""

    def __init__(self, root: Path, max_bytes: int, chunk_size: int) -> None:
        self.root, self.max_bytes, self.chunk_size = root, max_bytes, chunk_size
        self.chunk, self.file = 0, 0
        self._writer: pq.ParquetWriter | None = None
        self._path: Path | None = None

    def append(self, table: pa.Table) -> tuple[int, int]:
        if self._writer is None:
            self._path = self.root / fmt.DATA_PATH.format(chunk_index=self.chunk, file_index=self.file)
            self._path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = pq.ParquetWriter(self._path.with_name(self._path.name + ".partial"), table.schema)
        self._writer.write_table(table)
        where = (self.chunk, self.file)
        if _size(self._path.with_name(self._path.name + ".partial")) >= self.max_bytes:
            self.close()
            self.chunk, self.file = _next_file(self.chunk, self.file, self.chunk_size)
        return where

    def close(self, *, complete: bool = True) -> None:
        if self._writer is not None:
            self._writer.close()
            if complete:
                os.replace(self._path.with_name(self._path.name + ".partial"), self._path)
            self._writer = None


class _RollingVideo:
    """The current mp4 of one camera: each episode is encoded on its own, then appended by remuxing."""

    def __init__(self, root: Path, key: str, spec: FeatureSpec, max_bytes: int, chunk_size: int, **codec: Any) -> None:
        self.root, self.key, self.spec, self.max_bytes, self.chunk_size = root, key, spec, max_bytes, chunk_size
        self.codec = codec
        self.chunk, self.file = 0, 0
        self._appender: VideoAppender | None = None
        self.first_file: Path | None = None

    def _path(self) -> Path:
        return self.root / fmt.VIDEO_PATH.format(video_key=self.key, chunk_index=self.chunk, file_index=self.file)

    def append(self, frames_THW3: np.ndarray, fps: int) -> dict[str, Any]:
        path = self._path()
        path.parent.mkdir(parents=True, exist_ok=True)
        segment = path.with_name(path.name + ".episode.partial")
        h, w, _ = self.spec.shape
        encoder = VideoEncoder(segment, fps=fps, height=h, width=w, **self.codec)
        encoder.write(frames_THW3)
        encoder.close()
        # LeRobot's rule: a new file once the current one plus this episode reaches the limit.
        if self._appender is not None and self._appender.num_bytes + segment.stat().st_size >= self.max_bytes:
            self.close()
            self.chunk, self.file = _next_file(self.chunk, self.file, self.chunk_size)
            path = self._path()
            path.parent.mkdir(parents=True, exist_ok=True)
            segment = segment.rename(path.with_name(path.name + ".episode.partial"))
        if self._appender is None:
            self._appender = VideoAppender(path.with_name(path.name + ".partial"), fps=fps)
        start_s, end_s = self._appender.append(segment)
        segment.unlink()
        if round((end_s - start_s) * fps) != len(frames_THW3):
            raise RuntimeError(f"{path}: appended {round((end_s - start_s) * fps)} frames, expected {len(frames_THW3)}")
        prefix = f"videos/{self.key}/"
        return {
            prefix + "chunk_index": self.chunk,
            prefix + "file_index": self.file,
            prefix + "from_timestamp": start_s,
            prefix + "to_timestamp": end_s,
        }

    def close(self, *, complete: bool = True) -> None:
        if self._appender is not None:
            self._appender.close()
            if complete:
                final = self._path()
                os.replace(self._appender.path, final)
                self.first_file = self.first_file or final
            self._appender = None


class LeRobotWriter:
    """Record episodes into a new LeRobot v3.0 dataset at `root`; call `finalize()` when done.

    Video: `video_codec` (libsvtav1, LeRobot's default), `crf`, keyframe interval `gop` and encoder
    `preset` (None: the encoder's default). Each episode is encoded on its own and starts with a
    keyframe. Files roll over at `data_file_size_mb` / `video_file_size_mb`, `chunk_size` per chunk.
    """

    def __init__(
        self,
        root: str | Path,
        *,
        fps: int,
        robot_type: str | None,
        features: Mapping[str, FeatureSpec],
        video_codec: str = "libsvtav1",
        crf: int = 30,
        gop: int = 2,
        pix_fmt: str = "yuv420p",
        preset: int | None = None,
        data_file_size_mb: float = fmt.DEFAULT_DATA_FILE_SIZE_MB,
        video_file_size_mb: float = fmt.DEFAULT_VIDEO_FILE_SIZE_MB,
        chunk_size: int = fmt.DEFAULT_CHUNK_SIZE,
    ) -> None:
        self.root = Path(root)
        if (self.root / fmt.INFO_PATH).exists():
            raise ValueError(f"{self.root}: already holds a LeRobot dataset (meta/info.json exists)")
        if not isinstance(fps, int) or fps <= 0:
            raise ValueError(f"{self.root}: fps must be a positive int, got {fps!r}")
        _check_feature_names(self.root, features)
        self.fps, self.robot_type, self.features = fps, robot_type, dict(features)
        self.chunk_size = chunk_size
        self._sizes_mb = (data_file_size_mb, video_file_size_mb)
        self._data = _RollingParquet(self.root, int(data_file_size_mb * 2**20), chunk_size)
        codec = {"codec": video_codec, "crf": crf, "gop": gop, "pix_fmt": pix_fmt, "preset": preset}
        self._videos = {
            key: _RollingVideo(self.root, key, spec, int(video_file_size_mb * 2**20), chunk_size, **codec)
            for key, spec in self.features.items()
            if spec.is_video
        }
        self._tasks: dict[str, int] = {}
        self._episodes: list[dict[str, Any]] = []
        self._stats: list[dict[str, dict[str, np.ndarray]]] = []
        self._num_frames = 0
        self._closed: str | None = None  # why no more episodes can be written: finalized / aborted

    def __enter__(self) -> LeRobotWriter:
        return self

    def __exit__(self, exc_type: Any, *_: Any) -> None:
        if self._closed is None and exc_type is None:
            self.finalize()
        elif self._closed is None:
            self.abort()

    def abort(self) -> None:
        """Close open files without completing them: the dataset stays incomplete (no info.json)."""
        self._data.close(complete=False)
        for video in self._videos.values():
            video.close(complete=False)
        self._closed = "aborted"

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    def _check_open(self) -> None:
        if self._closed is not None:
            raise ValueError(f"{self.root}: the writer is {self._closed}; no more episodes can be written")

    def add_episode(self, frames: Mapping[str, np.ndarray], task: str, *, meta: Mapping[str, Any] | None = None) -> int:
        """Append one episode (feature -> array stacked over T frames); returns its episode index. `meta`: extra
        columns of the episode's meta/episodes/ row (JSON-like values; names must not be LeRobot's own).

        Bad input raises ValueError and leaves the writer as it was. A failure while writing (disk,
        encoder) aborts the writer, since the files may then hold part of the episode.
        """
        self._check_open()
        index = len(self._episodes)
        num_frames = _validate_episode(self.root, index, frames, task, self.features)
        meta = dict(meta or {})
        reserved = [k for k in meta if k in _EPISODE_COLUMNS or k.split("/")[0] in ("data", "videos", "stats", "meta")]
        if reserved:
            raise ValueError(f"{self.root}: episode {index}: meta columns {reserved} are LeRobot's own")
        try:
            self._write_episode(frames, task, index, num_frames, meta)
        except BaseException as exc:
            self.abort()
            self._closed = f"aborted after a failure writing episode {index} ({type(exc).__name__}: {exc})"
            raise
        logger.debug("%s: episode %d, %d frames, task %r", self.root, index, num_frames, task)
        return index

    def _write_episode(
        self, frames: Mapping[str, np.ndarray], task: str, index: int, num_frames: int, meta: Mapping[str, Any]
    ) -> None:
        task_index = self._tasks.get(task, len(self._tasks))
        table, columns = self._frame_table(frames, num_frames, index, task_index)
        chunk, file = self._data.append(table)
        row: dict[str, Any] = {"episode_index": index, "tasks": [task], "length": num_frames}
        row.update({"data/chunk_index": chunk, "data/file_index": file})
        row.update({"dataset_from_index": self._num_frames, "dataset_to_index": self._num_frames + num_frames})
        for key, video in self._videos.items():
            row.update(video.append(frames[key], self.fps))
        row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        stats = {key: fmt.episode_stats(columns[key], self.features.get(key)) for key in columns}
        stats.update({key: fmt.episode_stats(frames[key], self.features[key]) for key in self._videos})
        row.update({f"stats/{k}/{name}": v.tolist() for k, s in stats.items() for name, v in s.items()})
        row.update(meta)
        self._tasks.setdefault(task, task_index)
        self._episodes.append(row)
        self._stats.append(stats)
        self._num_frames += num_frames

    def _frame_table(
        self, frames: Mapping[str, np.ndarray], num_frames: int, index: int, task_index: int
    ) -> tuple[pa.Table, dict[str, np.ndarray]]:
        frame_index = np.arange(num_frames, dtype=np.int64)
        columns = {key: np.asarray(frames[key]) for key, spec in self.features.items() if not spec.is_video}
        columns["timestamp"] = (frame_index / self.fps).astype(np.float32)
        columns["frame_index"] = frame_index
        columns["episode_index"] = np.full(num_frames, index, dtype=np.int64)
        columns["index"] = frame_index + self._num_frames
        columns["task_index"] = np.full(num_frames, task_index, dtype=np.int64)
        scalar = FeatureSpec(dtype="int64", shape=(1,))
        arrays = {key: _column(values, self.features.get(key, scalar)) for key, values in columns.items()}
        return pa.table(arrays), columns

    def finalize(self) -> None:
        """Close the data and video files and write the metadata (info.json last)."""
        self._check_open()
        if not self._episodes:
            raise ValueError(f"{self.root}: no episodes were added")
        self._data.close()
        for video in self._videos.values():
            video.close()
        self._write_episodes()
        self._write_tasks()
        all_keys = self._stats[0].keys()
        stats = {key: fmt.aggregate_stats([s[key] for s in self._stats]) for key in all_keys}
        fmt.write_json_atomic(self.root / fmt.STATS_PATH, fmt.stats_to_json(stats))
        fmt.write_json_atomic(self.root / fmt.INFO_PATH, self._info())
        self._closed = "finalized"
        logger.info("%s: wrote %d episodes, %d frames", self.root, len(self._episodes), self._num_frames)

    def _write_episodes(self) -> None:
        path = self.root / fmt.EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self._episodes), path.with_name(path.name + ".partial"))
        os.replace(path.with_name(path.name + ".partial"), path)

    def _write_tasks(self) -> None:
        # The task string is the pandas index (LeRobot's layout); an object index keeps the pandas
        # metadata readable by pandas 2, which lerobot pins.
        tasks = pd.DataFrame(
            {"task_index": list(self._tasks.values())}, index=pd.Index(list(self._tasks), dtype=object)
        )
        path = self.root / fmt.TASKS_PATH
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pandas(tasks), path.with_name(path.name + ".partial"))
        os.replace(path.with_name(path.name + ".partial"), path)

    def _info(self) -> dict[str, Any]:
        features = {key: spec.to_info() for key, spec in self.features.items()}
        for key, video in self._videos.items():
            features[key]["info"] = probe_video(video.first_file)
        features.update(fmt.DEFAULT_FEATURES)
        return {
            "codebase_version": fmt.CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": len(self._episodes),
            "total_frames": self._num_frames,
            "total_tasks": len(self._tasks),
            "chunks_size": self.chunk_size,
            "data_files_size_in_mb": self._sizes_mb[0],
            "video_files_size_in_mb": self._sizes_mb[1],
            "fps": self.fps,
            "splits": {"train": f"0:{len(self._episodes)}"},
            "data_path": fmt.DATA_PATH,
            "video_path": fmt.VIDEO_PATH if self._videos else None,
            "features": features,
        }


_EPISODE_COLUMNS = ("episode_index", "tasks", "length", "dataset_from_index", "dataset_to_index")
"""LeRobot's own meta/episodes/ columns (besides the data/, videos/, stats/ and meta/ prefixed ones)."""


def _check_feature_names(root: Path, features: Mapping[str, FeatureSpec]) -> None:
    if not features:
        raise ValueError(f"{root}: at least one feature is required")
    for key, spec in features.items():
        if key in fmt.DEFAULT_FEATURES or key == "task":
            raise ValueError(f"{root}: feature name {key!r} is reserved by the LeRobot format")
        if "/" in key:
            raise ValueError(f"{root}: feature name {key!r} must not contain '/'")
        if not isinstance(spec, FeatureSpec):
            raise ValueError(f"{root}: feature {key!r} must be a FeatureSpec, got {type(spec).__name__}")


def _validate_episode(
    root: Path, index: int, frames: Mapping[str, Any], task: str, features: Mapping[str, FeatureSpec]
) -> int:
    """The episode's length T, after checking keys, dtypes, shapes and finiteness against the features."""
    where = f"{root}: episode {index}"
    if not isinstance(task, str) or not task.strip():
        raise ValueError(f"{where}: task must be a non-empty string, got {task!r}")
    missing, extra = set(features) - set(frames), set(frames) - set(features)
    if missing or extra:
        raise ValueError(f"{where}: missing features {sorted(missing)}, unexpected features {sorted(extra)}")
    lengths = {}
    for key, spec in features.items():
        values = frames[key]
        expected = np.dtype("uint8" if spec.is_video else spec.dtype)
        if not isinstance(values, np.ndarray) or values.dtype != expected:
            got = values.dtype if isinstance(values, np.ndarray) else type(values).__name__
            raise ValueError(f"{where}: feature {key!r} must be a numpy {expected} array, got {got}")
        if values.ndim != 1 + len(spec.shape) or values.shape[1:] != spec.shape:
            raise ValueError(
                f"{where}: feature {key!r} has shape {values.shape}, expected (T, {', '.join(map(str, spec.shape))})"
            )
        if values.dtype.kind == "f" and not np.isfinite(values).all():
            bad = int(np.argwhere(~np.isfinite(values.reshape(values.shape[0], -1)))[0, 0])
            raise ValueError(f"{where}: feature {key!r} has a non-finite value at frame {bad}")
        lengths[key] = values.shape[0]
    if len(set(lengths.values())) != 1:
        raise ValueError(f"{where}: features disagree on the number of frames T: {lengths}")
    num_frames = next(iter(lengths.values()))
    if num_frames == 0:
        raise ValueError(f"{where}: episode has zero frames")
    return num_frames
