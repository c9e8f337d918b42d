"""Net end-effector motion between two absolute poses, in the base or the end-effector frame.

Legend: T steps in an episode, H action horizon, N samples.

Definitions (ARCHITECTURE.md section 3), with (p0, R0) the pose at t and (p1, R1) the pose at t+n:
- base frame:          dp = p1 - p0,                dR = R1 R0^T
- end-effector frame:  dp = A^T R0^T (p1 - p0),     dR = A^T (R0^T R1) A
A aligns the gripper's frame with the text axes (default `FLIP_X`, 180 degrees about x). A motion
vector is [dp (3, metres), extrinsic-xyz Euler of dR (3, radians: roll, pitch, yaw), gripper (1)].
"""

from __future__ import annotations

import numpy as np

from lap.language_action.config import LanguageActionConfig
from lap.language_action.geometry import (
    CHUNK,
    FLIP_X,
    matmul33,
    matrix_to_euler,
    matvec33,
    transpose33,
    validate_finite,
    validate_rotation,
)

FRAMES = ("base", "end_effector")
"""Frames a language-action can be written in."""


def check_frame(frame: str) -> str:
    """Return `frame` if it is "base" or "end_effector", else raise ValueError."""
    if frame not in FRAMES:
        raise ValueError(f"frame: expected 'base' or 'end_effector', got {frame!r}")
    return frame


def resolve_alignment(alignment: np.ndarray | None = None, cfg: LanguageActionConfig | None = None) -> np.ndarray:
    """The alignment A to use: the given one (validated), else cfg.default_alignment (flip_x unless configured)."""
    if alignment is not None:
        return validate_rotation(alignment, name="alignment")
    if cfg is not None and cfg.default_alignment == "identity":
        return np.eye(3)
    return FLIP_X


def net_motion(
    p0: np.ndarray,
    R0: np.ndarray,
    p1: np.ndarray,
    R1: np.ndarray,
    *,
    frame: str = "base",
    alignment: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Translation [..., 3] and rotation [..., 3, 3] taking pose 0 to pose 1, written in `frame`."""
    A = resolve_alignment(alignment) if check_frame(frame) == "end_effector" else None
    return _net_motion(p0, R0, p1, R1, A)


def _net_motion(
    p0: np.ndarray, R0: np.ndarray, p1: np.ndarray, R1: np.ndarray, A: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """net_motion with the alignment already resolved (None: base frame)."""
    dp = np.asarray(p1, dtype=np.float64) - np.asarray(p0, dtype=np.float64)
    if A is None:
        return dp, matmul33(R1, transpose33(R0))
    R0t = transpose33(R0)
    dp_ee = matvec33(A.T, matvec33(R0t, dp))
    dR_ee = matmul33(matmul33(A.T, matmul33(R0t, R1)), A)
    return dp_ee, dR_ee


def ee_to_base(
    dp_ee: np.ndarray, dR_ee: np.ndarray, R0: np.ndarray, *, alignment: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Invert the end-effector frame: (dp, dR) in the base frame from the EE-frame motion and R0.

    p1 - p0 = R0 A dp_ee and R1 = R0 A dR_ee A^T, so the base-frame dR = R1 R0^T = (R0 A) dR_ee (R0 A)^T.
    """
    A = resolve_alignment(alignment)
    R0A = matmul33(R0, A)
    return matvec33(R0A, dp_ee), matmul33(matmul33(R0A, dR_ee), transpose33(R0A))


def motion_vector(
    p0: np.ndarray,
    R0: np.ndarray,
    p1: np.ndarray,
    R1: np.ndarray,
    gripper: np.ndarray,
    *,
    frame: str = "base",
    alignment: np.ndarray | None = None,
) -> np.ndarray:
    """[..., 7] = [dp, euler_xyz(dR), gripper]: the numbers a language-action states (poses are trusted
    here; window_motion and describe_motion validate them)."""
    A = resolve_alignment(alignment) if check_frame(frame) == "end_effector" else None
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    R0, R1 = np.asarray(R0, dtype=np.float64), np.asarray(R1, dtype=np.float64)
    batch = np.broadcast_shapes(p0.shape[:-1], R0.shape[:-2], p1.shape[:-1], R1.shape[:-2], np.shape(gripper))
    flat = [
        np.broadcast_to(x, (*batch, *tail)).reshape(-1, *tail)
        for x, tail in ((p0, (3,)), (R0, (3, 3)), (p1, (3,)), (R1, (3, 3)), (np.asarray(gripper, np.float64), ()))
    ]
    out = np.empty((len(flat[0]), 7))
    for i in range(0, len(out), CHUNK):  # chunks stay in cache: ~3x faster on large batches
        c0, r0, c1, r1, g = (x[i : i + CHUNK] for x in flat)
        dp, dR = _net_motion(c0, r0, c1, r1, A)
        out[i : i + CHUNK, :3], out[i : i + CHUNK, 3:6], out[i : i + CHUNK, 6] = dp, matrix_to_euler(dR, "xyz"), g
    return out.reshape(*batch, 7)


def _check_episode(
    ee_pos: np.ndarray, ee_rot: np.ndarray, gripper: np.ndarray, prefix: str = "ee"
) -> tuple[np.ndarray, ...]:
    pos_name, rot_name = f"{prefix}_pos", f"{prefix}_rot"
    ee_pos = validate_finite(ee_pos, name=pos_name)
    gripper = validate_finite(gripper, name="gripper")
    if ee_pos.ndim != 2 or ee_pos.shape[1] != 3 or ee_pos.shape[0] == 0:
        raise ValueError(f"{pos_name}: expected shape [T, 3] with T >= 1, got {list(ee_pos.shape)}")
    T = ee_pos.shape[0]
    ee_rot = validate_rotation(ee_rot, name=rot_name)
    if ee_rot.shape != (T, 3, 3):
        raise ValueError(f"{rot_name}: expected shape [{T}, 3, 3] to match {pos_name}, got {list(ee_rot.shape)}")
    if gripper.shape != (T,):
        raise ValueError(f"gripper: expected shape [{T}] to match {pos_name}, got {list(gripper.shape)}")
    return ee_pos, ee_rot, gripper


def window_motion(
    ee_pos: np.ndarray,
    ee_rot: np.ndarray,
    gripper: np.ndarray,
    num_steps: int,
    frame: str = "base",
    alignment: np.ndarray | None = None,
) -> np.ndarray:
    """[T, 7] net motion from each step t to t + num_steps, the window cut at the last step.

    Step t describes the motion to step e = min(t + num_steps, T - 1). `gripper` is the commanded
    gripper of each step (lap.types.Episode), so the window's gripper is the last command inside it,
    g_{e-1} (the reference's "gripper at the last valid step"); the last step gets zero motion and its
    own command (as the reference, which keeps the trajectory length).
    """
    ee_pos, ee_rot, gripper = _check_episode(ee_pos, ee_rot, gripper)
    if int(num_steps) != num_steps or num_steps < 1:
        raise ValueError(f"num_steps: expected an integer >= 1, got {num_steps!r}")
    T = ee_pos.shape[0]
    t = np.arange(T)
    end = np.minimum(t + int(num_steps), T - 1)
    last_command = np.maximum(end - 1, t)
    return motion_vector(
        ee_pos, ee_rot, ee_pos[end], ee_rot[end], gripper[last_command], frame=frame, alignment=alignment
    )


def action_chunk(
    ee_pos: np.ndarray,
    ee_rot: np.ndarray,
    gripper: np.ndarray,
    horizon: int,
    target_pos: np.ndarray | None = None,
    target_rot: np.ndarray | None = None,
) -> np.ndarray:
    """[T, H, 7] flow-matching targets: cumulative deltas relative to the pose at t.

    a_k = [p_{t+k+1} - p_t, euler_xyz(R_t^T R_{t+k+1}), g_{t+k}] for k = 0..H-1, indices past the end
    padded with the last step (reference section 2.3: translation in the base frame, rotation in the
    body frame). `gripper` is the commanded gripper (lap.types.Episode): a_k is what to execute at step
    t+k, i.e. move towards the pose of t+k+1 while commanding g_{t+k}.

    With the commanded poses (target_pos [T, 3], target_rot [T, 3, 3]: the absolute controller target
    sent at each step, reached around the next one) the chunk describes those instead:
    a_k = [c_{t+k} - p_t, euler_xyz(R_t^T C_{t+k}), g_{t+k}], still relative to the measured pose p_t.
    Executed as targets p_t + dp_k, it sends exactly the recorded commands (docs/language_actions.md).
    """
    ee_pos, ee_rot, gripper = _check_episode(ee_pos, ee_rot, gripper)
    if int(horizon) != horizon or horizon < 1:
        raise ValueError(f"horizon: expected an integer >= 1, got {horizon!r}")
    T = ee_pos.shape[0]
    cmd_TH = np.minimum(np.arange(T)[:, None] + np.arange(int(horizon))[None, :], T - 1)
    if (target_pos is None) != (target_rot is None):
        raise ValueError("target_pos and target_rot: give both commanded poses or neither")
    if target_pos is None:
        idx_TH = np.minimum(np.arange(T)[:, None] + np.arange(1, int(horizon) + 1)[None, :], T - 1)
        goal_pos, goal_rot = ee_pos[idx_TH], ee_rot[idx_TH]
    else:
        target_pos, target_rot, _ = _check_episode(target_pos, target_rot, gripper, prefix="target")
        goal_pos, goal_rot = target_pos[cmd_TH], target_rot[cmd_TH]
    dp_TH3 = goal_pos - ee_pos[:, None, :]
    dR_TH33 = matmul33(transpose33(ee_rot)[:, None], goal_rot)
    return np.concatenate([dp_TH3, matrix_to_euler(dR_TH33, "xyz"), gripper[cmd_TH][..., None]], axis=-1)


def window_steps_for(fps: float, cfg: LanguageActionConfig) -> int:
    """Steps in one language-action window: cfg.window_steps, or round(window_seconds * fps) (>= 1)."""
    if cfg.window_steps is not None:
        return int(cfg.window_steps)
    if not np.isfinite(fps) or fps <= 0:
        raise ValueError(f"fps: expected a positive number, got {fps!r}")
    return max(1, round(cfg.window_seconds * fps))
