"""Reader throughput: RLDS (TFRecord + JPEG) and LeRobot v3.0 (parquet + AV1 video), images decoded.

Writes one dataset of each format in a temporary directory, then times, in the same run:
  - raw file read (the I/O bound: page-cached bytes, no parsing),
  - framing / parquet only (no image decode), and the bare image decode (PIL JPEG; PyAV AV1),
  - the full readers (`iter_raw_episodes`, `LeRobotDataset.episode`), images decoded.
Prints episodes/s, steps/s and MB/s of each, with the full reader's ratio to raw file read.

    python benchmarks/readers.py [--episodes 24] [--steps 40] [--size 224]
"""

from __future__ import annotations

import argparse
import io
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import av
import numpy as np
from PIL import Image

from lap.data.readers import rlds
from lap.data.readers.lerobot import FeatureSpec, LeRobotDataset
from lap.data.readers.tfexample import iter_records
from lap.data.writers import rlds as rlds_writer
from lap.data.writers.lerobot import LeRobotWriter


def frames(rng: np.random.Generator, num_steps: int, size: int) -> np.ndarray:
    """Camera-like content (smooth gradients, texture, moving blob): JPEG/AV1 sizes close to real ones."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    out = np.empty((num_steps, size, size, 3), dtype=np.uint8)
    texture = rng.normal(0, 12, (size, size, 3)).astype(np.float32)
    for t in range(num_steps):
        cx, cy = 0.3 + 0.4 * t / num_steps, 0.5
        blob = 120 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / 0.01)
        base = np.stack([90 + 80 * xx, 100 + 60 * yy, 140 - 50 * xx * yy], -1) + texture
        out[t] = np.clip(base + blob[..., None], 0, 255)
    return out


def write_rlds(root: Path, num_episodes: int, num_steps: int, size: int) -> list[Path]:
    rng = np.random.default_rng(0)
    features = rlds_writer.rlds_features(
        steps={
            "observation": rlds_writer.features_dict(
                {
                    "image": rlds_writer.image((size, size, 3), "jpeg"),
                    "wrist_image": rlds_writer.image((size, size, 3), "jpeg"),
                    "state": rlds_writer.tensor((8,)),
                }
            ),
            "action": rlds_writer.tensor((7,)),
            "language_instruction": rlds_writer.text(),
            "is_first": rlds_writer.tensor((), "bool"),
        }
    )
    cams = frames(rng, num_steps, size)

    def episode():
        steps = {
            "observation/image": cams,
            "observation/wrist_image": cams[:, ::-1],
            "observation/state": rng.normal(size=(num_steps, 8)).astype(np.float32),
            "action": rng.normal(size=(num_steps, 7)).astype(np.float32),
            "language_instruction": np.array(["pick up the red cube"] * num_steps, dtype=object),
            "is_first": np.arange(num_steps) == 0,
        }
        return {}, steps

    shards = [
        [episode() for _ in range(num_episodes // 2)],
        [episode() for _ in range(num_episodes - num_episodes // 2)],
    ]
    rlds_writer.write_rlds_dataset(root, name="bench", features=features, splits={"train": shards}, jpeg_quality=90)
    return sorted(root.glob("*.tfrecord-*"))


def write_lerobot(root: Path, num_episodes: int, num_steps: int, size: int) -> list[Path]:
    rng = np.random.default_rng(1)
    features = {
        "observation.images.primary": FeatureSpec("video", (size, size, 3)),
        "observation.images.wrist": FeatureSpec("video", (size, size, 3)),
        "observation.state": FeatureSpec("float32", (8,)),
        "action": FeatureSpec("float32", (7,)),
    }
    cams = frames(rng, num_steps, size)
    with LeRobotWriter(root, fps=10, robot_type="bench", features=features) as writer:
        for _ in range(num_episodes):
            writer.add_episode(
                {
                    "observation.images.primary": cams,
                    "observation.images.wrist": np.ascontiguousarray(cams[:, ::-1]),
                    "observation.state": rng.normal(size=(num_steps, 8)).astype(np.float32),
                    "action": rng.normal(size=(num_steps, 7)).astype(np.float32),
                },
                task="pick up the red cube",
            )
    return sorted(p for p in root.rglob("*") if p.suffix in (".parquet", ".mp4"))


def timed(fn: Callable[[], int], repeats: int = 2) -> tuple[float, int]:
    """Best wall time of `repeats` runs (the first one also warms the page cache) and fn's count."""
    best, count = float("inf"), 0
    for _ in range(repeats):
        start = time.perf_counter()
        count = fn()
        best = min(best, time.perf_counter() - start)
    return best, count


def read_raw(files: list[Path]) -> int:
    total = 0
    for path in files:
        with open(path, "rb") as f:
            while block := f.read(8 << 20):
                total += len(block)
    return total


def jpeg_blobs(files: list[Path]) -> list[bytes]:
    leaves = rlds.load_builder(files[0].parent)[1]
    keys = ("observation/image", "observation/wrist_image")
    return [b for f in files for e in rlds.iter_shard(f, leaves, decode_images=False) for k in keys for b in e.steps[k]]


def jpeg_decode_all(blobs: list[bytes]) -> int:
    for b in blobs:
        np.asarray(Image.open(io.BytesIO(b)))
    return len(blobs)


def av1_decode_all(files: list[Path]) -> int:
    """Every frame of every mp4, decoded to RGB: the floor under the LeRobot reader."""
    count = 0
    for path in (p for p in files if p.suffix == ".mp4"):
        with av.open(str(path)) as c:
            for frame in c.decode(c.streams.video[0]):
                frame.to_ndarray(format="rgb24")
                count += 1
    return count


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=24)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--size", type=int, default=224, help="square camera images, two per step")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="lap-bench-readers-") as tmp:
        tmp = Path(tmp)
        rlds_files = write_rlds(tmp / "rlds" / "bench" / "0.1.0", args.episodes, args.steps, args.size)
        lr_files = write_lerobot(tmp / "lerobot", args.episodes, args.steps, args.size)
        rlds_mb = sum(p.stat().st_size for p in rlds_files) / 2**20
        lr_mb = sum(p.stat().st_size for p in lr_files) / 2**20
        steps = args.episodes * args.steps

        def rlds_full() -> int:
            return sum(1 for _ in rlds.iter_raw_episodes(tmp / "rlds" / "bench" / "0.1.0"))

        def rlds_no_images() -> int:
            return sum(1 for _ in rlds.iter_raw_episodes(tmp / "rlds" / "bench" / "0.1.0", decode_images=False))

        def lerobot_full() -> int:
            ds = LeRobotDataset(tmp / "lerobot")
            return sum(1 for _ in ds)

        def lerobot_no_video() -> int:
            ds = LeRobotDataset(tmp / "lerobot")
            return sum(1 for i in range(ds.num_episodes) if ds.episode(i, videos=False))

        raw_rlds_s, _ = timed(lambda: read_raw(rlds_files))
        rows.append(("RLDS raw file read (I/O bound)", raw_rlds_s, None, None, rlds_mb))
        frame_s, _ = timed(lambda: sum(1 for f in rlds_files for _ in iter_records(f)))
        rows.append(("RLDS TFRecord framing + CRC32C", frame_s, args.episodes, None, rlds_mb))
        rows.append(("RLDS parse, images not decoded", timed(rlds_no_images)[0], args.episodes, steps, rlds_mb))
        blobs = jpeg_blobs(rlds_files)
        jpeg_s, num_jpeg = timed(lambda: jpeg_decode_all(blobs))
        rows.append((f"PIL JPEG decode only ({num_jpeg} images)", jpeg_s, None, steps, None))
        full_rlds_s, _ = timed(rlds_full)
        rows.append(("RLDS reader, 2 JPEG cameras decoded", full_rlds_s, args.episodes, steps, rlds_mb))

        raw_lr_s, _ = timed(lambda: read_raw(lr_files))
        rows.append(("LeRobot raw file read (I/O bound)", raw_lr_s, None, None, lr_mb))
        rows.append(
            ("LeRobot parquet only, videos not decoded", timed(lerobot_no_video)[0], args.episodes, steps, None)
        )
        av1_s, num_frames = timed(lambda: av1_decode_all(lr_files))
        rows.append((f"PyAV AV1 decode only ({num_frames} frames)", av1_s, None, steps, None))
        full_lr_s, _ = timed(lerobot_full)
        rows.append(("LeRobot reader, 2 AV1 cameras decoded", full_lr_s, args.episodes, steps, lr_mb))

    print(f"readers: {args.episodes} episodes x {args.steps} steps, two {args.size}x{args.size} cameras")
    print(f"RLDS files {rlds_mb:.1f} MB, LeRobot files {lr_mb:.1f} MB (page-cached, one process)")
    print(f"{'what':<44} {'seconds':>8} {'episodes/s':>11} {'steps/s':>9} {'MB/s':>9}")
    for name, seconds, episodes, num_steps, mb in rows:
        eps = f"{episodes / seconds:11.1f}" if episodes else f"{'':>11}"
        sps = f"{num_steps / seconds:9.0f}" if num_steps else f"{'':>9}"
        mbs = f"{mb / seconds:9.1f}" if mb else f"{'':>9}"
        print(f"{name:<44} {seconds:8.3f} {eps} {sps} {mbs}")
    print(f"reader speed / raw read speed: RLDS {raw_rlds_s / full_rlds_s:.4f}, LeRobot {raw_lr_s / full_lr_s:.4f}")
    print(f"RLDS reader time = {full_rlds_s / jpeg_s:.2f} x its JPEG decode alone; "
          f"LeRobot reader time = {full_lr_s / av1_s:.2f} x its AV1 decode alone")  # fmt: skip


if __name__ == "__main__":
    main()
