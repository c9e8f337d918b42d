"""Read LeRobot datasets (v2.0, v2.1 and v3.0) without the lerobot library; write v3.0.

`LeRobotDataset(root).episode(i)` returns one episode as a dict of numpy arrays stacked over its
T frames, video frames decoded with PyAV at the recorded timestamps, plus its task text. The writer
lives in lap/data/writers/lerobot.py and is re-exported here. Legend: T frames, H, W image size.

Anything the files do not support is a DatasetError that names the dataset directory or file and the
episode, camera or field: unreadable metadata, a frame table or video that does not decode, an fps in
info.json that the timestamps (or a video's frame rate) contradict, an episode row repeated or missing, a
task that is not text or whose task_index points at another task's text, JSON nested too deep.
"""

from __future__ import annotations

import io
import logging
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from lap.data.errors import IMAGE_ERRORS, DatasetError
from lap.data.readers import lerobot_format as fmt
from lap.data.readers.jsonfile import parse_json, read_json
from lap.data.readers.lerobot_format import FeatureSpec
from lap.data.video import VideoReader

__all__ = ["FeatureSpec", "LeRobotDataset", "is_lerobot_dataset", "read_lerobot"]

logger = logging.getLogger(__name__)


def is_lerobot_dataset(path: str | Path) -> bool:
    return (Path(path) / fmt.INFO_PATH).is_file()


def _read_jsonl(path: Path) -> list[Any]:
    if not path.is_file():
        raise DatasetError(f"{path}: missing (required by LeRobot v2.x)")
    lines = enumerate(path.read_bytes().splitlines(), 1)
    return [parse_json(line, f"{path}: line {n}") for n, line in lines if line.strip()]


def _read_parquet(path: Path, columns: list[str] | None = None) -> pa.Table:
    if not path.is_file():
        raise DatasetError(f"{path}: missing")
    try:
        return pq.read_table(path, columns=columns)
    except (pa.ArrowException, OSError) as exc:  # ArrowInvalid, ArrowNotImplementedError, ...; OSError: thrift
        raise DatasetError(f"{path}: not a readable parquet file: {exc}") from None


class LeRobotDataset:
    """A LeRobot dataset on local disk: metadata up front, episodes on demand."""

    def __init__(self, root: str | Path, *, tolerance_s: float = 1e-4) -> None:
        self.root = Path(root)
        self.tolerance_s = tolerance_s
        self.info: dict[str, Any] = fmt.load_info(self.root)
        self.version: str = self.info["codebase_version"]
        self.fps: float = self.info["fps"]
        self.robot_type: str | None = self.info.get("robot_type")
        self.features: dict[str, dict[str, Any]] = self.info["features"]
        stats_path = self.root / fmt.STATS_PATH
        self.stats: dict[str, Any] | None = read_json(stats_path) if stats_path.is_file() else None
        if self.version == "v3.0":
            self.tasks, self._episodes = self._load_v3_meta()
        else:
            self.tasks = _legacy_tasks(self.root / fmt.LEGACY_TASKS_PATH)
            path = self.root / fmt.LEGACY_EPISODES_PATH
            rows = fmt.check_episode_rows(_read_jsonl(path), path)
            self._episodes = fmt.index_episodes([(path, rows)], self.info, self.root)
        self._data_cache: tuple[Path, pa.Table, np.ndarray] | None = None
        self._videos: dict[str, VideoReader] = {}  # video key -> reader of its current file

    def _load_v3_meta(self) -> tuple[list[str], list[dict[str, Any]]]:
        path = self.root / fmt.TASKS_PATH
        table = _read_parquet(path)
        # The task string is a "task" column, or the pandas index LeRobot writes it as.
        text = next((n for n in ("task", "__index_level_0__") if n in table.column_names), None)
        if text is None or "task_index" not in table.column_names:
            raise DatasetError(f"{path}: expected task_index and task columns, got {table.column_names}")
        if not (pa.types.is_string(table[text].type) or pa.types.is_large_string(table[text].type)):
            raise DatasetError(f"{path}: column {text!r}: expected task strings, got {table[text].type}")
        try:
            rows = list(zip(table["task_index"].to_pylist(), table[text].to_pylist(), strict=True))
        except UnicodeDecodeError as exc:
            raise DatasetError(f"{path}: column {text!r}: not valid UTF-8: {exc}") from None
        tasks = _check_tasks(path, rows, text)
        files = sorted((self.root / fmt.EPISODES_DIR).glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetError(f"{self.root / fmt.EPISODES_DIR}: no episode metadata parquet files")
        per_file = []
        for path in files:
            table = _read_parquet(path)
            keep = [name for name in table.column_names if not name.startswith("stats/")]
            try:
                rows = table.select(keep).to_pylist()
            except UnicodeDecodeError as exc:  # a string column (tasks) of bytes that are not UTF-8
                raise DatasetError(f"{path}: not valid UTF-8 text: {exc}") from None
            per_file.append((path, fmt.check_episode_rows(rows, path, ("data/chunk_index",))))
        return tasks, fmt.index_episodes(per_file, self.info, self.root)

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    def split_range(self, split: str) -> range:
        """Episode indices of a split in info.json (`"train": "0:N"`); without splits, every episode is train."""
        splits = self.info.get("splits") or {"train": f"0:{self.num_episodes}"}
        if split not in splits:
            raise DatasetError(f"{self.root}/meta/info.json: no split {split!r}; splits: {sorted(splits)}")
        lo, _, hi = str(splits[split]).partition(":")
        if not (lo.isdigit() and hi.isdigit() and int(lo) <= int(hi) <= self.num_episodes):
            raise DatasetError(
                f"{self.root}/meta/info.json: splits.{split}: expected 'start:stop' within the "
                f"{self.num_episodes} episodes, got {splits[split]!r:.40}"
            )
        return range(int(lo), int(hi))

    def __len__(self) -> int:
        return self.num_episodes

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for i in range(self.num_episodes):
            yield self.episode(i)

    @property
    def video_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f["dtype"] == "video"]

    def episode_meta(self, i: int) -> dict[str, Any]:
        """The episode's metadata row (v3.0: episodes parquet without stats; v2.x: episodes.jsonl)."""
        if not 0 <= i < self.num_episodes:
            raise IndexError(f"{self.root}: episode {i} out of range (dataset has {self.num_episodes})")
        return self._episodes[i]

    def episode(self, i: int, *, videos: bool = True) -> dict[str, Any]:
        """Every feature of episode i stacked over its frames, videos decoded (unless `videos` is False),
        plus `task` (str). Vector features are [T, *shape]; the LeRobot index columns are [T]."""
        meta = self.episode_meta(i)
        index = meta["episode_index"]
        table, path = self._episode_table(meta)
        if table.num_rows != meta["length"]:
            raise DatasetError(f"{path}: episode {index} has {table.num_rows} frames, metadata says {meta['length']}")
        out = {name: self._column(table, name, path, index) for name in table.column_names if name in self.features}
        if "timestamp" in out:
            self._check_timestamps(out["timestamp"], path, index)
        for key in self.video_keys if videos else ():
            if "timestamp" not in out:
                raise DatasetError(f"{path}: episode {index}: no timestamp column to find the {key!r} frames by")
            out[key] = self._video(meta, key, out["timestamp"]) if table.num_rows else self._no_frames(key)
        out["task"] = self._task(meta, out.get("task_index"), path)
        return out

    def _task(self, meta: dict[str, Any], task_index_T: np.ndarray | None, path: Path) -> str:
        """The text of the episode's task_index (its first frame's), which must be one of the task texts its
        metadata row lists (a renumbered tasks file would otherwise label it with another task's text)."""
        index = meta["episode_index"]
        framed = task_index_T is not None and len(task_index_T) > 0
        task_index = task_index_T[0] if framed else 0
        if not (isinstance(task_index, int | np.integer) and 0 <= task_index < len(self.tasks)):
            raise DatasetError(f"{path}: episode {index} task_index {task_index}, dataset has {len(self.tasks)} tasks")
        task = self.tasks[int(task_index)]
        listed = meta.get("tasks")  # the episode's task texts in its metadata row (LeRobot writes them)
        named = isinstance(listed, list) and listed and all(isinstance(t, str) for t in listed)
        if framed and named and task not in listed:
            raise DatasetError(
                f"{path}: episode {index}: task_index {task_index} is task {task!r:.60}, but the episode "
                f"metadata lists tasks {listed!r:.80}: expected task_index to point at one of them"
            )
        return task

    def rows_present(self, i: int) -> int:
        """The frames of episode i that its data file actually holds (0 when it cannot be read): what an
        episode skipped as unreadable adds to the accounting, whatever its metadata `length` claims."""
        try:
            return self._episode_table(self.episode_meta(i))[0].num_rows
        except DatasetError:
            return 0

    def _no_frames(self, key: str) -> np.ndarray:
        """uint8 [0, H, W, 3]: a 0-length episode's camera, nothing to decode; standardization counts the
        episode as a zero_length skip, with or without videos (the stats and the shards stage agree)."""
        shape = self.features[key]["shape"]
        if len(shape) != 3 or 3 not in (shape[0], shape[2]):
            raise DatasetError(f"{self.root / fmt.INFO_PATH}: features.{key}: shape {shape}, expected [H, W, 3]")
        height, width = shape[:2] if shape[2] == 3 else shape[1:]
        return np.zeros((0, height, width, 3), dtype=np.uint8)

    def _check_timestamps(self, timestamp_T: np.ndarray, path: Path, index: int) -> None:
        """Finite, increasing, and one frame period apart at info.json's fps (what LeRobot itself checks)."""
        where = f"{path}: episode {index}"
        if timestamp_T.dtype.kind not in "fiu" or not np.isfinite(timestamp_T).all():
            raise DatasetError(f"{where}: timestamps must be finite numbers, got dtype {timestamp_T.dtype}")
        steps = np.diff(timestamp_T.astype(np.float64).reshape(-1))
        if np.any(steps <= 0):
            raise DatasetError(f"{where}: timestamps must increase; frame {int(np.argmax(steps <= 0)) + 1} does not")
        period = float(np.median(steps)) if steps.size else 1.0 / self.fps
        if abs(period * self.fps - 1.0) > fmt.FPS_TOLERANCE:
            raise DatasetError(
                f"{where}: timestamps advance {period:.6g} s per frame ({1.0 / period:.4g} fps), but "
                f"{self.root / fmt.INFO_PATH} says fps {self.fps:g}"
            )

    def _path(self, key: str, **fields: Any) -> Path:
        """The file of info.json's template `key` (data_path, video_path) for `fields`."""
        try:
            return self.root / self.info[key].format(**fields)
        except (KeyError, IndexError, ValueError, TypeError) as exc:
            raise DatasetError(f"{self.root / fmt.INFO_PATH}: {key} {self.info[key]!r:.80}: {exc!r}") from None

    def _meta(self, meta: dict[str, Any], key: str) -> Any:
        value = meta.get(key)
        if value is None:
            raise DatasetError(f"{self.root / fmt.EPISODES_DIR}: episode {meta['episode_index']} has no {key!r}")
        return value

    def _episode_table(self, meta: dict[str, Any]) -> tuple[pa.Table, Path]:
        index = meta["episode_index"]
        if self.version == "v3.0":
            path = self._path(
                "data_path",
                chunk_index=self._meta(meta, "data/chunk_index"),
                file_index=self._meta(meta, "data/file_index"),
            )
        else:
            path = self._path("data_path", episode_chunk=index // self.info["chunks_size"], episode_index=index)
        if self._data_cache is None or self._data_cache[0] != path:
            table = _read_parquet(path)
            if "episode_index" not in table.column_names:
                raise DatasetError(f"{path}: no episode_index column")
            try:
                episode_col = table["episode_index"].to_numpy()
            except pa.ArrowException as exc:
                raise DatasetError(f"{path}: episode_index: {exc}") from None
            if episode_col.dtype.kind not in "iu":
                raise DatasetError(f"{path}: episode_index must be integers, got {episode_col.dtype}")
            self._data_cache = (path, table, episode_col)
        _, table, episode_col = self._data_cache
        lo, hi = np.searchsorted(episode_col, index, "left"), np.searchsorted(episode_col, index, "right")
        if np.all(episode_col[lo:hi] == index) and (hi - lo) == np.count_nonzero(episode_col == index):
            return table.slice(lo, hi - lo), path
        return table.filter(pa.array(episode_col == index)), path

    def _column(self, table: pa.Table, name: str, path: Path, index: int) -> np.ndarray:
        feature = self.features[name]
        where = f"{path}: episode {index} feature {name!r}"
        try:
            column = table[name].combine_chunks()
            if feature["dtype"] == "image":
                return np.stack([_image(cell, where) for cell in column.to_pylist()])
            if feature["dtype"] == "string":
                return np.array(column.to_pylist(), dtype=object)
            if any(
                check(column.type) for check in (pa.types.is_list, pa.types.is_fixed_size_list, pa.types.is_large_list)
            ):
                values = column.flatten().to_numpy(zero_copy_only=False)
            else:
                values = column.to_numpy(zero_copy_only=False)
                if name in fmt.DEFAULT_FEATURES:
                    return values
        except (pa.ArrowException, UnicodeDecodeError) as exc:  # UnicodeDecodeError: a string cell, not UTF-8
            raise DatasetError(f"{where}: {exc}") from None
        shape = tuple(feature["shape"])
        if values.size != table.num_rows * math.prod(shape):  # Python ints: np.prod wraps around at 2**63
            raise DatasetError(f"{where}: cells do not all have info.json's shape {list(shape)}")
        return values.reshape(table.num_rows, *shape)

    def _video(self, meta: dict[str, Any], key: str, timestamp_T: np.ndarray) -> np.ndarray:
        """The camera's frames of the episode; a DatasetError names dataset, episode, camera and file."""
        index = meta["episode_index"]
        try:
            if self.version == "v3.0":
                prefix = f"videos/{key}/"
                chunk, file = self._meta(meta, prefix + "chunk_index"), self._meta(meta, prefix + "file_index")
                path = self._path("video_path", video_key=key, chunk_index=chunk, file_index=file)
                start = self._meta(meta, prefix + "from_timestamp")
                if not fmt.is_number(start):
                    raise DatasetError(f"{self.root / fmt.EPISODES_DIR}: {prefix}from_timestamp is {start!r:.40}")
            else:
                chunk = index // self.info["chunks_size"]
                path = self._path("video_path", episode_chunk=chunk, video_key=key, episode_index=index)
                start = 0.0
            frames = self._reader(key, path).read(start + timestamp_T.astype(np.float64), tolerance_s=self.tolerance_s)
            shape = self.features[key]["shape"]  # [H, W, 3] (LeRobot's layout) or [3, H, W]
            height, width = frames.shape[1:3]
            if shape not in ([height, width, 3], [3, height, width]):
                raise DatasetError(f"{path}: frames are {width} x {height}, info.json's shape is {shape}")
            return frames
        except DatasetError as exc:
            failed = self._videos.pop(key, None)  # reopened by the next episode: a failed decoder is not reused
            if failed is not None:
                failed.close()
            raise DatasetError(f"{self.root}: episode {index}, camera {key!r}: {exc}") from None

    def _reader(self, key: str, path: Path) -> VideoReader:
        reader = self._videos.get(key)
        if reader is not None and reader.path == path:
            return reader
        if reader is not None:
            reader.close()
        reader = self._videos[key] = VideoReader(path)
        rate = reader.fps
        if rate is not None and abs(rate / self.fps - 1.0) > fmt.FPS_TOLERANCE:
            raise DatasetError(f"{path}: video at {rate:g} fps, but {self.root / fmt.INFO_PATH} says fps {self.fps:g}")
        return reader

    def close(self) -> None:
        """Release the open video files (also done when the dataset is garbage-collected)."""
        for reader in self._videos.values():
            reader.close()
        self._videos.clear()

    def __enter__(self) -> LeRobotDataset:
        return self

    def __exit__(self, *_: Any) -> None:
        self.close()


def _legacy_tasks(path: Path) -> list[str]:
    rows = _read_jsonl(path)
    for n, row in enumerate(rows):
        if not isinstance(row, dict):
            raise DatasetError(f"{path}: row {n}: expected an object with task_index and task, got {row!r:.80}")
    return _check_tasks(path, [(row.get("task_index"), row.get("task")) for row in rows], "task")


def _check_tasks(path: Path, rows: list[tuple[Any, Any]], text: str) -> list[str]:
    """The task texts by task_index: each row a string task (not null, not bytes) and an integer task_index,
    the indices exactly 0 .. N - 1 (a renumbered index would label episodes with another task's text)."""
    tasks: dict[int, str] = {}
    for n, (task_index, task) in enumerate(rows):
        if not isinstance(task, str):
            raise DatasetError(f"{path}: row {n}: {text}: expected the task text (a string), got {task!r:.60}")
        try:
            task.encode("utf-8")
        except UnicodeEncodeError as exc:
            raise DatasetError(f"{path}: row {n}: {text}: not valid Unicode text ({exc.reason})") from None
        if not (isinstance(task_index, int) and not isinstance(task_index, bool) and 0 <= task_index < len(rows)):
            raise DatasetError(
                f"{path}: row {n}: task_index: expected an integer in 0 .. {len(rows) - 1}, got {task_index!r:.40}"
            )
        if task_index in tasks:
            raise DatasetError(f"{path}: row {n}: task_index {task_index} repeats; expected each task index once")
        tasks[task_index] = task
    return [tasks[i] for i in range(len(rows))]


def _image(cell: Any, where: str) -> np.ndarray:
    """One image cell ({"bytes": PNG/JPEG, "path": ...}) decoded."""
    if not isinstance(cell, dict) or not isinstance(cell.get("bytes"), bytes):
        raise DatasetError(f"{where}: an image cell without bytes")
    try:
        with Image.open(io.BytesIO(cell["bytes"])) as image:
            return np.asarray(image)
    except IMAGE_ERRORS as exc:
        raise DatasetError(f"{where}: cannot decode an image ({len(cell['bytes'])} bytes): {exc}") from None


def read_lerobot(root: str | Path, episodes: list[int] | None = None) -> Iterator[dict[str, Any]]:
    """Yield the episodes of the dataset at `root` (all, or the given indices) as `episode()` dicts."""
    dataset = LeRobotDataset(root)
    for i in range(dataset.num_episodes) if episodes is None else episodes:
        yield dataset.episode(i)
