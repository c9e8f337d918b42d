"""Inverse kinematics of joint-space serving (lap/serve/ik.py): solve time per chunk and tracking error.

Robosuite's Panda (MJCF, 7 joints, end effector body right_hand) and the tests' SO-101-like URDF (5 joints). Each
chunk is H targets along a smooth joint path (a random sweep of up to +-0.4 rad per joint from a random start
inside the middle of the ranges), so every target is reachable; the solve warm-starts from the path's start, as
the server does from the request's joint state. Reports per arm: solve time per chunk (median, p90, ms) and the
error of the solved joints' forward kinematics against the targets (RMS and max, mm; max, degrees).

    python benchmarks/ik.py [--chunks 50] [--horizon 16]
"""

from __future__ import annotations

import argparse
import logging
import tempfile
from pathlib import Path

import numpy as np
import robosuite

from lap.config import RobotConfig
from lap.language_action.geometry import matrix_to_axis_angle
from lap.serve.ik import Arm
from tests.helpers.robot_models import SO101_JOINTS, SO101_TOOL, write_so101

log = logging.getLogger("benchmarks.ik")


def panda_config() -> RobotConfig:
    xml = Path(robosuite.__file__).parent / "models/assets/robots/panda/robot.xml"
    joints = tuple(f"joint{i}" for i in range(1, 8))
    return RobotConfig(model=str(xml), end_effector="right_hand", joints=joints, fps=20.0,
                       max_joint_velocity=(2.0,) * 7)  # fmt: skip


def so101_config(root: Path) -> RobotConfig:
    return RobotConfig(model=str(write_so101(root / "so101.urdf")), end_effector=SO101_TOOL, joints=SO101_JOINTS,
                       fps=30.0, max_joint_velocity=(3.0,) * 5)  # fmt: skip


def measure(arm: Arm, num_chunks: int, horizon: int, rng: np.random.Generator) -> dict[str, float]:
    """Solve times (ms) and FK-vs-target errors (mm, deg) over num_chunks random smooth chunks."""
    lo, hi = arm.limits.lower, arm.limits.upper
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    s = np.linspace(0.0, 1.0, horizon + 1)[1:, None]
    times, pos_err, rot_err = [], [], []
    for _ in range(num_chunks):
        q0 = mid + rng.uniform(-0.5, 0.5, len(mid)) * half
        path = np.clip(q0 + (3 * s**2 - 2 * s**3) * rng.uniform(-0.4, 0.4, len(mid)), lo, hi)
        poses = [arm.forward(q) for q in path]
        pos_H3, rot_H33 = np.array([p for p, _ in poses]), np.array([r for _, r in poses])
        solution = arm.solve(q0, pos_H3, rot_H33)
        reached = [arm.forward(q) for q in solution.joints_HJ]
        pos_err.extend(np.linalg.norm(p - t) for (p, _), t in zip(reached, pos_H3, strict=True))
        for (_, rot), target in zip(reached, rot_H33, strict=True):
            rot_err.append(np.linalg.norm(matrix_to_axis_angle(target.T @ rot)))
        times.append(solution.solve_s * 1000.0)
    pos_mm = np.array(pos_err) * 1000.0
    return {
        "solve_ms_median": float(np.median(times)),
        "solve_ms_p90": float(np.percentile(times, 90)),
        "error_mm_rms": float(np.sqrt(np.mean(pos_mm**2))),
        "error_mm_max": float(pos_mm.max()),
        "error_deg_max": float(np.degrees(max(rot_err))),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--chunks", type=int, default=50)
    parser.add_argument("--horizon", type=int, default=16)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        for name, cfg in (("panda", panda_config()), ("so101", so101_config(Path(tmp)))):
            figures = measure(Arm(cfg), args.chunks, args.horizon, rng)
            log.info("%s H=%d x %d chunks: %s", name, args.horizon, args.chunks,
                     ", ".join(f"{k} {v:.3f}" for k, v in figures.items()))  # fmt: skip


if __name__ == "__main__":
    main()
