"""Datasets in the layouts of three common LeRobot robot families, written with the project's LeRobot writer
(never downloaded), with the entries a user would declare for them in params.yaml:

- arm6: a 6-DoF arm with joint positions only (degrees, `.pos` names as lerobot's SO-100/Koch followers) and a
  0-100 gripper, plus its URDF (tests/helpers/robot_models.py);
- franka: the end-effector pose in a flat observation.state (x, y, z, quaternion xyzw, gripper width) and a
  delta action whose last column closes the gripper;
- bimanual: ALOHA's 14-D state (left arm 6 joints + gripper, right arm 6 joints + gripper, radians), three
  cameras; the entry reads the right arm.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from lap.data.readers.lerobot import FeatureSpec
from lap.data.writers.lerobot import LeRobotWriter
from lap.data.writers.synthetic import render, trajectory
from lap.language_action import matrix_to_quat
from tests.helpers.robot_models import ARM6_JOINTS, ARM6_TOOL, write_arm6

TASKS = ("pick up the red cube", "put the cube in the bowl", "push the block to the left")
HOME = np.array([0.0, -0.6, 1.2, -0.6, 0.0, 0.0])  # rad: the tool in front of the arm, pointing down-ish


def _ease(x: np.ndarray) -> np.ndarray:
    return 0.5 - 0.5 * np.cos(np.pi * np.clip(x, 0.0, 1.0))


def joint_motion(num_steps: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Joint positions [T, 6] (rad) reaching out and back, and a gripper opening [T] (1 open, 0 closed)."""
    s = np.linspace(0.0, 1.0, num_steps)
    goal = HOME + rng.uniform(-0.5, 0.5, 6)
    q = HOME + (_ease(s / 0.5) - _ease((s - 0.6) / 0.4) * 0.6)[:, None] * (goal - HOME)
    gripper = np.where((s > 0.45) & (s < 0.9), 0.0, 1.0)
    return q, gripper


def _video(size: tuple[int, int]) -> FeatureSpec:
    return FeatureSpec("video", (*size, 3))


def _frames(signal: np.ndarray, size: tuple[int, int], seed: int, *, wrist: bool) -> np.ndarray:
    return render(0.3 * np.tanh(signal[:, :3]), size, wrist=wrist, seed=seed)


def write_arm6_dataset(root: Path, *, num_episodes: int = 6, seed: int = 0, size=(32, 32)) -> Path:
    """The joint-only arm; returns its model file (beside the dataset)."""
    names = tuple(f"{j}.pos" for j in ARM6_JOINTS) + ("gripper.pos",)
    features = {
        "observation.state": FeatureSpec("float32", (7,), names),
        "action": FeatureSpec("float32", (7,), names),
        "observation.images.front": _video(size),
        "observation.images.wrist": _video(size),
    }
    rng = np.random.default_rng(seed)
    with LeRobotWriter(root, fps=10, robot_type="arm6_follower", features=features, gop=8) as writer:
        for e in range(num_episodes):
            q, gripper = joint_motion(int(rng.integers(30, 40)), rng)
            state = np.hstack([np.degrees(q), 100 * gripper[:, None]])
            command = np.vstack([state[1:], state[-1:]])  # the leader arm: the next position
            writer.add_episode(
                {
                    "observation.state": state.astype(np.float32),
                    "action": command.astype(np.float32),
                    "observation.images.front": _frames(q, size, seed + e, wrist=False),
                    "observation.images.wrist": _frames(q, size, seed + e + 1, wrist=True),
                },
                task=TASKS[e % len(TASKS)],
            )
    return write_arm6(root.parent / f"{root.name}.urdf")


def write_franka_dataset(root: Path, *, num_episodes: int = 6, seed: int = 0, size=(32, 32)) -> None:
    names = ("x", "y", "z", "qx", "qy", "qz", "qw", "gripper_width")
    features = {
        "observation.state": FeatureSpec("float32", (8,), names),
        "action": FeatureSpec("float32", (7,), ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "close_gripper")),
        "observation.images.agentview": _video(size),
        "observation.images.wrist_image": _video(size),
    }
    rng = np.random.default_rng(seed)
    with LeRobotWriter(root, fps=15, robot_type="franka", features=features, gop=8) as writer:
        for e in range(num_episodes):
            pos, rot, gripper = trajectory(int(rng.integers(30, 40)), rng)
            state = np.hstack([pos, matrix_to_quat(rot), 0.08 * gripper[:, None]])
            action = np.zeros((len(pos), 7))
            action[:-1, :3] = np.diff(pos, axis=0)
            action[:, 6] = 1.0 - gripper  # 1 closes
            writer.add_episode(
                {
                    "observation.state": state.astype(np.float32),
                    "action": action.astype(np.float32),
                    "observation.images.agentview": render(pos, size, wrist=False, seed=seed + e),
                    "observation.images.wrist_image": render(pos, size, wrist=True, seed=seed + e + 1),
                },
                task=TASKS[e % len(TASKS)],
            )


def write_bimanual_dataset(root: Path, *, num_episodes: int = 6, seed: int = 0, size=(32, 32)) -> Path:
    """ALOHA's layout with two copies of the 6-DoF arm; returns the arm's model file."""
    names = tuple(f"{side}_{j}" for side in ("left", "right") for j in (*ARM6_JOINTS, "gripper"))
    features = {
        "observation.state": FeatureSpec("float32", (14,), names),
        "action": FeatureSpec("float32", (14,), names),
        "observation.images.cam_high": _video(size),
        "observation.images.cam_left_wrist": _video(size),
        "observation.images.cam_right_wrist": _video(size),
    }
    rng = np.random.default_rng(seed)
    with LeRobotWriter(root, fps=10, robot_type="aloha", features=features, gop=8) as writer:
        for e in range(num_episodes):
            T = int(rng.integers(30, 40))
            (ql, gl), (qr, gr) = joint_motion(T, rng), joint_motion(T, rng)
            state = np.hstack([ql, 0.04 * gl[:, None], qr, 0.04 * gr[:, None]])
            writer.add_episode(
                {
                    "observation.state": state.astype(np.float32),
                    "action": np.vstack([state[1:], state[-1:]]).astype(np.float32),
                    "observation.images.cam_high": _frames(qr, size, seed + e, wrist=False),
                    "observation.images.cam_left_wrist": _frames(ql, size, seed + e + 1, wrist=True),
                    "observation.images.cam_right_wrist": _frames(qr, size, seed + e + 2, wrist=True),
                },
                task=TASKS[e % len(TASKS)],
            )
    return write_arm6(root.parent / f"{root.name}.urdf")


def entries(root: Path) -> dict[str, dict[str, Any]]:
    """What a user writes under data.entries for the three datasets under root (written by write_all)."""
    return {
        "arm6_demo": {
            "format": "lerobot",
            "embodiment": "arm6",
            "primary_image": ["observation.images.front"],
            "wrist_image": "observation.images.wrist",
            "kinematics": {
                "model": str(root / "arm6.urdf"), "keys": ["observation.state"], "columns": [0, 6],
                "unit": "deg", "ee_body": ARM6_TOOL,
            },
            "gripper": {"key": "action", "index": 6, "closed": 0.0, "open": 100.0},
            "gripper_state": {"key": "observation.state", "index": 6, "closed": 0.0, "open": 100.0},
            "instruction_keys": ["task"],
        },
        "franka_flat": {
            "format": "lerobot",
            "embodiment": "franka_flat",
            "primary_image": ["observation.images.agentview"],
            "wrist_image": "observation.images.wrist_image",
            "pose": {"key": "observation.state", "rotation": "quat"},
            "gripper": {"key": "action", "index": 6, "closed": 1.0, "open": 0.0, "threshold": 0.5},
            "gripper_state": {"key": "observation.state", "index": 7, "closed": 0.0, "open": 0.08},
            "instruction_keys": ["task"],
        },
        "aloha_right": {
            "format": "lerobot",
            "embodiment": "aloha_right",
            "primary_image": ["observation.images.cam_high"],
            "wrist_image": "observation.images.cam_right_wrist",
            "other_images": ["observation.images.cam_left_wrist"],
            "arm": "right",
            "kinematics": {"model": str(root / "aloha.urdf"), "keys": ["observation.state"], "columns": [7, 13],
                           "ee_body": ARM6_TOOL},
            "gripper": {"key": "action", "index": 13, "closed": 0.0, "open": 0.04},
            "gripper_state": {"key": "observation.state", "index": 13, "closed": 0.0, "open": 0.04},
            "instruction_keys": ["task"],
        },
    }  # fmt: skip


def write_all(root: Path, num_episodes: int = 6) -> dict[str, Path]:
    """The three datasets under root (arm6, franka, aloha) and their model files; returns the dataset paths."""
    write_arm6_dataset(root / "arm6", num_episodes=num_episodes, seed=1)
    write_franka_dataset(root / "franka", num_episodes=num_episodes, seed=2)
    write_bimanual_dataset(root / "aloha", num_episodes=num_episodes, seed=3)
    return {"arm6_demo": root / "arm6", "franka_flat": root / "franka", "aloha_right": root / "aloha"}
