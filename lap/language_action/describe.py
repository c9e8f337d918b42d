"""Read an episode's end-effector track from a file and write its language-actions (`lap describe`).

Accepted files (T steps; poses absolute, in the robot base frame, metres and radians):

- `.npz` or `.json` (an object of arrays): `ee_pos` [T, 3]; exactly one rotation key: `ee_quat`
  [T, 4] (xyzw), `ee_rot` [T, 3, 3] (or [T, 9] row-major) or `ee_euler` [T, 3] (extrinsic xyz: roll,
  pitch, yaw); `gripper` [T] (1 = open); optional `fps` (scalar) and `alignment` [3, 3] (A for the
  end-effector frame).
- `.npy`: one float array [T, 7] = [pos, euler xyz, gripper], [T, 8] = [pos, quat xyzw, gripper] or
  [T, 13] = [pos, rotation row-major, gripper].
- `.parquet`: one row per step with the `.npz` keys as columns (list columns for vectors; `fps`, if
  present, constant).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from lap.language_action import reference_convention
from lap.language_action.config import LanguageActionConfig
from lap.language_action.geometry import (
    FLIP_X,
    euler_to_matrix,
    matmul33,
    quat_to_matrix,
    validate_finite,
    validate_rotation,
)
from lap.language_action.motion import check_frame, resolve_alignment, window_motion
from lap.language_action.text import motion_to_text

ROTATION_KEYS = ("ee_quat", "ee_rot", "ee_euler")


@dataclasses.dataclass(frozen=True, kw_only=True)
class PoseTrack:
    """An end-effector track: what a language-action needs from an episode."""

    ee_pos: np.ndarray  # float64 [T, 3]     metres, base frame
    ee_rot: np.ndarray  # float64 [T, 3, 3]  base frame
    gripper: np.ndarray  # float64 [T]        1 = open
    fps: float | None = None
    alignment: np.ndarray | None = None  # float64 [3, 3] or None (configured default)
    source: str = "<memory>"


def _as_array(value: Any, source: str, key: str) -> np.ndarray:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{source}: key {key!r}: expected numbers, got {exc}") from None


def _shaped(arrays: dict[str, Any], key: str, tail: tuple[int, ...], source: str) -> np.ndarray:
    x = _as_array(arrays[key], source, key)
    if x.ndim != 1 + len(tail) or x.shape[1:] != tail or x.shape[0] == 0:
        want = "[T" + "".join(f", {n}" for n in tail) + "]"
        raise ValueError(f"{source}: key {key!r}: expected shape {want} with T >= 1, got {list(x.shape)}")
    return x


def track_from_arrays(arrays: dict[str, Any], source: str) -> PoseTrack:
    """Build and validate a PoseTrack from the keyed arrays of a .npz/.json/.parquet file."""
    for key in ("ee_pos", "gripper"):
        if key not in arrays:
            raise ValueError(f"{source}: missing key {key!r} (expected ee_pos, one of {ROTATION_KEYS}, gripper)")
    present = [k for k in ROTATION_KEYS if k in arrays]
    if len(present) != 1:
        raise ValueError(f"{source}: expected exactly one rotation key of {ROTATION_KEYS}, found {present}")
    try:
        pos = _shaped(arrays, "ee_pos", (3,), source)
        rot_key = present[0]
        if rot_key == "ee_quat":
            rot = quat_to_matrix(_shaped(arrays, rot_key, (4,), source))
        elif rot_key == "ee_euler":
            rot = euler_to_matrix(_shaped(arrays, rot_key, (3,), source))
        else:
            raw = _as_array(arrays[rot_key], source, rot_key)
            rot = (
                raw.reshape(-1, 3, 3)
                if raw.ndim == 2 and raw.shape[1] == 9
                else _shaped(arrays, rot_key, (3, 3), source)
            )
        gripper = _as_array(arrays["gripper"], source, "gripper").reshape(-1)
        fps = float(np.asarray(arrays["fps"]).reshape(-1)[0]) if "fps" in arrays else None
        alignment = validate_rotation(arrays["alignment"], name="alignment") if "alignment" in arrays else None
        track = PoseTrack(ee_pos=pos, ee_rot=rot, gripper=gripper, fps=fps, alignment=alignment, source=source)
        validate_finite(track.ee_pos, name="ee_pos")
        validate_rotation(track.ee_rot, name=rot_key)
        validate_finite(track.gripper, name="gripper")
    except ValueError as exc:
        raise ValueError(exc.args[0] if str(exc).startswith(source) else f"{source}: {exc}") from None
    if gripper.shape[0] != pos.shape[0] or rot.shape[0] != pos.shape[0]:
        raise ValueError(
            f"{source}: ee_pos has {pos.shape[0]} steps but {rot_key} has {rot.shape[0]} and gripper {gripper.shape[0]}"
        )
    return track


def _read_npy(path: Path) -> dict[str, Any]:
    x = np.load(path, allow_pickle=False)
    if x.ndim != 2 or x.shape[1] not in (7, 8, 13):
        raise ValueError(
            f"{path}: expected a [T, 7] (pos, euler xyz, gripper), [T, 8] (pos, quat xyzw, gripper) or "
            f"[T, 13] (pos, rotation row-major, gripper) array, got shape {list(x.shape)}"
        )
    key = {7: "ee_euler", 8: "ee_quat", 13: "ee_rot"}[x.shape[1]]
    return {"ee_pos": x[:, :3], key: x[:, 3:-1], "gripper": x[:, -1]}


def _read_parquet(path: Path) -> dict[str, Any]:
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    out: dict[str, Any] = {}
    for name in table.column_names:
        out[name] = table.column(name).to_pylist()
    if "fps" in out:
        if len(set(out["fps"])) != 1:
            raise ValueError(f"{path}: column 'fps': expected one constant value, got {sorted(set(out['fps']))[:5]}")
        out["fps"] = out["fps"][0]
    return out


def load_track(path: str | Path) -> PoseTrack:
    """Read a .npy/.npz/.json/.parquet end-effector track (keys in the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            arrays = _read_npy(path)
        elif suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        elif suffix == ".json":
            arrays = json.loads(path.read_text())
            if not isinstance(arrays, dict):
                raise ValueError(f"{path}: expected a JSON object of arrays, got {type(arrays).__name__}")
        elif suffix == ".parquet":
            arrays = _read_parquet(path)
        else:
            raise ValueError(f"{path}: unsupported file type {suffix!r}; expected .npy, .npz, .json or .parquet")
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: cannot read: {exc}") from None
    return track_from_arrays(arrays, str(path))


def describe_track(
    track: PoseTrack,
    *,
    frame: str,
    num_steps: int,
    cfg: LanguageActionConfig | None = None,
    dataset: str | None = None,
    alignment: np.ndarray | None = None,
) -> list[str]:
    """The language-action of every window of the track (one per step).

    `dataset` names the table entry whose frame rules apply: under cfg.convention "reference" its flips and
    permutations (lap.language_action.reference_convention), under "exact" its alignment (`alignment`, unless the file
    gives one)."""
    cfg = cfg or LanguageActionConfig()
    check_frame(frame)
    if cfg.convention == "reference":
        motion = reference_convention.window_motion(
            track.ee_pos, track.ee_rot, track.gripper, num_steps, frame, dataset or ""
        )
        return motion_to_text(motion, cfg)
    given = track.alignment if track.alignment is not None else alignment
    A = resolve_alignment(given, cfg) if frame == "end_effector" else None
    motion = window_motion(track.ee_pos, track.ee_rot, track.gripper, num_steps, frame, A)
    return motion_to_text(motion, cfg)


def example_track() -> PoseTrack:
    """A built-in 10 fps pick-and-place: reach forward and down, grasp, lift while turning, place, release."""
    fps, T = 10.0, 60
    s = np.linspace(0.0, 1.0, T)
    smooth = lambda a, b: np.clip((s - a) / (b - a), 0, 1) ** 2 * (3 - 2 * np.clip((s - a) / (b - a), 0, 1))  # noqa: E731
    pos = np.stack(
        [0.40 + 0.15 * smooth(0.0, 0.3) + 0.05 * smooth(0.75, 0.95),
         0.00 + 0.12 * smooth(0.5, 0.75),
         0.30 - 0.18 * smooth(0.05, 0.35) + 0.15 * smooth(0.45, 0.65) - 0.10 * smooth(0.75, 0.9)],
        axis=-1,
    )  # fmt: skip
    yaw = np.radians(45.0) * smooth(0.45, 0.7)
    roll = np.radians(-20.0) * smooth(0.75, 0.9)
    # Gripper pointing down (180 degrees about x), then turned about the base z axis and tilted.
    rot = matmul33(euler_to_matrix(np.stack([roll, np.zeros(T), yaw], -1)), FLIP_X)
    gripper = np.where((s > 0.38) & (s < 0.93), 0.0, 1.0)
    return PoseTrack(ee_pos=pos, ee_rot=rot, gripper=gripper, fps=fps, source="<built-in example>")
