"""Check that the real `lerobot` library loads a dataset written by lap's LeRobot v3.0 writer.

lerobot is not a dependency of lap (it pins an old torch and pulls CUDA wheels), so this runs where
it is installed, e.g. a separate environment or a CI job:

    PYTHONPATH=<dir with lerobot and its deps> python scripts/check_lerobot_compat.py

It writes a small dataset (two cameras, vectors of several dtypes, three episodes, two tasks) with
`lap.data.readers.lerobot.LeRobotWriter`, opens it with `lerobot.datasets.lerobot_dataset.LeRobotDataset`
and compares metadata, every frame's numeric features, tasks, video frames (within AV1 tolerance)
and a `delta_timestamps` action chunk with its padding. Exit status 0 when everything matches.

Where lerobot's own video decode cannot run (its "pyav" path needs torchvision.io.VideoReader,
which recent torchvision no longer has; torchcodec needs system FFmpeg), pass --pyav-decode to
decode the same timestamps with PyAV instead; everything else is lerobot's own code. Where no
torchvision build matches the installed torch, --torchvision-stand-in provides the one function
lerobot's dataset code uses from it (transforms.ToTensor).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import types
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lap.data.readers.lerobot import FeatureSpec  # noqa: E402
from lap.data.video import decode_frames  # noqa: E402
from lap.data.writers.lerobot import LeRobotWriter  # noqa: E402

H, W, FPS = 32, 48, 10
LENGTHS, TASKS = (7, 12, 5), ("pick up the red cube", "stack the blocks", "pick up the red cube")
FEATURES = {
    "observation.images.primary": FeatureSpec("video", (H, W, 3)),
    "observation.images.wrist": FeatureSpec("video", (H, W, 3)),
    "observation.state": FeatureSpec("float32", (8,)),
    "observation.state.ee_pos": FeatureSpec("float64", (3,)),
    "observation.state.gripper": FeatureSpec("float32", (1,)),
    "action": FeatureSpec("float32", (7,)),
}


def _video(num_frames: int, seed: int) -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    t = np.arange(num_frames)[:, None, None]
    r = 128 + 90 * np.sin(xx / W * 2 * np.pi + 0.2 * t + seed)
    g = 128 + 90 * np.cos(yy / H * 2 * np.pi + 0.1 * t)
    b = np.broadcast_to(60.0 + 20 * seed + 2 * t, r.shape)
    return np.stack([r, g, b], axis=-1).clip(0, 255).astype(np.uint8)


def write(root: Path) -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(0)
    episodes = []
    with LeRobotWriter(root, fps=FPS, robot_type="panda", features=FEATURES) as writer:
        for seed, (n, task) in enumerate(zip(LENGTHS, TASKS, strict=True)):
            ep = {
                "observation.images.primary": _video(n, seed),
                "observation.images.wrist": _video(n, seed + 5),
                "observation.state": rng.normal(size=(n, 8)).astype(np.float32),
                "observation.state.ee_pos": rng.normal(size=(n, 3)),
                "observation.state.gripper": rng.random((n, 1)).astype(np.float32),
                "action": rng.normal(size=(n, 7)).astype(np.float32),
            }
            writer.add_episode(ep, task=task)
            episodes.append(ep)
    return episodes


def _torchvision_stand_in() -> None:
    import torch

    def to_tensor(image) -> torch.Tensor:
        array = np.asarray(image, dtype=np.float32) / 255.0
        return torch.from_numpy(array.transpose(2, 0, 1).copy())

    import importlib.machinery

    def module(name: str) -> types.ModuleType:
        m = types.ModuleType(name)
        m.__spec__ = importlib.machinery.ModuleSpec(name, loader=None)
        return m

    tv = module("torchvision")
    transforms = module("torchvision.transforms")
    transforms.ToTensor = lambda: to_tensor
    v2 = module("torchvision.transforms.v2")
    v2.Transform = object
    for name in ("ColorJitter", "Compose", "RandomAffine", "RandomResizedCrop", "Resize", "Identity"):
        setattr(v2, name, object)
    v2.functional = module("torchvision.transforms.v2.functional")
    transforms.v2 = v2
    tv.transforms = transforms
    tv.io = module("torchvision.io")
    sys.modules.update({
        "torchvision": tv, "torchvision.transforms": transforms, "torchvision.transforms.v2": v2,
        "torchvision.transforms.v2.functional": v2.functional, "torchvision.io": tv.io,
    })  # fmt: skip


def _pyav_decode(video_path, timestamps, tolerance_s, backend=None):
    import torch

    frames = decode_frames(video_path, np.asarray(timestamps, dtype=np.float64), tolerance_s=tolerance_s)
    return torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0


def check(root: Path, episodes: list[dict[str, np.ndarray]], pyav_decode: bool) -> list[str]:
    import lerobot.datasets.lerobot_dataset as lrd

    if pyav_decode:
        lrd.decode_video_frames = _pyav_decode
    failures = []
    ds = lrd.LeRobotDataset("local/lap-compat", root=root, video_backend="pyav")
    meta = ds.meta
    expect = {"fps": FPS, "num_episodes": 3, "num_frames": sum(LENGTHS), "robot_type": "panda", "total_tasks": 2}
    got = {
        "fps": ds.fps,
        "num_episodes": ds.num_episodes,
        "num_frames": ds.num_frames,
        "robot_type": meta.robot_type,
        "total_tasks": meta.total_tasks,
    }
    if got != expect:
        failures.append(f"metadata: {got} != {expect}")
    if sorted(meta.video_keys) != ["observation.images.primary", "observation.images.wrist"]:
        failures.append(f"video keys: {meta.video_keys}")
    index = 0
    for e, (ep, task) in enumerate(zip(episodes, TASKS, strict=True)):
        for t in range(LENGTHS[e]):
            item = ds[index]
            index += 1
            if item["task"] != task or int(item["episode_index"]) != e or int(item["frame_index"]) != t:
                failures.append(f"episode {e} frame {t}: task/episode/frame index {item['task']!r}")
            for key in ("observation.state", "observation.state.ee_pos", "observation.state.gripper", "action"):
                # lerobot hands float64 columns out as float32 tensors (torch.tensor of Python floats).
                got_values, want = item[key].numpy().reshape(-1), ep[key][t].reshape(-1)
                if not np.array_equal(got_values, want.astype(got_values.dtype)):
                    failures.append(f"episode {e} frame {t}: {key} differs: {got_values} vs {want}")
            for key in ("observation.images.primary", "observation.images.wrist"):
                frame = (item[key].numpy().transpose(1, 2, 0) * 255).round()
                err = np.abs(frame - ep[key][t]).mean()
                if err > 6:
                    failures.append(f"episode {e} frame {t}: {key} mean error {err:.1f} > 6 levels")
    chunked = lrd.LeRobotDataset(
        "local/lap-compat", root=root, video_backend="pyav", delta_timestamps={"action": [i / FPS for i in range(4)]}
    )
    last = LENGTHS[0] - 2  # two steps before the end of episode 0: the chunk runs over its end
    item = chunked[last]
    want_pad = [False, False, True, True]
    if item["action_is_pad"].tolist() != want_pad:
        failures.append(f"action_is_pad {item['action_is_pad'].tolist()} != {want_pad}")
    if not np.array_equal(item["action"][:2].numpy(), episodes[0]["action"][last : last + 2]):
        failures.append("delta_timestamps action chunk differs")
    return failures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pyav-decode", action="store_true", help="decode videos with PyAV instead of lerobot")
    parser.add_argument("--torchvision-stand-in", action="store_true", help="stand in for a missing torchvision")
    args = parser.parse_args()
    if args.torchvision_stand_in:
        _torchvision_stand_in()
    try:
        import lerobot
    except ImportError:
        print("lerobot is not importable here; install it (separate environment) and rerun", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="lap-lerobot-compat-") as tmp:
        root = Path(tmp) / "ds"
        episodes = write(root)
        failures = check(root, episodes, args.pyav_decode)
    version = getattr(lerobot, "__version__", "?")
    if failures:
        print(f"lerobot {version}: {len(failures)} mismatches", *failures[:20], sep="\n  ")
        return 1
    print(f"lerobot {version}: LeRobotDataset loads the lap-written v3.0 dataset; {sum(LENGTHS)} frames match")
    return 0


if __name__ == "__main__":
    sys.exit(main())
