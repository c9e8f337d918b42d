"""The rules of `lap inspect --suggest` (lap/data/readers/suggest.py): each guess at an entry field from a dataset's
feature names, shapes and sampled values, with the evidence it rests on, and what cannot be decided.
"""

from __future__ import annotations

import dataclasses
import itertools
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from lap.data.entry import axes_names
from lap.data.readers.standardize import arm_of

_WRIST = re.compile(r"wrist|hand|gripper|eye_in_hand|eef|ego", re.IGNORECASE)
_GRIPPER = re.compile(r"grip|finger|claw", re.IGNORECASE)
JOINT_NAME = re.compile(r"joint|shoulder|elbow|wrist|waist|forearm|pan|lift|flex|roll|\.pos$", re.IGNORECASE)
_EE_NAME = re.compile(r"grip|tcp|end_?effector|ee\b|ee_|eef|tool|attachment|flange", re.IGNORECASE)
_POSITION = re.compile(r"pos|xyz|translation|cartesian", re.IGNORECASE)


@dataclasses.dataclass
class Feature:
    """A numeric step feature: its sampled rows and the first row of each sampled episode."""

    key: str
    names: list[str] | None
    values: np.ndarray  # float64 [N, width]
    firsts: np.ndarray  # float64 [E, width]

    @property
    def width(self) -> int:
        return self.values.shape[1]

    @property
    def is_action(self) -> bool:
        return "action" in self.key.lower()

    def name(self, column: int) -> str:
        return self.names[column] if self.names and column < len(self.names) else f"{self.key}[{column}]"


@dataclasses.dataclass
class Layout:
    """What the dataset directory holds, as far as the proposal needs."""

    path: Path
    format: str
    fps: float | None
    robot_type: str | None
    summary: str
    cameras: list[str]
    texts: list[str]
    features: dict[str, Feature]
    raws: list[Any]  # the sampled RawEpisodes (no images)


@dataclasses.dataclass
class Proposal:
    """The entry's fields, each with its evidence; what cannot be decided; the check's findings."""

    fields: dict[str, Any] = dataclasses.field(default_factory=dict)
    why: dict[str, str] = dataclasses.field(default_factory=dict)
    decide: list[str] = dataclasses.field(default_factory=list)
    checks: list[str] = dataclasses.field(default_factory=list)

    def set(self, field: str, value: Any, why: str) -> None:
        self.fields[field], self.why[field] = value, why


# -- guesses ----------------------------------------------------------------------------------------------


def _unit_rows(x: np.ndarray, tol: float = 2e-3) -> bool:
    return bool(np.all(np.abs(np.linalg.norm(x, axis=1) - 1.0) < tol))


def _rotation_blocks(f: Feature) -> Iterator[tuple[str, tuple[int, int], str]]:
    """(rotation, columns, evidence) of every stored rotation found in a feature, largest first."""
    v = f.values
    for lo in range(f.width - 8):
        M = v[:, lo : lo + 9].reshape(-1, 3, 3)
        if np.allclose(M @ M.transpose(0, 2, 1), np.eye(3), atol=2e-3) and np.all(np.linalg.det(M) > 0):
            yield "matrix_rowmajor", (lo, lo + 9), "9 columns that are an orthonormal matrix in every sampled step"
    for lo in range(f.width - 5):
        a, b = v[:, lo : lo + 3], v[:, lo + 3 : lo + 6]
        if _unit_rows(a) and _unit_rows(b) and np.all(np.abs(np.sum(a * b, axis=1)) < 2e-3):
            yield "rot6d", (lo, lo + 6), "6 columns: two orthogonal unit 3-vectors in every sampled step"
    for lo in range(f.width - 3):
        q = v[:, lo : lo + 4]
        if _unit_rows(q) and np.ptp(q, axis=0).max() > 1e-6:
            yield "quat", (lo, lo + 4), f"columns {lo}-{lo + 3} have unit norm in every sampled step ({len(v)})"


def _quat_layout(f: Feature, lo: int) -> tuple[str, str | None]:
    """(layout, evidence); evidence None when the names do not tell."""
    names = [f.name(c).lower() for c in range(lo, lo + 4)]
    if f.names and names[0].endswith("w"):
        return "wxyz", f"names {names}"
    if f.names and names[3].endswith("w"):
        return "xyzw", f"names {names}"
    return "xyzw", None


def guess_pose(p: Proposal, layout: Layout, states: list[Feature]) -> bool:
    for f in states:
        found = next(_rotation_blocks(f), None)
        if found is None:
            continue
        rotation, (lo, hi), why = found
        if lo >= 3:
            spec: dict[str, Any] = {"key": f.key, "pos": [lo - 3, lo]}
            position = f.values[:, lo - 3 : lo]
            evidence = f"{why}; columns {lo - 3}-{lo - 1} before it: the position"
        else:  # the position in a feature of its own (observation.state.ee_pos beside .ee_quat)
            beside = [g for g in states if g.width == 3 and _POSITION.search(g.key) and len(g.values) == len(f.values)]
            if not beside:
                continue
            spec = {"key": beside[0].key, "pos": [0, 3], "rot_key": f.key}
            position = beside[0].values
            evidence = f"{f.key}: {why}; {beside[0].key}: the position (3 columns, its name)"
        spec |= {"rotation": rotation, "rot": [lo, hi]}
        spread = float(np.abs(position).max())
        evidence += f" (|x| <= {spread:.3g})"
        if rotation == "quat":
            spec["quat_layout"], named = _quat_layout(f, lo)
            if named is None:
                p.decide.append(
                    f"pose.quat_layout: {f.key} columns {lo}-{hi - 1} are a quaternion; its names do not "
                    "say whether w comes first (wxyz) or last (xyzw, assumed)"
                )
            else:
                evidence += f"; {spec['quat_layout']} from the {named}"
        elif rotation in ("rot6d", "matrix_rowmajor"):
            other = "rot6d_rows" if rotation == "rot6d" else "matrix_colmajor"
            p.decide.append(
                f"pose.rotation: {rotation} or {other}: both read as valid rotations; only the dataset's "
                "documentation tells"
            )
        if spread > 5:
            spec["pos_unit"] = "mm" if spread > 50 else "cm"
            evidence += f"; positions up to {spread:.0f}: {spec['pos_unit']}, CHECK"
        p.set("pose", spec, evidence)
        return True
    return False


def _two_valued(x: np.ndarray) -> tuple[float, float] | None:
    """(low, high) when the column sits near two values most of the time."""
    lo, hi = np.quantile(x, 0.02), np.quantile(x, 0.98)
    span = hi - lo
    if span <= 1e-9:
        return None
    near_lo, near_hi = np.abs(x - lo) < 0.15 * span, np.abs(x - hi) < 0.15 * span
    if (near_lo | near_hi).mean() >= 0.7 and min(near_lo.mean(), near_hi.mean()) >= 0.05:
        return float(x.min()), float(x.max())
    return None


def _gripper_column(f: Feature, skip: set[int], arm: str | None) -> tuple[int, str] | None:
    columns = [c for c in range(f.width) if c not in skip and (arm is None or arm_of(f.name(c)) in (arm, None))]
    named = [c for c in columns if f.names and _GRIPPER.search(f.name(c))]
    for c in named + [c for c in columns if c not in named]:
        if c in named:
            return c, f"named {f.name(c)!r}"
        if _two_valued(f.values[:, c]) is not None:
            return c, f"{f.name(c)} sits at two values in {100 * _near_ends(f.values[:, c]):.0f}% of the steps"
    return None


def _near_ends(x: np.ndarray) -> float:
    lo, hi = np.quantile(x, 0.02), np.quantile(x, 0.98)
    span = max(hi - lo, 1e-12)
    return float(((np.abs(x - lo) < 0.15 * span) | (np.abs(x - hi) < 0.15 * span)).mean())


def _gripper_spec(f: Feature, column: int, why: str) -> tuple[dict[str, Any], str]:
    x = f.values[:, column]
    lo, hi = float(x.min()), float(x.max())
    starts = f.firsts[:, column]
    at_hi = int(np.sum(np.abs(starts - hi) <= np.abs(starts - lo)))
    open_value, closed_value = (hi, lo) if at_hi * 2 >= len(starts) else (lo, hi)
    spec: dict[str, Any] = {"key": f.key, "index": column, "closed": _round(closed_value), "open": _round(open_value)}
    why += (
        f"; range [{lo:.4g}, {hi:.4g}]; open = {open_value:.4g}, the value {max(at_hi, len(starts) - at_hi)} of "
        f"{len(starts)} sampled episodes start nearer to (grippers start open: CHECK)"
    )
    if len(np.unique(x)) <= 3:
        spec["threshold"] = 0.5
        why += "; it takes <= 3 values: binarized"
    return spec, why


def _round(x: float) -> float:
    return float(f"{x:.6g}")


def guess_grippers(p: Proposal, layout: Layout, arm: str | None, pose_columns: dict[str, set[int]]) -> None:
    commanded = measured = None
    for f in layout.features.values():
        found = _gripper_column(f, pose_columns.get(f.key, set()), arm)
        if found is None:
            continue
        if f.is_action and commanded is None:
            commanded = _gripper_spec(f, *found)
        elif not f.is_action and measured is None:
            measured = _gripper_spec(f, *found)
    if commanded is None and measured is None:
        p.decide.append("gripper: no column named gripper and none sits at two values; point gripper.key/index at it")
        p.set("gripper", {"key": "CHANGE_ME", "index": 0}, "not found")
        return
    first = commanded or measured
    p.set("gripper", first[0], ("commanded (action): " if commanded else "measured (no gripper command): ") + first[1])
    if commanded is not None and measured is not None:
        p.set("gripper_state", measured[0], "measured: " + measured[1])


def _strip(name: str) -> str:
    name = re.sub(r"\.pos$|_joint$|^joint_?", "", name.strip().lower())
    return re.sub(r"^(left|right)[_.\-]", "", name)


def guess_kinematics(p: Proposal, layout: Layout, f: Feature, arm: str | None, model: Path | None) -> set[int]:
    """Propose forward kinematics over the joint columns of f; returns those columns."""
    gripper = _gripper_column(f, set(), arm)
    columns = [c for c in range(f.width) if (gripper is None or c != gripper[0])]
    if arm is not None:
        columns = [c for c in columns if arm_of(f.name(c)) == arm]
    spec: dict[str, Any] = {"model": str(model) if model else "PATH/TO/YOUR_ARM.urdf", "keys": [f.key]}
    why = [f"{f.key}: no stored pose (no unit quaternion, rot6d or matrix); joint-like columns {columns}"]
    if model is None:
        p.decide.append(
            "kinematics.model: the dataset stores joint positions only: give the arm's URDF or MJCF "
            "(rerun with --model FILE for the end effector, joint names and a check)"
        )
        spec["ee_body"] = "YOUR_END_EFFECTOR_LINK"
    else:
        columns = _with_model(spec, why, f, columns, model, p)
    if columns:
        spec["columns"] = [columns[0], columns[-1] + 1]
        if columns != list(range(columns[0], columns[-1] + 1)):
            p.decide.append(f"kinematics.columns: the joint columns {columns} are not contiguous; reorder via joints")
    q = f.values[:, columns] if columns else f.values
    if np.abs(q).max() > 2 * np.pi + 0.5:
        spec["unit"] = "deg"
        why.append(f"values up to {np.abs(q).max():.1f}: degrees")
    else:
        why.append(f"values within +-{np.abs(q).max():.2f}: radians (CHECK)")
    p.set("kinematics", spec, "; ".join(why))
    return set(columns)


def _with_model(
    spec: dict[str, Any], why: list[str], f: Feature, columns: list[int], model: Path, p: Proposal
) -> list[int]:
    from lap.data.entry import KinematicsSpec
    from lap.data.readers.kinematics import build_chain, load_model

    m = load_model(model)
    sites = [m.site(i).name for i in range(m.nsite)]
    bodies = [m.body(i).name for i in range(m.nbody)]
    named_sites = [s for s in sites if _EE_NAME.search(s)]
    named_bodies = [b for b in bodies if _EE_NAME.search(b)]
    if named_sites:
        spec["ee_site"], rule = named_sites[0], f"site {named_sites[0]!r} (its name)"
    elif named_bodies:
        spec["ee_body"], rule = named_bodies[-1], f"body {named_bodies[-1]!r} (its name)"
    else:
        depth = [len(_ancestry(m, b)) for b in range(m.nbody)]
        spec["ee_body"], rule = bodies[int(np.argmax(depth))], f"body {bodies[int(np.argmax(depth))]!r} (the deepest)"
    ee = {k: spec[k] for k in ("ee_site", "ee_body") if k in spec}
    chain = build_chain(m, KinematicsSpec(model=str(model), keys=(f.key,), **ee))
    joints = [j.name for j in chain.joints]
    why.append(f"end effector: {rule}; chain {chain.base} -> {chain.ee} has {len(joints)} joints")
    p.decide.append(
        f"kinematics.{next(iter(ee))}: {next(iter(ee.values()))} is a guess; the point the gripper closes "
        "at is the end effector (tcp_offset moves it from a flange)"
    )
    if len(columns) != len(joints):
        p.decide.append(
            f"kinematics.columns: {len(columns)} joint-like columns {columns}, the model's chain has "
            f"{len(joints)} joints ({', '.join(joints)})"
        )
        columns = columns[: len(joints)]
    if f.names and [_strip(f.name(c)) for c in columns] != [_strip(j) for j in joints]:
        by_name = {_strip(j): j for j in joints}
        mapped = [by_name.get(_strip(f.name(c))) for c in columns]
        if None not in mapped and len(set(mapped)) == len(mapped):
            spec["joints"] = mapped
            why.append("joints matched by name")
    return columns


def _ancestry(m: Any, body: int) -> list[int]:
    out = [body]
    while out[-1] != 0:
        out.append(int(m.body_parentid[out[-1]]))
    return out


def guess_arm(p: Proposal, layout: Layout) -> str | None:
    for f in layout.features.values():
        arms = sorted({a for c in range(f.width) if (a := arm_of(f.name(c)))})
        if len(arms) >= 2:
            arm = "right" if "right" in arms else arms[0]
            other = arms[0] if arm != arms[0] else arms[1]
            why = f"{f.key} names the columns of {len(arms)} arms ({', '.join(arms)}); this entry reads {arm}"
            p.set("arm", arm, f"{why}, a second entry with arm: {other} reads the other")
            return arm
    return None


def guess_cameras(p: Proposal, layout: Layout, arm: str | None) -> None:
    wrist = [c for c in layout.cameras if _WRIST.search(c.rsplit(".", 1)[-1].rsplit("/", 1)[-1])]
    external = [c for c in layout.cameras if c not in wrist]
    if arm is not None and len(wrist) > 1:
        wrist = sorted(wrist, key=lambda c: arm not in c.lower())
    if not layout.cameras:
        p.decide.append("primary_image: the dataset has no image or video feature; LAP needs an external camera")
        p.set("primary_image", ["CHANGE_ME"], "no camera found")
        return
    primary = external[:1] or wrist[:1]
    if external:
        why = f"image features {layout.cameras}; {primary[0]} has no wrist/hand/gripper in its name"
    else:
        why = "every camera's name says wrist: using one as the external view (CHECK)"
    p.set("primary_image", primary, why)
    rest_wrist = [c for c in wrist if c not in primary]
    if rest_wrist:
        p.set("wrist_image", rest_wrist[0], "its name says wrist/hand/gripper" + (f" and {arm}" if arm else ""))
    others = [c for c in layout.cameras if c not in primary and c not in rest_wrist[:1]]
    if others:
        p.set("other_images", others, "not used")
        if len(external) > 1:
            p.decide.append(
                f"primary_image: {len(external)} external cameras {external}; list several in "
                "primary_image to pick one per episode"
            )


def guess_target(p: Proposal, layout: Layout) -> None:
    """An action whose first 3 columns stay near the measured position is an absolute target."""
    pose = p.fields.get("pose")
    if pose is None:
        return
    state = layout.features[pose["key"]].values[:, pose["pos"][0] : pose["pos"][1]]
    for f in layout.features.values():
        if not f.is_action or f.width < 6 or len(f.values) != len(state):
            continue
        gap = float(np.median(np.linalg.norm(f.values[:, :3] - state, axis=1)))
        if gap < 0.03 * max(float(np.ptp(state, axis=0).max()), 1e-3) + 0.005:
            p.checks.append(
                f"{f.key}[:, 0:3] stays within {100 * gap:.1f} cm of the measured position: an absolute target? "
                "then add target_pose (its rotation format too); the flow chunks follow it"
            )
        else:
            p.checks.append(
                f"{f.key} is not an absolute pose (median {100 * gap:.1f} cm from the measured position): "
                "no target_pose; the chunks are built from the measured poses"
            )
        return


def guess_alignment(p: Proposal, episodes: list[Any]) -> None:
    """A: the signed permutation closest to R0^T, R0 the mean start orientation (the simulator's rule)."""
    R0 = np.sum([ep.ee_rot[0] for ep in episodes], axis=0)
    U, _, Vt = np.linalg.svd(R0)
    R0 = U @ Vt
    perms = [M for M in _signed_permutations() if np.linalg.det(M) > 0]
    A = max(perms, key=lambda M: float(np.sum(M * R0.T)))
    angle = np.degrees(np.arccos(np.clip((np.trace(A.T @ R0.T) - 1) / 2, -1, 1)))
    p.set(
        "alignment",
        axes_names(tuple(map(tuple, A))),
        f"the start orientation of {len(episodes)} episodes is "
        f"{angle:.0f} deg from A^T: the end-effector-frame text then reads like the base frame's at the start "
        "(the simulator's rule; CHECK with lap inspect --entry)",
    )


def _signed_permutations() -> list[np.ndarray]:
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            M = np.zeros((3, 3))
            M[range(3), perm] = signs
            out.append(M)
    return out
