"""Generated LeRobot datasets for the reader, writer and standardization tests (never downloaded)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from lap.data.readers.lerobot import FeatureSpec
from lap.data.video import VideoEncoder

H, W = 32, 48


def smooth_video(num_frames: int, seed: int, height: int = H, width: int = W) -> np.ndarray:
    """uint8 [T, H, W, 3] moving colour gradients: content an AV1 encoder keeps within a few levels."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    t = np.arange(num_frames)[:, None, None]
    r = 128 + 90 * np.sin(xx / width * 2 * np.pi + 0.2 * t + seed)
    g = 128 + 90 * np.cos(yy / height * 2 * np.pi + 0.1 * t)
    b = np.broadcast_to(60.0 + 20 * seed + 2 * t, r.shape)
    return np.stack([r, g, b], axis=-1).clip(0, 255).astype(np.uint8)


FEATURES = {
    "observation.images.primary": FeatureSpec(dtype="video", shape=(H, W, 3)),
    "observation.images.wrist": FeatureSpec(dtype="video", shape=(H, W, 3)),
    "observation.state.ee_pos": FeatureSpec(dtype="float64", shape=(3,)),
    "observation.state.gripper": FeatureSpec(dtype="float32", shape=(1,)),
    "action": FeatureSpec(dtype="float32", shape=(7,)),
    "observation.count": FeatureSpec(dtype="int64", shape=(2,)),
    "observation.contact": FeatureSpec(dtype="bool", shape=(1,)),
}


def make_episode(num_frames: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "observation.images.primary": smooth_video(num_frames, seed),
        "observation.images.wrist": smooth_video(num_frames, seed + 7)[:, ::-1].copy(),
        "observation.state.ee_pos": rng.normal(size=(num_frames, 3)),
        "observation.state.gripper": rng.random((num_frames, 1)).astype(np.float32),
        "action": rng.normal(size=(num_frames, 7)).astype(np.float32),
        "observation.count": rng.integers(-(2**40), 2**40, size=(num_frames, 2)),
        "observation.contact": rng.random((num_frames, 1)) > 0.5,
    }


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0**2 / max(mse, 1e-12)))


def write_v21(root: Path, episodes: list[dict[str, np.ndarray]], tasks: list[str], fps: int = 10) -> None:
    """A LeRobot v2.1 dataset: one parquet and one mp4 per episode, jsonl metadata (lerobot <= 0.3)."""
    video_keys = [k for k, s in FEATURES.items() if s.is_video]
    features = {k: s.to_info() for k, s in FEATURES.items()}
    features.update({k: {"dtype": d, "shape": [1], "names": None} for k, d in _INDEX_DTYPES.items()})
    unique_tasks = sorted(set(tasks))
    total = 0
    for i, (episode, task) in enumerate(zip(episodes, tasks, strict=True)):
        num_frames = len(episode["action"])
        columns = {}
        for key, spec in FEATURES.items():
            if spec.is_video:
                continue
            values = episode[key]
            columns[key] = pa.array(values[:, 0]) if spec.shape == (1,) else pa.array(list(values))  # list<...>
        frame_index = np.arange(num_frames)
        columns["timestamp"] = pa.array((frame_index / fps).astype(np.float32))
        columns["frame_index"] = pa.array(frame_index)
        columns["episode_index"] = pa.array(np.full(num_frames, i))
        columns["index"] = pa.array(frame_index + total)
        columns["task_index"] = pa.array(np.full(num_frames, unique_tasks.index(task)))
        path = root / f"data/chunk-000/episode_{i:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(columns), path)
        for key in video_keys:
            video = root / f"videos/chunk-000/{key}/episode_{i:06d}.mp4"
            video.parent.mkdir(parents=True, exist_ok=True)
            enc = VideoEncoder(video, fps=fps, height=H, width=W, codec="libsvtav1", crf=30, gop=2, pix_fmt="yuv420p")
            enc.write(episode[key])
            enc.close()
        total += num_frames
    meta = root / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    (meta / "episodes.jsonl").write_text(
        "".join(
            json.dumps({"episode_index": i, "tasks": [t], "length": len(e["action"])}) + "\n"
            for i, (e, t) in enumerate(zip(episodes, tasks, strict=True))
        )
    )
    (meta / "tasks.jsonl").write_text(
        "".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(unique_tasks))
    )
    info = {
        "codebase_version": "v2.1",
        "robot_type": "panda",
        "total_episodes": len(episodes),
        "total_frames": total,
        "total_tasks": len(unique_tasks),
        "chunks_size": 1000,
        "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": features,
    }
    (meta / "info.json").write_text(json.dumps(info, indent=2))


_INDEX_DTYPES = {
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}
