"""Safety checks on a served action chunk: finiteness, per-step translation and rotation limits, a workspace box.

A chunk [H, 7] holds cumulative deltas relative to the current pose (p_t, R_t), as the model predicts
them (lap/sim/policies.py): a_k = [p_k - p_t (base frame), extrinsic-xyz Euler of R_t^T R_k, gripper].
Target k is (p_t + dp_k, R_t R(euler_k)). The checks, in order:
1. every value finite (a non-finite chunk is always rejected, in either mode);
2. workspace: p_t + dp_k inside [workspace_min, workspace_max];
3. per-step translation |dp_k - dp_{k-1}| <= max_step_translation_m (dp_{-1} = 0, the current pose);
4. per-step rotation angle(R_{k-1}^T R_k) <= max_step_rotation_deg (R_{-1} = I);
5. the gripper target is clipped to [0, 1] in both modes (the executors threshold it at 0.5).
Clip mode projects each target into the box, then rate-limits: each clipped target moves from the previous
clipped target toward the (boxed) prediction by at most the step limit. The box is convex, so when the
robot starts inside it the rate-limited targets stay inside. Reject mode raises UnsafeActionError at the
first violation instead.

A per-step chunk (LAP-3B-Libero under language_action.convention: reference: LIBERO's own OSC delta commands,
a_k = [dp / pos_scale, rotvec / rot_scale, gripper] per step, the rotation turning the base-frame pose) is checked
in the same terms: `apply_safety_per_step` composes it into the cumulative form from the current pose, applies
the checks above, and turns what was clipped back into per-step commands.

A joint-position chunk (serve.robot, lap/serve/ik.py) gets two more checks, `apply_joint_safety`, after the
end-effector checks above and the inverse kinematics: each target inside the joint range [lower, upper], and each
step |q_k - q_{k-1}| <= max_step per joint (q_{-1} the request's joint state: the velocity limit over one control
step). Clip mode clips into the range, then rate-limits from the previous clipped target (the range is a box, so
the targets stay in it); reject mode raises at the first violation.

Legend: H chunk length.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from lap.config import SafetyConfig
from lap.language_action.geometry import (
    axis_angle_to_matrix,
    euler_to_matrix,
    matrix_to_axis_angle,
    matrix_to_euler,
    rot6d_to_matrix,
    transpose33,
)
from lap.serve.ik import JointLimits
from lap.serve.protocol import UnsafeActionError

_TOLERANCE = 1e-6
"""Relative slack on the limits, so a chunk that clip mode produced passes a second check."""


@dataclasses.dataclass(frozen=True)
class SafetyReport:
    """How many actions of a chunk each check changed (clip mode; all zero when nothing was clipped)."""

    workspace: int = 0
    translation: int = 0
    rotation: int = 0
    gripper: int = 0

    def to_dict(self) -> dict[str, int]:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class JointSafetyReport:
    """How many actions of a joint-target chunk the range and velocity checks changed (clip mode)."""

    joint_position: int = 0
    joint_velocity: int = 0

    def to_dict(self) -> dict[str, int]:
        return dataclasses.asdict(self)


def check_finite(x: np.ndarray, name: str) -> np.ndarray:
    """x as float64; raises UnsafeActionError naming the first non-finite entry."""
    x = np.asarray(x, dtype=np.float64)
    bad = ~np.isfinite(x)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise UnsafeActionError(f"{name}: non-finite value {x[idx]} at index {list(idx)}; nothing was sent")
    return x


def _box(dp_H3: np.ndarray, pos: np.ndarray, cfg: SafetyConfig) -> tuple[np.ndarray, int]:
    if cfg.workspace_min is None:
        return dp_H3, 0
    lo, hi = np.asarray(cfg.workspace_min), np.asarray(cfg.workspace_max)
    target_H3 = pos + dp_H3
    outside_H = ((target_H3 < lo - _TOLERANCE) | (target_H3 > hi + _TOLERANCE)).any(axis=1)
    if outside_H.any() and cfg.mode == "reject":
        k = int(np.argmax(outside_H))
        raise UnsafeActionError(
            f"action {k}: target position {np.round(target_H3[k], 4).tolist()} m lies outside the workspace "
            f"{list(cfg.workspace_min)} .. {list(cfg.workspace_max)}"
        )
    return np.where(outside_H[:, None], np.clip(target_H3, lo, hi) - pos, dp_H3), int(outside_H.sum())


def _rate_limit_translation(dp_H3: np.ndarray, cfg: SafetyConfig) -> tuple[np.ndarray, int]:
    limit = cfg.max_step_translation_m
    if limit is None:
        return dp_H3, 0
    out, prev, clipped = np.empty_like(dp_H3), np.zeros(3), 0
    for k, want in enumerate(dp_H3):
        step = want - prev
        size = float(np.linalg.norm(step))
        if size > limit * (1 + _TOLERANCE):
            if cfg.mode == "reject":
                raise UnsafeActionError(
                    f"action {k}: position step {size:.4f} m exceeds max_step_translation_m {limit:g}"
                )
            want, clipped = prev + step * (limit / size), clipped + 1
        out[k] = prev = want
    return out, clipped


def _step_angles(rot_H33: np.ndarray) -> np.ndarray:
    """[H] angle of R_{k-1}^T R_k (R_{-1} = I), radians."""
    prev_H33 = np.concatenate([np.eye(3)[None], rot_H33[:-1]])
    return np.linalg.norm(matrix_to_axis_angle(transpose33(prev_H33) @ rot_H33), axis=-1)


def _rate_limit_rotation(rot_H33: np.ndarray, cfg: SafetyConfig) -> tuple[np.ndarray, int]:
    if cfg.max_step_rotation_deg is None:
        return rot_H33, 0
    limit = np.radians(cfg.max_step_rotation_deg)
    over_H = _step_angles(rot_H33) > limit * (1 + _TOLERANCE)
    if not over_H.any():
        return rot_H33, 0
    first = int(np.argmax(over_H))
    if cfg.mode == "reject":
        raise UnsafeActionError(
            f"action {first}: rotation step {np.degrees(_step_angles(rot_H33)[first]):.2f} deg exceeds "
            f"max_step_rotation_deg {cfg.max_step_rotation_deg:g}"
        )
    # Sequential from the first violation: each step starts from the previous *clipped* target.
    # scipy's Rotation is used for these single 3 x 3 steps (the vectorized geometry helpers cost ~1 ms a call).
    out, clipped = rot_H33.copy(), 0
    prev = Rotation.from_matrix(out[first - 1]) if first else Rotation.identity()
    for k in range(first, len(out)):
        step = (prev.inv() * Rotation.from_matrix(rot_H33[k])).as_rotvec()
        angle = float(np.linalg.norm(step))
        if angle > limit * (1 + _TOLERANCE):
            step, clipped = step * (limit / angle), clipped + 1
        prev = prev * Rotation.from_rotvec(step)
        out[k] = prev.as_matrix()
    return out, clipped


def apply_safety(chunk_H7: np.ndarray, state: np.ndarray, cfg: SafetyConfig) -> tuple[np.ndarray, SafetyReport]:
    """The chunk that may be sent (float64 [H, 7]) and what was clipped. `state` is the request's physical
    10-D state (its first three entries are the current position p_t)."""
    chunk = check_finite(chunk_H7, "actions")
    if chunk.ndim != 2 or chunk.shape[1] != 7:
        raise UnsafeActionError(f"actions: expected shape [H, 7], got {list(chunk.shape)}")
    pos = check_finite(state, "state")[:3]
    dp_H3, n_box = _box(chunk[:, :3], pos, cfg)
    dp_H3, n_trans = _rate_limit_translation(dp_H3, cfg)
    rot_H33, n_rot = _rate_limit_rotation(euler_to_matrix(chunk[:, 3:6], "xyz"), cfg)
    euler_H3 = matrix_to_euler(rot_H33, "xyz") if n_rot else chunk[:, 3:6]
    gripper_H = np.clip(chunk[:, 6], 0.0, 1.0)
    n_grip = int((gripper_H != chunk[:, 6]).sum())
    safe = np.concatenate([dp_H3, euler_H3, gripper_H[:, None]], axis=1)
    return safe, SafetyReport(workspace=n_box, translation=n_trans, rotation=n_rot, gripper=n_grip)


LIBERO_OSC_SCALES = (0.05, 0.5)
"""LIBERO's OSC_POSE output_max: metres and radians per unit of a delta command."""


def apply_safety_per_step(
    chunk_H7: np.ndarray, state: np.ndarray, cfg: SafetyConfig, scales: tuple[float, float] = LIBERO_OSC_SCALES
) -> tuple[np.ndarray, SafetyReport]:
    """apply_safety for per-step delta commands (module docstring); the chunk comes back unchanged when nothing
    was clipped."""
    chunk = check_finite(chunk_H7, "actions")
    if chunk.ndim != 2 or chunk.shape[1] != 7:
        raise UnsafeActionError(f"actions: expected shape [H, 7], got {list(chunk.shape)}")
    state = check_finite(state, "state")
    pos_scale, rot_scale = scales
    R0 = rot6d_to_matrix(state[3:9])
    steps_H33 = axis_angle_to_matrix(chunk[:, 3:6] * rot_scale)
    absolute, R = [], R0
    for step in steps_H33:  # base-frame turns: R_k = step_k R_{k-1}
        R = step @ R
        absolute.append(R)
    absolute_H33 = np.stack(absolute)
    cumulative = np.concatenate(
        [np.cumsum(chunk[:, :3] * pos_scale, axis=0), matrix_to_euler(transpose33(R0) @ absolute_H33, "xyz"),
         chunk[:, 6:]], axis=1,
    )  # fmt: skip
    safe, report = apply_safety(cumulative, state, cfg)
    if not (report.workspace or report.translation or report.rotation):
        return np.concatenate([chunk[:, :6], safe[:, 6:]], axis=1), report
    dp_H3 = np.diff(np.concatenate([np.zeros((1, 3)), safe[:, :3]]), axis=0) / pos_scale
    R_H33 = R0 @ euler_to_matrix(safe[:, 3:6], "xyz")
    prev_H33 = np.concatenate([R0[None], R_H33[:-1]])
    rotvec_H3 = matrix_to_axis_angle(R_H33 @ transpose33(prev_H33)) / rot_scale
    return np.concatenate([dp_H3, rotvec_H3, safe[:, 6:]], axis=1), report


def _joint_range(q_HJ: np.ndarray, lower: np.ndarray, upper: np.ndarray, names: tuple[str, ...], mode: str) -> int:
    """Targets outside [lower, upper] (with _TOLERANCE slack): their count; raises in reject mode."""
    slack = _TOLERANCE * np.maximum(1.0, np.abs(np.where(np.isfinite(upper - lower), upper - lower, 1.0)))
    outside_HJ = (q_HJ < lower - slack) | (q_HJ > upper + slack)
    if outside_HJ.any() and mode == "reject":
        k, j = (int(i) for i in np.argwhere(outside_HJ)[0])
        raise UnsafeActionError(
            f"action {k}: joint {names[j]!r} target {q_HJ[k, j]:.4f} lies outside its range "
            f"[{lower[j]:.4f}, {upper[j]:.4f}]"
        )
    return int(outside_HJ.any(axis=1).sum())


def _rate_limit_joints(
    q_HJ: np.ndarray, q0_J: np.ndarray, max_step_J: np.ndarray, names: tuple[str, ...], mode: str
) -> tuple[np.ndarray, int]:
    out, prev, clipped = np.empty_like(q_HJ), q0_J, 0
    for k, want in enumerate(q_HJ):
        step = want - prev
        over = np.abs(step) > max_step_J * (1 + _TOLERANCE)
        if over.any():
            if mode == "reject":
                j = int(np.argmax(over))
                raise UnsafeActionError(
                    f"action {k}: joint {names[j]!r} step {step[j]:.4f} exceeds its velocity limit per control "
                    f"step {max_step_J[j]:.4f}"
                )
            want, clipped = prev + np.clip(step, -max_step_J, max_step_J), clipped + 1
        out[k] = prev = want
    return out, clipped


def apply_joint_safety(
    joints_HJ: np.ndarray, q0_J: np.ndarray, limits: JointLimits, cfg: SafetyConfig
) -> tuple[np.ndarray, JointSafetyReport]:
    """Joint targets that may be sent (float64 [H, J]) and how many actions the range and velocity checks changed
    (module docstring). q0_J: the request's joint state."""
    q_HJ = check_finite(joints_HJ, "joint actions")
    if q_HJ.ndim != 2 or q_HJ.shape[1] != len(limits.names):
        raise UnsafeActionError(f"joint actions: expected shape [H, {len(limits.names)}], got {list(q_HJ.shape)}")
    n_range = _joint_range(q_HJ, limits.lower, limits.upper, limits.names, cfg.mode)
    q_HJ = np.clip(q_HJ, limits.lower, limits.upper)
    q_HJ, n_step = _rate_limit_joints(q_HJ, check_finite(q0_J, "joint state"), limits.max_step, limits.names, cfg.mode)
    return q_HJ, JointSafetyReport(joint_position=n_range, joint_velocity=n_step)
