"""Raw episodes (RLDS or LeRobot) to the canonical `Episode`, driven by one table entry per dataset.

An entry (lap/data/table.py) declares where the absolute end-effector pose, gripper, images and
instruction live and how to read them; the functions here apply it. Legend: T steps, J joints.

Gripper transform: g = clip(scale * raw + offset, 0, 1) (or rel2abs for relative commands), then
binarized at `threshold` when set; the result is 1 = open, 0 = closed.
Base-axis fix C (a proper rotation): p' = C p, R' = C R C^T.
Joint-only datasets: the entry's `kinematics` names a model file, and the pose is its forward kinematics
(lap/data/readers/kinematics.py). A LeRobot feature whose names belong to two arms (left_*, right_*) is read only
by an entry that says which `arm` it reads, and then only from that arm's columns.
"""

from __future__ import annotations

import logging
import re
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from lap import PROJECT_NAME
from lap.data.readers.kinematics import chain_for, model_positions
from lap.data.readers.raw import RawEpisode
from lap.data.readers.sources import (
    EPISODE_META,
    EXCLUDED,
    SkipCounter,
    SkipPolicy,
    disjoint_ranges,
    iter_raw,
    slice_raw,
)
from lap.data.table import FROM_META, DatasetEntry, GripperSpec, PoseSpec, get_entry
from lap.language_action import reference_convention
from lap.language_action.geometry import (
    axis_angle_to_matrix,
    euler_to_matrix,
    quat_to_matrix,
    rot6d_to_matrix,
    validate_finite,
    validate_rotation,
)
from lap.types import Episode

logger = logging.getLogger(__name__)


class EpisodeError(ValueError):
    """An episode cannot be standardized; the message names dataset, episode, key and expectation."""


# -- looking values up ------------------------------------------------------------------------------


def _where(entry: DatasetEntry, raw: RawEpisode) -> str:
    return f"{entry.name} episode {raw.source}"


def _lookup(entry: DatasetEntry, raw: RawEpisode, key: str) -> Any:
    if key in raw.steps:
        return raw.steps[key]
    if key in raw.metadata:
        return raw.metadata[key]
    known = sorted(raw.steps) + sorted(raw.metadata)
    raise EpisodeError(f"{_where(entry, raw)}: missing key {key!r} (expected by the table entry); has {known}")


def _numbers(entry: DatasetEntry, raw: RawEpisode, key: str) -> np.ndarray:
    """float64 [T, width]: a numeric step feature, flattened per step."""
    values = np.asarray(_lookup(entry, raw, key))
    if values.dtype.kind not in "fiub":
        raise EpisodeError(f"{_where(entry, raw)}: {key}: expected numbers, got dtype {values.dtype}")
    return values.reshape(values.shape[0], -1).astype(np.float64)


def _columns(entry: DatasetEntry, raw: RawEpisode, key: str, cols: tuple[int, int] | int | None) -> np.ndarray:
    values = _numbers(entry, raw, key)
    if cols is None:
        if values.shape[1] != 1:
            raise EpisodeError(f"{_where(entry, raw)}: {key}: expected one value per step, got {values.shape[1]}")
        return values[:, 0]
    lo, hi = (cols, cols + 1) if isinstance(cols, int) else cols
    if isinstance(cols, int) and cols < 0:
        lo, hi = values.shape[1] + cols, values.shape[1] + cols + 1
    if not 0 <= lo < hi <= values.shape[1]:
        raise EpisodeError(f"{_where(entry, raw)}: {key}: columns {cols} out of range for width {values.shape[1]}")
    out = values[:, lo:hi]
    return out[:, 0] if isinstance(cols, int) else out


def episode_id(raw: RawEpisode) -> str:
    """Unique within a source: shard file name and record index (RLDS), dataset dir and index (LeRobot);
    a "#start-stop" suffix for a part cut by keep ranges."""
    return str(raw.metadata.get("episode_key") or Path(raw.source).name)


# -- pose, gripper, images, instruction ------------------------------------------------------------


def _nearest_rotation(R: np.ndarray, where: str) -> np.ndarray:
    """Stored rotations are float32 or rounded; accept 1e-3 error, then project onto SO(3) (SVD)."""
    try:
        validate_rotation(R, atol=1e-3, name=where)
    except ValueError as exc:
        raise EpisodeError(str(exc)) from None
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt


_POS_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}


def _rotation(spec: PoseSpec, r: np.ndarray) -> np.ndarray:
    if spec.angle_unit == "deg":
        r = np.radians(r)
    if spec.rotation == "euler":
        return euler_to_matrix(r, spec.euler_order)
    if spec.rotation == "quat":
        return quat_to_matrix(r, spec.quat_layout)
    if spec.rotation == "axis_angle":
        return axis_angle_to_matrix(r)
    if spec.rotation == "rot6d":
        return rot6d_to_matrix(r)
    if spec.rotation == "rot6d_rows":  # the first two rows of R are the first two columns of R^T
        return rot6d_to_matrix(r).transpose(0, 2, 1)
    side = int(round(np.sqrt(r.shape[1])))
    M = r.reshape(-1, side, side)
    return (M.transpose(0, 2, 1) if spec.rotation == "matrix_colmajor" else M)[:, :3, :3]


def _stored_pose(entry: DatasetEntry, raw: RawEpisode, spec: PoseSpec) -> tuple[np.ndarray, np.ndarray]:
    where = _where(entry, raw)
    rot_key = spec.rot_key or spec.key
    p = _columns(entry, raw, spec.key, spec.pos)
    r = _columns(entry, raw, rot_key, spec.rot)
    try:
        validate_finite(p, name=f"{where}: {spec.key}[:, {spec.pos[0]}:{spec.pos[1]}]")
        validate_finite(r, name=f"{where}: {rot_key}[:, {spec.rot[0]}:{spec.rot[1]}]")
        R = _rotation(spec, r)
    except ValueError as exc:
        raise EpisodeError(f"{where}: {rot_key}: {exc}") from None
    return p * _POS_UNITS[spec.pos_unit], _nearest_rotation(R, f"{where}: {rot_key} rotation")


def joint_positions(entry: DatasetEntry, raw: RawEpisode) -> np.ndarray:
    """float64 [T, J]: the stored joint positions the entry's kinematics reads (its keys side by side, its columns)."""
    spec = entry.kinematics
    assert spec is not None
    q = np.concatenate([_numbers(entry, raw, key) for key in spec.keys], axis=1)
    lo, hi = spec.columns or (0, q.shape[1])
    what = f"{'+'.join(spec.keys)}[:, {lo}:{hi}]"
    if hi > q.shape[1]:
        raise EpisodeError(f"{_where(entry, raw)}: {what}: out of range for width {q.shape[1]}")
    try:
        return validate_finite(q[:, lo:hi], name=f"{_where(entry, raw)}: {what}")
    except ValueError as exc:
        raise EpisodeError(str(exc)) from None


def _kinematic_pose(entry: DatasetEntry, raw: RawEpisode) -> tuple[np.ndarray, np.ndarray]:
    spec = entry.kinematics
    assert spec is not None
    chain = chain_for(spec)  # a bad model file is a KinematicsError for the whole source, not an episode skip
    q = joint_positions(entry, raw)
    if q.shape[1] != len(chain.joints):
        names = ", ".join(j.name for j in chain.joints)
        raise EpisodeError(
            f"{_where(entry, raw)}: {'+'.join(spec.keys)}: {q.shape[1]} joint columns, but {spec.model} has "
            f"{len(chain.joints)} joints from {chain.base!r} to {chain.ee!r} ({names}); set kinematics.columns"
        )
    return chain.forward(model_positions(spec, chain, q))


def read_pose(entry: DatasetEntry, raw: RawEpisode, spec: PoseSpec | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Absolute end-effector pose (p [T, 3] metres, R [T, 3, 3]) in the canonical base frame: the measured
    pose (entry.pose, or the forward kinematics of entry.kinematics), or the one `spec` describes
    (entry.target_pose, the commanded pose)."""
    if spec is None and entry.kinematics is not None:
        p, R = _kinematic_pose(entry, raw)
    else:
        p, R = _stored_pose(entry, raw, spec or entry.pose)
    if spec is not None and spec.delta is not None:  # relative to the measured pose, in the dataset's own axes
        p_t, R_t = _kinematic_pose(entry, raw) if entry.kinematics is not None else _stored_pose(entry, raw, entry.pose)
        if spec.delta == "base":
            p, R = p_t + p, R @ R_t
        else:
            p, R = p_t + np.einsum("tij,tj->ti", R_t, p), R_t @ R
    if entry.base_axes is not None:
        C = np.asarray(entry.base_axes)
        p, R = p @ C.T, C @ R @ C.T
    return p, R


def rel2abs(rel_T: np.ndarray) -> np.ndarray:
    """Relative gripper commands (+1 close, -1 open, ~0 hold) -> absolute state, 1 = open, 0 = closed.

    Before the first command the gripper is taken to be in the opposite state (the first command is
    assumed not to be redundant); with no command at all it is open.
    """
    target = np.where(rel_T > 0.1, 0.0, np.where(rel_T < -0.1, 1.0, np.nan))
    given = ~np.isnan(target)
    if not given.any():
        return np.ones_like(rel_T, dtype=np.float64)
    last = np.maximum.accumulate(np.where(given, np.arange(len(rel_T)), -1))
    start = 1.0 - target[np.argmax(given)]
    return np.where(last >= 0, target[np.maximum(last, 0)], start)


def with_convention(entry: DatasetEntry, raw: RawEpisode) -> DatasetEntry:
    """`entry` with the target_pose and gripper of the action convention the episode records (its
    action_convention_key), or `entry` itself when it has no such key or the episode no per-episode lap/* columns at
    all (a dataset recorded before they existed, or not by the simulator: its actions are the entry's own)."""
    key = entry.action_convention_key
    columns = raw.metadata.get(EPISODE_META)
    if key is None or columns is None:
        return entry
    where = f"{_where(entry, raw)} (meta/episodes/): field {key!r}"
    if key not in columns:
        raise EpisodeError(f"{where}: missing; the table entry reads the episode's action convention from it")
    name = columns[key]
    if name not in entry.action_conventions:
        declared = ", ".join(entry.action_conventions)
        raise EpisodeError(f"{where}: convention {name!r} is not declared by the table entry; declared: {declared}")
    action = entry.action_conventions[name]
    return entry.model_copy(update={"target_pose": action.target_pose, "gripper": action.gripper})


def read_gripper(entry: DatasetEntry, raw: RawEpisode, spec: GripperSpec) -> np.ndarray:
    """[T] gripper, 1 = open, 0 = closed."""
    values = _columns(entry, raw, spec.key, spec.index)
    try:
        validate_finite(values, name=f"{_where(entry, raw)}: {spec.key}")
    except ValueError as exc:
        raise EpisodeError(str(exc)) from None
    scale, offset = spec.transform
    g = rel2abs(values) if spec.relative else np.clip(scale * values + offset, 0.0, 1.0)
    return (g > spec.threshold).astype(np.float64) if spec.threshold is not None else g


def _image(entry: DatasetEntry, raw: RawEpisode, key: str, rotate_180: bool) -> np.ndarray:
    images = np.asarray(_lookup(entry, raw, key))
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
        got = f"{images.dtype} {list(images.shape)}"
        raise EpisodeError(f"{_where(entry, raw)}: {key}: expected uint8 [T, H, W, 3] images, got {got}")
    return np.ascontiguousarray(images[:, ::-1, ::-1]) if rotate_180 else images


def primary_image_key(entry: DatasetEntry, raw: RawEpisode) -> str:
    """The external camera of this episode: a stateless per-episode choice when the entry lists several."""
    keys = entry.primary_image
    whole = episode_id(raw).split("#")[0]  # every part of an episode keeps its camera
    return keys[zlib.crc32(whole.encode()) % len(keys)] if len(keys) > 1 else keys[0]


def _texts(value: Any) -> list[str]:
    if isinstance(value, str):
        return [value]
    return [str(v) for v in np.asarray(value, dtype=object).reshape(-1)]


def instructions(entry: DatasetEntry, raw: RawEpisode) -> list[str]:
    """Distinct non-empty instructions, in instruction_keys order (then step order)."""
    found: list[str] = []
    for key in entry.instruction_keys:
        if key in raw.steps or key in raw.metadata:
            for text in _texts(_lookup(entry, raw, key)):
                text = text.strip()
                if text and text not in found:
                    found.append(text)
    if not found and entry.fallback_instruction:
        found.append(entry.fallback_instruction)
    return found


def _side_value(entry: DatasetEntry, raw: RawEpisode, value: Any, key: str) -> Any:
    if value != FROM_META:
        return value
    side = raw.metadata.get(PROJECT_NAME)
    if not isinstance(side, dict) or key not in side:
        raise EpisodeError(f"{_where(entry, raw)}: {FROM_META} with key {key!r} is required by the table entry")
    return side[key]


def _alignment(entry: DatasetEntry, raw: RawEpisode) -> np.ndarray:
    A = np.asarray(_side_value(entry, raw, entry.alignment, "alignment"), dtype=np.float64)
    try:
        return validate_rotation(A, name=f"{_where(entry, raw)}: alignment")
    except ValueError as exc:
        raise EpisodeError(str(exc)) from None


def _fps(entry: DatasetEntry, raw: RawEpisode) -> float:
    fps = entry.fps if entry.fps is not None else raw.metadata.get("fps")
    if fps is None or not np.isfinite(fps) or fps <= 0:
        raise EpisodeError(f"{_where(entry, raw)}: fps must be positive (table entry or info.json), got {fps!r}")
    return float(fps)


# -- multi-arm datasets -------------------------------------------------------------------------------

_ARM_NAME = re.compile(r"(left|right)(?:[_.\-\s]|$)")


def arm_of(column_name: str) -> str | None:
    """The arm a feature column belongs to by its name (left_waist, right_shoulder_pan.pos), or None."""
    match = _ARM_NAME.match(column_name.strip().lower())
    return match.group(1) if match else None


def _read_columns(entry: DatasetEntry, raw: RawEpisode) -> dict[str, set[int]]:
    """Every numeric column the entry reads, by step feature."""
    out: dict[str, set[int]] = {}

    def add(key: str, cols: tuple[int, int] | int | None, width: int) -> None:
        if isinstance(cols, int):
            idx = {cols % width} if -width <= cols < width else set()
        else:
            lo, hi = cols or (0, width)
            idx = set(range(lo, min(hi, width)))
        out.setdefault(key, set()).update(idx)

    def width(key: str) -> int:
        return int(np.prod(np.shape(_lookup(entry, raw, key))[1:], dtype=np.int64))

    for pose in (entry.pose, entry.target_pose):
        if pose is not None:
            add(pose.key, pose.pos, width(pose.key))
            add(pose.rot_key or pose.key, pose.rot, width(pose.rot_key or pose.key))
    if entry.kinematics is not None:
        start = 0
        lo, hi = entry.kinematics.columns or (0, sum(width(k) for k in entry.kinematics.keys))
        for key in entry.kinematics.keys:
            w = width(key)
            add(key, (max(lo - start, 0), max(min(hi - start, w), 0)), w)
            start += w
    for gripper in (entry.gripper, entry.gripper_state):
        if gripper is not None:
            add(gripper.key, gripper.index, width(gripper.key))
    return out


def check_arm(entry: DatasetEntry, raw: RawEpisode) -> None:
    """Refuse to read a two-arm feature (its LeRobot column names) unless the entry picked an arm, and then
    refuse columns of the other arm."""
    names_by_key = raw.metadata.get("feature_names") or {}
    for key, columns in _read_columns(entry, raw).items():
        names = names_by_key.get(key)
        arms = sorted({a for a in map(arm_of, names or ()) if a})
        if len(arms) < 2:
            continue
        if entry.arm is None:
            raise EpisodeError(
                f"{_where(entry, raw)}: {key} holds the columns of {len(arms)} arms ({', '.join(arms)}: "
                f"{', '.join(names[:3])}, ...); an entry reads one arm: set `arm: {arms[0]}` (or another) and that "
                "arm's columns (lap inspect --suggest proposes them)"
            )
        other = [f"{c} {names[c]}" for c in sorted(columns) if c < len(names) and arm_of(names[c]) != entry.arm]
        if other:
            where = f"{_where(entry, raw)}: {key}"
            raise EpisodeError(f"{where}: the entry reads arm {entry.arm!r}, but columns {other} are not of it")


# -- the episode ------------------------------------------------------------------------------------


def standardize_episode(entry: DatasetEntry | str, raw: RawEpisode, *, with_images: bool = True) -> Episode:
    """The canonical Episode of one raw episode, by table entry (or its name).

    Raises EpisodeError for what cannot be standardized, zero-length and unlabeled episodes included;
    `iter_episodes` counts those as skips instead.
    """
    entry = get_entry(entry) if isinstance(entry, str) else entry
    entry = with_convention(entry, raw)
    check_arm(entry, raw)
    if entry.drop_first_steps:
        raw = slice_raw(raw, min(entry.drop_first_steps, len(raw)), len(raw))
    if len(raw) == 0:
        raise EpisodeError(f"{_where(entry, raw)}: zero-length episode")
    texts = instructions(entry, raw)
    if not texts:
        raise EpisodeError(f"{_where(entry, raw)}: no instruction under {list(entry.instruction_keys)}")
    ee_pos, ee_rot = read_pose(entry, raw)
    target_pos, target_rot = read_pose(entry, raw, entry.target_pose) if entry.target_pose else (None, None)
    own = reference_convention.own_delta_actions(entry.name)  # LIBERO's per-step deltas, chunked by that convention
    delta_actions = _columns(entry, raw, *own) if own else None
    gripper = read_gripper(entry, raw, entry.gripper)
    state = read_gripper(entry, raw, entry.gripper_state) if entry.gripper_state else None
    primary = wrist = None
    if with_images:
        primary = _image(entry, raw, primary_image_key(entry, raw), False)
        wrist = _image(entry, raw, entry.wrist_image, entry.rotate_wrist_180) if entry.wrist_image else None
    joints = None
    if entry.joints_key:
        joints = np.asarray(_lookup(entry, raw, entry.joints_key), dtype=np.float64).reshape(len(raw), -1)
    side = raw.metadata.get(PROJECT_NAME) if isinstance(raw.metadata.get(PROJECT_NAME), dict) else {}
    scalars = {k: v for k, v in raw.metadata.items() if isinstance(v, str | int | float | bool | np.generic)}
    return Episode(
        dataset=entry.name,
        episode_id=episode_id(raw),
        embodiment=str(_side_value(entry, raw, entry.embodiment, "embodiment")),
        fps=_fps(entry, raw),
        instruction=texts[0],
        ee_pos=ee_pos,
        ee_rot=ee_rot,
        gripper=gripper,
        image_primary=primary,
        image_wrist=wrist,
        alignment=_alignment(entry, raw),
        joints=joints,
        instructions=tuple(texts[1:]),
        metadata={**scalars, **side, "source_record": raw.source, **_keep_steps(raw)},
        gripper_state=state,
        target_pos=target_pos,
        target_rot=target_rot,
        delta_actions=delta_actions,
    )


# -- a whole source -----------------------------------------------------------------------------------


def _successful(entry: DatasetEntry, raw: RawEpisode) -> bool:
    value = _lookup(entry, raw, entry.success_key)
    if entry.success_match is not None:  # e.g. DROID's file_path: .../success/... or .../failure/...
        return entry.success_match in _texts(value)[0]
    return bool(np.asarray(value).reshape(-1)[0])


def _skip_reason(entry: DatasetEntry, raw: RawEpisode, policy: SkipPolicy) -> str | None:
    index = raw.metadata.get("episode_index")
    if entry.keep_episodes is not None and not (isinstance(index, int) and entry.keeps_episode(index)):
        return EXCLUDED
    if len(raw) <= entry.drop_first_steps:
        return "zero_length"
    if policy.success_only and entry.success_key is not None and not _successful(entry, raw):
        return "not_successful"
    if not instructions(entry, raw):
        return "no_instruction"
    return None


def _keep_key(entry: DatasetEntry, raw: RawEpisode) -> str:
    return "--".join(_texts(_lookup(entry, raw, key))[0] for key in entry.keep_ranges_keys)


def _pieces(entry: DatasetEntry, raw: RawEpisode, policy: SkipPolicy, counter: SkipCounter) -> list[RawEpisode]:
    """The parts of an episode to standardize: the keep ranges it has, or the whole episode."""
    if policy.keep_ranges is None or not entry.keep_ranges_keys:
        return [raw]
    key = _keep_key(entry, raw)
    ranges = sorted(policy.keep_ranges.get(key) or [])
    if not ranges:
        counter.skip("outside_keep_ranges", raw.source, len(raw))
        return []
    if not disjoint_ranges(ranges):
        raise ValueError(f"keep ranges for {key!r}: expected disjoint [start, stop) ranges, got {ranges}")
    if policy.keep_after_windows:  # the reference: windows and chunks on the whole episode, frames filtered after
        keep = np.zeros(len(raw), dtype=bool)
        for a, b in ranges:
            keep[a:b] = True
        if not keep.any():
            counter.skip("outside_keep_ranges", raw.source, len(raw))
            return []
        if (~keep).sum():
            counter.skip("outside_keep_ranges", raw.source, int((~keep).sum()), whole_episode=False)
        raw.metadata["keep_steps"] = keep
        return [raw]
    pieces = [slice_raw(raw, a, min(b, len(raw))) for a, b in ranges if a < len(raw)]
    dropped = len(raw) - sum(len(p) for p in pieces)
    if dropped:
        counter.skip("outside_keep_ranges", raw.source, dropped, whole_episode=False)
    return pieces


def _keep_steps(raw: RawEpisode) -> dict[str, np.ndarray]:
    return {"keep_steps": raw.metadata["keep_steps"]} if "keep_steps" in raw.metadata else {}


def keep_mask(ep: Episode) -> np.ndarray:
    """bool [T]: the steps that become samples (all of them unless the keep ranges mark some, reference DROID)."""
    keep = ep.metadata.get("keep_steps")
    return np.ones(len(ep), dtype=bool) if keep is None else np.asarray(keep, dtype=bool)


def kept_steps(ep: Episode) -> int:
    return int(keep_mask(ep).sum())


def standardize_counted(
    entry: DatasetEntry, raw: RawEpisode, policy: SkipPolicy, counter: SkipCounter, *, with_images: bool = True
) -> Iterator[Episode]:
    """The Episodes of one raw episode, counting what is skipped and why."""
    counter.seen(len(raw))
    reason = _skip_reason(entry, raw, policy)
    if reason is not None:
        counter.skip(reason, raw.source, len(raw))
        return
    if entry.drop_first_steps:  # standardize_episode drops them (bridge: the first step has no motion)
        counter.skip("first_steps_dropped", raw.source, entry.drop_first_steps, whole_episode=False)
    for piece in _pieces(entry, raw, policy, counter):
        try:
            episode = standardize_episode(entry, piece, with_images=with_images)
        except EpisodeError as exc:
            if not policy.skip_invalid:
                raise
            counter.skip("invalid", piece.source, len(piece) - entry.drop_first_steps)
            logger.warning("skipped: %s", exc)
            continue
        counter.kept(kept_steps(episode))
        yield episode


def iter_episodes(
    source_dir: str | Path,
    entry_name: str | DatasetEntry,
    *,
    split: str = "train",
    skip_policy: SkipPolicy | None = None,
    counter: SkipCounter | None = None,
    worker: tuple[int, int] = (0, 1),
    with_images: bool = True,
) -> Iterator[Episode]:
    """Canonical Episodes of one split of an RLDS or LeRobot source, standardized by an entry (or its name).

    Skips (zero length, no instruction, failed success filter, outside keep ranges, and invalid
    episodes when the policy allows) are counted in `counter`; after the last episode a skip
    fraction above `skip_policy.max_skip_fraction` raises SkipLimitError.
    """
    entry = get_entry(entry_name) if isinstance(entry_name, str) else entry_name
    policy = skip_policy or SkipPolicy()
    counter = counter if counter is not None else SkipCounter()
    for raw in iter_raw(source_dir, entry.format, split, worker=worker, with_images=with_images):
        yield from standardize_counted(entry, raw, policy, counter, with_images=with_images)
    counter.check(policy.max_skip_fraction, f"{source_dir} ({entry.name}, split {split})")
