"""`language_action.convention: reference`: what lihzha/lap (3958d14) computes, per dataset, so that its
released checkpoints (LAP-3B, LAP-3B-Libero) are prompted and decoded in the words they were trained on.

The differences from `exact` (docs/language_actions.md section 9; shared reference-differences rows 1-4, 9):

- base-frame rotation: the composition of the per-step Euler deltas euler(R_k^T R_{k+1}), i.e. R_t^T R_{t+n}
  (a body-frame delta), where `exact` writes R_{t+n} R_t^T;
- end-effector frame (policies/transforms/frame_transforms.py transform_actions_to_eef_frame): translation
  R_t^T dp with y and z negated, then (jaco_play) (y, x, -z) or (berkeley_autolab_ur5) (-y, x, z);
  rotation euler(R_t^T (R_t^T R_{t+n}) R_t) with pitch and yaw negated unless the dataset's wrist image is
  rotated 180 degrees (WRIST_ROTATION_PATTERNS), negated again for furniture_bench, every "austin" name, fmb
  and viola, and pitch alone negated for berkeley_autolab_ur5. Names match by substring, as the reference's;
- the window's gripper: the per-step gripper at the last valid step, g[t + valid - 1] with
  valid = min(n, T - t) (g_{T-1} at the end, where `exact` keeps the last command inside the window);
- flow chunks: from the measured poses (the reference has no commanded targets), and for LIBERO the
  dataset's own per-step OSC delta actions, zero-padded (OWN_DELTA_ACTIONS);
- DROID: windows and chunks on the whole episode, frames filtered by the keep ranges afterwards
  (lap/data/readers/standardize.py, lap/data/shards/samples.py read `keep_steps_after_windows`).

Legend: T steps, N rows, H horizon.
"""

from __future__ import annotations

import numpy as np

from lap.language_action.geometry import matmul33, matrix_to_euler, matvec33, transpose33

WRIST_ROTATION_PATTERNS = (
    "droid", "aloha", "mobile_aloha", "furniture_bench_dataset_converted_externally_to_rlds",
    "berkeley_fanuc_manipulation", "berkeley_autolab_ur5", "fmb",
)  # fmt: skip
"""Datasets whose wrist image the reference rotates 180 degrees (datasets/registry.py), by substring."""
PITCH_YAW_FLIP_PATTERNS = ("furniture_bench_dataset_converted_externally_to_rlds", "austin", "fmb", "viola")
"""Datasets whose end-effector pitch and yaw the reference negates once more."""
OWN_DELTA_ACTIONS: dict[str, tuple[str, tuple[int, int]]] = {"libero": ("action", (0, 6))}
"""Dataset -> (step feature, columns) of the per-step delta actions the reference chunks as they are."""
KEEP_RANGES_AFTER_WINDOWS = ("droid",)
"""Datasets whose keep ranges filter frames after windows and chunks are built on the whole episode."""


def wrist_rotated(dataset: str) -> bool:
    return any(p in dataset for p in WRIST_ROTATION_PATTERNS)


def own_delta_actions(dataset: str) -> tuple[str, tuple[int, int]] | None:
    """Where the dataset's own per-step delta actions are, if the reference chunks those (LIBERO)."""
    return OWN_DELTA_ACTIONS.get(dataset)


def keep_ranges_after_windows(dataset: str) -> bool:
    return dataset in KEEP_RANGES_AFTER_WINDOWS


def ee_translation(dp_ee: np.ndarray, dataset: str) -> np.ndarray:
    """[..., 3]: R_t^T dp with y and z negated, then the jaco / ur5 permutations."""
    x, y, z = dp_ee[..., 0], -dp_ee[..., 1], -dp_ee[..., 2]
    if "jaco_play" in dataset:
        x, y, z = y, x, -z
    elif "berkeley_autolab_ur5" in dataset:
        x, y, z = -y, x, z
    return np.stack([x, y, z], axis=-1)


def ee_euler(R0: np.ndarray, dR: np.ndarray, dataset: str) -> np.ndarray:
    """[..., 3]: euler_xyz(R0^T dR R0) with the reference's sign flips (dR = R_t^T R_{t+n})."""
    R0t = transpose33(R0)
    euler = matrix_to_euler(matmul33(matmul33(R0t, dR), R0), "xyz")
    flip = np.array([1.0, -1.0, -1.0])
    if not wrist_rotated(dataset):
        euler = euler * flip
    if any(p in dataset for p in PITCH_YAW_FLIP_PATTERNS):
        euler = euler * flip
    elif "berkeley_autolab_ur5" in dataset:
        euler = euler * np.array([1.0, -1.0, 1.0])
    return euler


def window_motion(
    ee_pos: np.ndarray, ee_rot: np.ndarray, gripper: np.ndarray, num_steps: int, frame: str, dataset: str
) -> np.ndarray:
    """[T, 7] language-action motions as the reference computes them (arrays validated by the caller)."""
    T = ee_pos.shape[0]
    t = np.arange(T)
    end = np.minimum(t + int(num_steps), T - 1)
    last = np.minimum(t + int(num_steps), T) - 1  # t + valid - 1, valid = min(n, T - t)
    R0t = transpose33(ee_rot)
    dp = ee_pos[end] - ee_pos
    dR = matmul33(R0t, ee_rot[end])
    if frame == "base":
        rot = matrix_to_euler(dR, "xyz")
    else:
        dp = ee_translation(matvec33(R0t, dp), dataset)
        rot = ee_euler(ee_rot, dR, dataset)
    return np.concatenate([dp, rot, gripper[last][:, None]], axis=-1)


def own_delta_chunk(delta_actions: np.ndarray, gripper: np.ndarray, horizon: int) -> np.ndarray:
    """[T, H, 7]: the dataset's per-step deltas [T, 6] and gripper [T] at t..t+H-1, zeros past the end."""
    per_step = np.concatenate([delta_actions, gripper[:, None]], axis=-1)
    T = per_step.shape[0]
    padded = np.concatenate([per_step, np.zeros((int(horizon), per_step.shape[1]))], axis=0)
    idx = np.arange(T)[:, None] + np.arange(int(horizon))[None, :]
    return padded[idx]
