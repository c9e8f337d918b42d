"""A command in the recorder's native action conventions (lap/data/readers/variety.py ACTION_CONVENTIONS).

The simulator always commands an absolute grip-site target (p, R) in the robot base frame and robosuite's gripper
(-1 open, +1 close): `command_vector` in lap/sim/env.py. A dataset recorded in another convention stores that same
command re-expressed, relative to the measured pose (p_t, R_t) of the step it was sent at:

    ee_absolute_base         [p, aa(R)],                          g
    ee_delta_base            [p - p_t, aa(R R_t^T)],              g
    ee_delta_ee              [R_t^T (p - p_t), aa(R_t^T R)],      g
    ee_absolute_base_grip01  [p, aa(R)],                          (g + 1) / 2   (0 open, 1 close)

aa: axis-angle. The `sim` table entry (lap/data/entries.yaml) declares the inverse of each, so every convention
standardizes to the same canonical targets.
"""

from __future__ import annotations

import numpy as np

from lap.data.conventions import ACTION_CONVENTION, ACTION_CONVENTIONS
from lap.language_action.geometry import axis_angle_to_matrix, matrix_to_axis_angle


def check_convention(name: str) -> str:
    """`name` if it is a known convention, else ValueError naming the known ones."""
    if name not in ACTION_CONVENTIONS:
        raise ValueError(f"unknown action convention {name!r}; known: {', '.join(ACTION_CONVENTIONS)}")
    return name


def native_action(convention: str, command: np.ndarray, ee_pos: np.ndarray, ee_rot: np.ndarray) -> np.ndarray:
    """float32 [7]: the absolute base-frame `command` (command_vector's) in `convention`, relative to the
    measured pose (ee_pos [3], ee_rot [3, 3]) at the step it is sent."""
    check_convention(convention)
    if convention == ACTION_CONVENTION:
        return command
    c = np.asarray(command, dtype=np.float64)
    pos, rot, grip = c[:3], axis_angle_to_matrix(c[3:6]), c[6:]
    if convention == "ee_delta_base":
        pos, rot = pos - ee_pos, rot @ ee_rot.T
    elif convention == "ee_delta_ee":
        pos, rot = ee_rot.T @ (pos - ee_pos), ee_rot.T @ rot
    elif convention == "ee_absolute_base_grip01":
        return np.concatenate([c[:6], (grip + 1.0) / 2.0]).astype(np.float32)
    return np.concatenate([pos, matrix_to_axis_angle(rot), grip]).astype(np.float32)
