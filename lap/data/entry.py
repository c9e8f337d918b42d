"""The standardization entry: what one dataset's layout is, as a validated, frozen record.

An entry tells the reader (lap/data/readers/standardize.py) where a dataset keeps the absolute end-effector
pose (or its joint positions and a kinematic model to compute the pose from), the gripper, the
cameras and the instruction, and how to read each. The built-in entries (lap/data/entries.yaml) and
the ones users declare in params.yaml (`data.entries`, or inline as a mixture source's `entry`) are
instances of these models; docs/your-data.md walks through writing one.

Keys of RLDS entries are step features relative to `steps` ("observation/state"); keys of LeRobot
entries are feature names ("observation.state"). A column range is [start, stop) of a step feature
flattened to [T, width]; a single column is an index (negative: from the end).

This module imports nothing from lap, so lap/config.py can validate params.yaml entries with it.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

FROM_META = "meta/lap.json"
"""Sentinel: the value comes from the dataset's side file (the simulator writes meta/lap.json)."""

Matrix3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
Columns = tuple[int, int]
FLIP_X: Matrix3 = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))
"""180 degrees about x: the default end-effector alignment A."""

Rotation = Literal["euler", "quat", "axis_angle", "rot6d", "rot6d_rows", "matrix_rowmajor", "matrix_colmajor"]
ROTATION_WIDTHS: dict[str, tuple[int, ...]] = {
    "euler": (3,), "quat": (4,), "axis_angle": (3,), "rot6d": (6,), "rot6d_rows": (6,),
    "matrix_rowmajor": (9, 16), "matrix_colmajor": (9, 16),
}  # fmt: skip
EULER_ORDERS = tuple(
    o for a in "xyz" for b in "xyz" for c in "xyz" if a != b and b != c for o in (a + b + c, (a + b + c).upper())
)
"""scipy's convention: lowercase extrinsic, uppercase intrinsic (12 sequences each)."""
MODEL_SUFFIXES = (".xml", ".mjcf", ".urdf")
_AXIS = {"x": 0, "y": 1, "z": 2}
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]*$"


def parse_axes(value: Any) -> Any:
    """Three signed axis names ("-y", "x", "z": row i of the matrix is that signed unit vector, so
    [-y, x, z] maps x' = -y, y' = x, z' = z) to a 3x3 matrix; anything else is returned unchanged."""
    if not (isinstance(value, list | tuple) and len(value) == 3 and all(isinstance(v, str) for v in value)):
        return value
    rows = []
    for name in value:
        match = re.fullmatch(r"\s*([+-]?)\s*([xyz])\s*", name.lower())
        if match is None:
            raise ValueError(f"axis {name!r}: expected x, y or z with an optional sign, e.g. [-y, x, z]")
        row = [0.0, 0.0, 0.0]
        row[_AXIS[match.group(2)]] = -1.0 if match.group(1) == "-" else 1.0
        rows.append(tuple(row))
    return tuple(rows)


def axes_names(matrix: Matrix3) -> list[str] | None:
    """The signed axis names of a signed permutation matrix (the inverse of parse_axes); None otherwise."""
    names = []
    for row in matrix:
        nonzero = [i for i, v in enumerate(row) if v != 0]
        if len(nonzero) != 1 or abs(row[nonzero[0]]) != 1:
            return None
        names.append(("-" if row[nonzero[0]] < 0 else "") + "xyz"[nonzero[0]])
    return names


def _check_rotation(matrix: Matrix3, what: str, *, signed_permutation: bool) -> Matrix3:
    M = np.asarray(matrix, dtype=np.float64)
    if not np.allclose(M @ M.T, np.eye(3), atol=1e-6) or np.linalg.det(M) < 0:
        raise ValueError(f"{what}: expected a proper rotation (orthonormal, determinant +1), got {M.tolist()}")
    if signed_permutation and axes_names(matrix) is None:
        raise ValueError(f"{what}: expected a signed permutation (one +-1 per row and column), got {M.tolist()}")
    return matrix


class Spec(BaseModel):
    """Base of the entry records: frozen, unknown keys rejected."""

    model_config = ConfigDict(frozen=True, extra="forbid")


def _columns_ok(columns: Columns, what: str) -> Columns:
    if not 0 <= columns[0] < columns[1]:
        raise ValueError(f"{what}: expected [start, stop) with 0 <= start < stop, got {list(columns)}")
    return columns


class PoseSpec(Spec):
    """Where an absolute end-effector pose is: position and rotation columns of step features."""

    key: str = Field(min_length=1)
    """Step feature holding the position."""
    pos: Columns = (0, 3)
    """[start, stop) columns of the position: 3 wide."""
    rotation: Rotation = "euler"
    """How the rotation is stored: euler (angles in `euler_order`), quat (`quat_layout`), axis_angle (rotation
    vector), rot6d (the first two columns of R: r11 r21 r31 r12 r22 r32, lap's state), rot6d_rows (the first two
    rows, pytorch3d's), matrix_rowmajor / matrix_colmajor (a flattened 3x3 or 4x4 matrix)."""
    rot_key: str | None = None
    """Step feature holding the rotation. None: `key`."""
    rot: Columns = (3, 6)
    """[start, stop) columns of the rotation. When not given: right after the position (same key), or from 0 (own
    rot_key), as wide as the rotation format needs (a matrix: 9)."""
    euler_order: str = "xyz"
    """Euler sequence, scipy's convention: lowercase extrinsic (xyz: R = Rz Ry Rx), uppercase intrinsic."""
    quat_layout: Literal["xyzw", "wxyz"] = "xyzw"
    """Component order of a quaternion (xyzw: scipy, LeRobot, ROS; wxyz: MuJoCo, Eigen's constructor)."""
    pos_unit: Literal["m", "cm", "mm"] = "m"
    """Unit of the stored position."""
    angle_unit: Literal["rad", "deg"] = "rad"
    """Unit of stored Euler angles or rotation vectors."""
    delta: Literal["base", "ee"] | None = None
    """Commanded poses only: the stored pose (dp, dR) is relative to the measured pose (p_t, R_t) of its step, in the
    base frame (p = p_t + dp, R = dR R_t) or in the end-effector frame (p = p_t + R_t dp, R = R_t dR), both before
    base_axes. None: absolute."""

    @model_validator(mode="before")
    @classmethod
    def _default_rot(cls, values: Any) -> Any:
        if not isinstance(values, dict) or "rot" in values:
            return values
        width = ROTATION_WIDTHS.get(values.get("rotation", "euler"), (3,))[0]
        start = 0 if values.get("rot_key") else tuple(values.get("pos", (0, 3)))[1]
        return {**values, "rot": (start, start + width)}

    @model_validator(mode="after")
    def _widths(self) -> PoseSpec:
        _columns_ok(self.pos, "pos")
        _columns_ok(self.rot, "rot")
        if self.pos[1] - self.pos[0] != 3:
            raise ValueError(f"pos: expected 3 columns (x, y, z), got {list(self.pos)}")
        width, allowed = self.rot[1] - self.rot[0], ROTATION_WIDTHS[self.rotation]
        if width not in allowed:
            raise ValueError(
                f"rot: {self.rotation} needs {' or '.join(map(str, allowed))} columns, got {list(self.rot)} ({width})"
            )
        if self.euler_order not in EULER_ORDERS:
            raise ValueError(f"euler_order: expected one of {', '.join(EULER_ORDERS)}, got {self.euler_order!r}")
        if self.angle_unit == "deg" and self.rotation not in ("euler", "axis_angle"):
            raise ValueError(f"angle_unit: deg applies to euler and axis_angle rotations, not {self.rotation}")
        return self


class GripperSpec(Spec):
    """A gripper signal: one column of a step feature and its transform to 1 = open, 0 = closed.

    g = clip(scale * raw + offset, 0, 1), or g = (raw - closed) / (open - closed) clipped when `open` and
    `closed` are given, or rel2abs of relative commands; then binarized at `threshold` when set.
    """

    key: str = Field(min_length=1)
    """Step feature holding the gripper."""
    index: int | None = None
    """Column of the feature; None for a feature with one value per step."""
    scale: float = 1.0
    """g = scale * raw + offset (e.g. scale -1, offset 1 when raw 1 means closed)."""
    offset: float = 0.0
    closed: float | None = None
    """Raw value of the closed gripper; with `open`, an alternative to scale and offset."""
    open: float | None = None
    """Raw value of the open gripper (either end may be the larger one)."""
    relative: bool = False
    """Relative commands (+1 close, -1 open, 0 hold), turned absolute (rel2abs)."""
    threshold: float | None = Field(None, ge=0, le=1)
    """Binarize: 1 where the transformed value is above this."""

    @model_validator(mode="after")
    def _one_transform(self) -> GripperSpec:
        if (self.open is None) != (self.closed is None):
            raise ValueError("give both `open` and `closed` (the raw values of the open and the closed gripper)")
        if self.open is not None:
            if self.open == self.closed:
                raise ValueError(f"open and closed must differ, both are {self.open}")
            if (self.scale, self.offset) != (1.0, 0.0) or self.relative:
                raise ValueError("open/closed replace scale/offset and cannot be combined with them or with relative")
        if self.relative and (self.scale, self.offset) != (1.0, 0.0):
            raise ValueError("relative commands take no scale or offset")
        return self

    @property
    def transform(self) -> tuple[float, float]:
        """(scale, offset) of g = scale * raw + offset."""
        if self.open is None:
            return self.scale, self.offset
        scale = 1.0 / (self.open - self.closed)
        return scale, 0.0 - self.closed * scale


class KinematicsSpec(Spec):
    """End-effector poses computed from joint positions by forward kinematics (lap/data/readers/kinematics.py)."""

    model: str = Field(min_length=1)
    """MJCF (.xml, .mjcf) or URDF (.urdf) file of the arm (and gripper, when the end effector is on it); relative
    paths are taken from the working directory, like source paths. Meshes are not needed."""
    keys: tuple[str, ...] = Field(min_length=1)
    """Step feature(s) holding the joint positions, concatenated column-wise in this order."""
    columns: Columns | None = None
    """[start, stop) columns of that concatenation that are the model's joints. None: every column."""
    joints: tuple[str, ...] | None = None
    """Model joint names in column order. None: the hinge/slide joints from the base to the end effector, in
    model order. Every joint between base and end effector must be listed."""
    unit: Literal["rad", "deg"] = "rad"
    """Unit of the stored hinge angles (slide joints are metres)."""
    sign: tuple[float, ...] | None = None
    """Per joint +1 or -1: the model angle is sign * stored (after the unit), plus offset."""
    offset: tuple[float, ...] | None = None
    """Per joint, added after the sign (rad or m): the stored zero where the model's is not."""
    ee_site: str | None = None
    """Site of the end effector (e.g. robosuite's gripper0_right_grip_site); or ee_body."""
    ee_body: str | None = None
    """Body of the end effector (its frame); or ee_site. URDF links are bodies."""
    base_body: str | None = None
    """Body whose frame is the robot base frame. None: the parent of the first moving body towards the end
    effector (the simulator's definition)."""
    tcp_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Tool point in the end-effector frame, metres (e.g. the fingertip centre in front of a URDF flange)."""

    @field_validator("keys", mode="before")
    @classmethod
    def _one_key(cls, keys: Any) -> Any:
        return (keys,) if isinstance(keys, str) else keys

    @model_validator(mode="after")
    def _consistent(self) -> KinematicsSpec:
        if (self.ee_site is None) == (self.ee_body is None):
            raise ValueError("give exactly one of ee_site and ee_body")
        if Path(self.model).suffix.lower() not in MODEL_SUFFIXES:
            raise ValueError(f"model: expected an MJCF (.xml, .mjcf) or URDF (.urdf) file, got {self.model}")
        if self.columns is not None:
            _columns_ok(self.columns, "columns")
        counts = {
            name: len(v)
            for name, v in (("joints", self.joints), ("sign", self.sign), ("offset", self.offset))
            if v is not None
        }
        if self.columns is not None:
            counts["columns"] = self.columns[1] - self.columns[0]
        if len(set(counts.values())) > 1:
            raise ValueError(f"joint counts disagree: {counts}")
        if self.sign is not None and any(s not in (1.0, -1.0) for s in self.sign):
            raise ValueError(f"sign: expected +1 or -1 per joint, got {list(self.sign)}")
        return self


class ActionFormat(Spec):
    """One native action convention of a dataset that records several (DatasetEntry.action_conventions)."""

    target_pose: PoseSpec | None = None
    """The commanded pose in this convention (DatasetEntry.target_pose)."""
    gripper: GripperSpec
    """The gripper in this convention (DatasetEntry.gripper)."""


class DatasetEntry(Spec):
    """How one dataset stores what the canonical Episode needs (built-in sources and caveats: docs/data.md)."""

    name: str = Field(pattern=NAME_PATTERN)
    """Entry name: what sources refer to and the Episode's `dataset`."""
    format: Literal["rlds", "lerobot"]
    """Reader: an RLDS builder directory or a LeRobot dataset (v2.0, v2.1, v3.0)."""
    embodiment: str = Field(min_length=1)
    """Robot name (the held-out split is eval/<embodiment>); or meta/lap.json (the side file's)."""
    fps: float | None = Field(None, gt=0)
    """Control frequency. None: the dataset's own (LeRobot info.json; RLDS stores none)."""
    primary_image: tuple[str, ...] = Field(min_length=1)
    """External camera(s); with several, one is picked per episode by a hash of its id."""
    wrist_image: str | None = None
    """Wrist camera, if any."""
    other_images: tuple[str, ...] = ()
    """Cameras the dataset has that are not used, declared so that every camera is accounted for."""
    rotate_wrist_180: bool = False
    """Turn the wrist image upright (the reference's rotation_applied)."""
    pose: PoseSpec | None = None
    """The measured absolute end-effector pose; or kinematics."""
    kinematics: KinematicsSpec | None = None
    """Joint positions and a model to compute the pose from; or pose."""
    target_pose: PoseSpec | None = None
    """Commanded absolute end-effector pose per step (the flow-matching chunks are built from it when set)."""
    base_axes: Matrix3 | None = None
    """Axis fix C of the base frame, a proper signed permutation (p' = C p, R' = C R C^T), as a matrix or as
    three signed axis names ([-y, x, z]: x' = -y, y' = x, z' = z). None: the dataset's axes are +x forward, +y
    left, +z up already."""
    alignment: Matrix3 | Literal["meta/lap.json"] = FLIP_X
    """A: the rotation aligning the gripper frame with the text axes (a matrix or signed axis names), or
    meta/lap.json. Default: 180 degrees about x (gripper x forward, z down)."""
    gripper: GripperSpec
    """Commanded gripper where the dataset has a command, else the measured one."""
    gripper_state: GripperSpec | None = None
    """Measured gripper opening, for the state vector."""
    instruction_keys: tuple[str, ...] = Field(min_length=1)
    """Where the instruction is (LeRobot: task); the first non-empty wins, all distinct ones are kept."""
    fallback_instruction: str | None = None
    """Used when an episode has no language (the reference's generic phrase)."""
    joints_key: str | None = None
    """Step feature with the joint positions, carried into the Episode."""
    drop_first_steps: int = Field(0, ge=0)
    """Steps dropped at the start of every episode (bridge: the first carries no motion)."""
    success_key: str | None = None
    """Episodes are kept only when this value is true (or contains success_match)."""
    success_match: str | None = None
    keep_ranges_keys: tuple[str, ...] = ()
    """Metadata keys joined by "--": the key into a keep-ranges file (DROID's filter; SourceConfig.keep_ranges)."""
    keep_episodes: tuple[Columns, ...] | None = None
    """LeRobot episode_index ranges [start, stop) to keep; the others are counted as `excluded`, not as skips.
    None: every episode."""
    arm: str | None = None
    """The arm this entry reads in a multi-arm dataset: the prefix of its columns' feature names (left, right).
    A LeRobot feature whose names belong to two arms is refused unless this is set."""
    action_convention_key: str | None = None
    """Per-episode metadata naming the convention an episode's actions are recorded in (a LeRobot meta/episodes/
    column: the simulator's lap/action_convention); that convention's action_conventions entry replaces target_pose
    and gripper for the episode. A missing or undeclared name is an error; an episode with no per-episode lap/*
    columns at all (recorded before they existed) reads target_pose and gripper. None: target_pose and gripper."""
    action_conventions: dict[str, ActionFormat] = {}
    """Convention name -> its action format, for action_convention_key."""

    @field_validator("base_axes", "alignment", mode="before")
    @classmethod
    def _axes(cls, value: Any) -> Any:
        return parse_axes(value)

    @field_validator("primary_image", "instruction_keys", "other_images", mode="before")
    @classmethod
    def _listed(cls, value: Any) -> Any:
        return (value,) if isinstance(value, str) else value

    @model_validator(mode="after")
    def _consistent(self) -> DatasetEntry:
        if (self.pose is None) == (self.kinematics is None):
            raise ValueError(f"{self.name}: give exactly one of pose (a stored end-effector pose) and kinematics")
        if self.pose is not None and self.pose.delta is not None:
            raise ValueError(f"{self.name}: pose.delta: the measured pose is absolute (delta is for target_pose)")
        if (self.action_convention_key is None) != (not self.action_conventions):
            raise ValueError(f"{self.name}: give action_convention_key and action_conventions together")
        if self.drop_first_steps and self.keep_ranges_keys:
            raise ValueError(f"{self.name}: drop_first_steps and keep_ranges_keys cannot be combined")
        if self.success_match is not None and self.success_key is None:
            raise ValueError(f"{self.name}: success_match needs success_key")
        if self.base_axes is not None:
            _check_rotation(self.base_axes, f"{self.name}: base_axes", signed_permutation=True)
        if self.alignment != FROM_META:
            _check_rotation(self.alignment, f"{self.name}: alignment", signed_permutation=False)
        if self.keep_episodes is not None:
            if self.format != "lerobot":
                raise ValueError(f"{self.name}: keep_episodes selects LeRobot episode indices (RLDS: keep ranges)")
            ranges = sorted(_columns_ok(r, f"{self.name}: keep_episodes") for r in self.keep_episodes)
            if any(b0 > a1 for (_, b0), (a1, _) in zip(ranges, ranges[1:], strict=False)):
                raise ValueError(f"{self.name}: keep_episodes ranges overlap: {[list(r) for r in ranges]}")
        cameras = [*self.primary_image, *([self.wrist_image] if self.wrist_image else []), *self.other_images]
        if len(set(cameras)) != len(cameras):
            raise ValueError(f"{self.name}: a camera is listed twice: {cameras}")
        return self

    def keeps_episode(self, index: int) -> bool:
        """Whether keep_episodes keeps the LeRobot episode with this episode_index."""
        return self.keep_episodes is None or any(a <= index < b for a, b in self.keep_episodes)
