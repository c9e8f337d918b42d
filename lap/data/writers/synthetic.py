"""Small simulator-like LeRobot datasets with known content, for tests and benchmarks of the data stages.

Each dataset has the layout the simulator writes (read by the `sim` table entry): absolute
end-effector pose (position + xyzw quaternion), gripper (1 = open) and its command (robosuite
convention: -1 opens, +1 closes), joint positions, a primary and a wrist camera, and meta/lap.json
with the embodiment, its alignment A and the held-out flag. Trajectories are smooth reaches with a
grasp, a pause (so some windows are idle) and a lift; images show a marker that follows the gripper,
so they change from step to step.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lap.data.readers.lerobot import FeatureSpec
from lap.data.writers.lerobot import LeRobotWriter
from lap.language_action import FLIP_X, euler_to_matrix, matmul33, matrix_to_quat

FEATURES_PATTERN = {
    "observation.state.ee_pos": FeatureSpec("float64", (3,)),
    "observation.state.ee_quat": FeatureSpec("float64", (4,)),
    "observation.state.gripper": FeatureSpec("float32", (1,)),
    "observation.state.joint_position": FeatureSpec("float32", (7,)),
    "action": FeatureSpec("float32", (7,)),
}
TASKS = ("pick up the red cube", "lift the red block", "stack the red cube on the green cube")


def trajectory(num_steps: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions [T, 3] (m), rotations [T, 3, 3] (gripper down, i.e. 180 deg about x, plus a yaw) and gripper [T]."""
    s = np.linspace(0.0, 1.0, num_steps)
    start = rng.uniform([0.35, -0.2, 0.25], [0.55, 0.2, 0.35])
    goal = start + rng.uniform([-0.12, -0.12, -0.2], [0.12, 0.12, -0.1])
    reach = np.clip(s / 0.45, 0, 1)
    lift = np.clip((s - 0.65) / 0.35, 0, 1)
    ease = lambda x: 0.5 - 0.5 * np.cos(np.pi * x)  # noqa: E731
    pos = start + ease(reach)[:, None] * (goal - start) + ease(lift)[:, None] * np.array([0.0, 0.0, 0.15])
    pos += rng.normal(0, 0.0005, pos.shape)
    yaw = rng.uniform(-0.6, 0.6) * ease(reach) + rng.uniform(-0.3, 0.3)
    rot = matmul33(euler_to_matrix(np.stack([np.zeros_like(yaw), np.zeros_like(yaw), yaw], -1)), FLIP_X)
    gripper = np.where((s > 0.5) & (s < 0.97), 0.0, 1.0)
    return pos, rot, gripper


def render(pos: np.ndarray, size: tuple[int, int], *, wrist: bool, seed: int) -> np.ndarray:
    """uint8 [T, H, W, 3]: a smooth background and a square that moves with the end effector."""
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([90 + 60 * xx / w, 80 + 70 * yy / h, np.full((h, w), 120.0 + 10 * (seed % 7))], -1)
    frames = np.repeat(base[None], len(pos), axis=0)
    scale = 3.0 if wrist else 1.5
    cx = np.clip(((pos[:, 1] * scale + 0.5) * w).astype(int), 2, w - 3)
    cy = np.clip(((0.9 - pos[:, 0] * scale) * h).astype(int), 2, h - 3)
    r = max(2, h // 8)
    for t in range(len(pos)):
        frames[t, max(0, cy[t] - r) : cy[t] + r, max(0, cx[t] - r) : cx[t] + r] = (220, 40, 40)
    return frames.clip(0, 255).astype(np.uint8)


def write_sim_like_dataset(
    root: str | Path,
    *,
    embodiment: str,
    num_episodes: int,
    steps: tuple[int, int] = (40, 60),
    fps: int = 10,
    image_size: tuple[int, int] = (32, 32),
    held_out: bool = False,
    seed: int = 0,
    corrupt_episodes: tuple[int, ...] = (),
) -> list[int]:
    """Write one dataset at `root`; returns the number of steps of each episode.

    Episodes in `corrupt_episodes` get an all-zero quaternion: standardization rejects them as invalid.
    """
    root = Path(root)
    rng = np.random.default_rng(seed)
    features = dict(FEATURES_PATTERN)
    features["observation.images.primary"] = FeatureSpec("video", (*image_size, 3))
    features["observation.images.wrist"] = FeatureSpec("video", (*image_size, 3))
    lengths = []
    with LeRobotWriter(root, fps=fps, robot_type=embodiment, features=features, gop=8) as writer:
        for e in range(num_episodes):
            T = int(rng.integers(steps[0], steps[1] + 1))
            pos, rot, gripper = trajectory(T, rng)
            command = np.zeros((T, 7), dtype=np.float32)
            command[:, 6] = np.where(gripper > 0.5, -1.0, 1.0)
            frames = {
                "observation.state.ee_pos": pos,
                "observation.state.ee_quat": matrix_to_quat(rot) * (e not in corrupt_episodes),
                "observation.state.gripper": gripper[:, None].astype(np.float32),
                "observation.state.joint_position": rng.normal(0, 0.1, (T, 7)).astype(np.float32),
                "action": command,
                "observation.images.primary": render(pos, image_size, wrist=False, seed=seed + e),
                "observation.images.wrist": render(pos, image_size, wrist=True, seed=seed + e + 1),
            }
            writer.add_episode(frames, task=TASKS[int(rng.integers(len(TASKS)))])
            lengths.append(T)
    side = {
        "embodiment": embodiment,
        "task": "synthetic",
        "alignment": FLIP_X.tolist(),
        "held_out": held_out,
        "source": "lap.data.writers.synthetic",
    }
    (root / "meta" / "lap.json").write_text(json.dumps(side, indent=1))
    return lengths
