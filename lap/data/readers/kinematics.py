"""Forward kinematics from an MJCF or URDF file: end-effector poses of a joint-only dataset.

mujoco parses and compiles the model, after dropping every geom and asset (meshes, textures, ...) so
that a URDF whose meshes are not on disk still loads, and keeping bodies joined by fixed joints (URDF
links such as a tool flange stay addressable). The serial chain from the base body to the end
effector is then composed in numpy over a whole episode at once, with MuJoCo's joint conventions:

    body frame   = parent frame * (body_pos, body_quat)
    hinge joint  : turn by (q - qpos0) about its axis through its anchor (both in the body frame)
    slide joint  : move by (q - qpos0) along its axis
    end effector = ee body frame * (site pos, site quat) * (tcp_offset, I)

tests/unit/test_kinematics.py checks it against mujoco.mj_kinematics, and the simulator's recordings
come back from their joint positions (tests/integration/test_kinematics_sim.py). Legend: T steps, J joints.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import re
from pathlib import Path
from typing import Any

import numpy as np

from lap.data.entry import KinematicsSpec
from lap.language_action.geometry import axis_angle_to_matrix, matmul33, matvec33, quat_to_matrix

logger = logging.getLogger(__name__)


class KinematicsError(ValueError):
    """The model file cannot give the entry's chain; the message names the file, the element and what is expected."""


@dataclasses.dataclass(frozen=True)
class Joint:
    name: str
    kind: str  # "hinge" or "slide"
    anchor: np.ndarray  # float64 [3], body frame
    axis: np.ndarray  # float64 [3], unit, body frame
    qpos0: float  # the model's reference position (MuJoCo's `ref`)


@dataclasses.dataclass(frozen=True)
class Link:
    name: str
    pos: np.ndarray  # float64 [3], in the parent body's frame
    rot: np.ndarray  # float64 [3, 3]
    joints: tuple[Joint, ...]


@dataclasses.dataclass(frozen=True)
class Chain:
    """The serial chain from the base body to the end effector of one model file."""

    model: str
    base: str  # body whose frame is the robot base frame
    ee: str  # site or body of the end effector
    links: tuple[Link, ...]  # below the base, root to tip
    tip_pos: np.ndarray  # float64 [3]: end effector in the last link's frame (site, then tcp offset)
    tip_rot: np.ndarray  # float64 [3, 3]

    @property
    def joints(self) -> tuple[Joint, ...]:
        return tuple(j for link in self.links for j in link.joints)

    def forward(self, q_TJ: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """End-effector pose in the base frame: position [T, 3] (m) and rotation [T, 3, 3], for joint
        positions [T, J] in chain order (model units: rad, m)."""
        q_TJ = np.asarray(q_TJ, dtype=np.float64)
        if q_TJ.ndim != 2 or q_TJ.shape[1] != len(self.joints):
            raise ValueError(f"{self.model}: expected joint positions [T, {len(self.joints)}], got {list(q_TJ.shape)}")
        T = q_TJ.shape[0]
        p_T3, R_T33 = np.zeros((T, 3)), np.broadcast_to(np.eye(3), (T, 3, 3))
        column = 0
        for link in self.links:
            p_T3 = p_T3 + matvec33(R_T33, link.pos)
            R_T33 = matmul33(R_T33, link.rot)
            for joint in link.joints:
                delta_T = q_TJ[:, column] - joint.qpos0
                column += 1
                if joint.kind == "slide":
                    p_T3 = p_T3 + matvec33(R_T33, delta_T[:, None] * joint.axis)
                    continue
                Rj_T33 = axis_angle_to_matrix(delta_T[:, None] * joint.axis)
                # Turning about an axis through the anchor a: p += R (a - Rj a), R = R Rj.
                p_T3 = p_T3 + matvec33(R_T33, joint.anchor - matvec33(Rj_T33, joint.anchor))
                R_T33 = matmul33(R_T33, Rj_T33)
        return p_T3 + matvec33(R_T33, self.tip_pos), matmul33(R_T33, self.tip_rot)


# -- loading ------------------------------------------------------------------------------------------


def _import_mujoco() -> Any:
    try:
        import mujoco
    except ImportError:
        raise KinematicsError(
            "kinematics entries compute poses with mujoco, which is not installed: pip install 'lap[sim]'"
        ) from None
    return mujoco


def load_model(path: str | Path) -> Any:
    """The compiled kinematic skeleton of an MJCF or URDF file: bodies, joints and sites, no geometry."""
    mujoco = _import_mujoco()
    path = Path(path)
    if not path.is_file():
        raise KinematicsError(f"{path}: no such model file (kinematics.model; relative paths start at {Path.cwd()})")
    try:
        spec = mujoco.MjSpec.from_file(str(path))
        for kind in ("sensors", "pairs", "excludes", "skins", "geoms", "meshes", "hfields", "materials", "textures"):
            for element in list(getattr(spec, kind)):
                spec.delete(element)
        spec.compiler.fusestatic = False  # keep fixed-joint URDF links (flanges, tool frames) as bodies
        spec.compiler.boundmass, spec.compiler.boundinertia = 1e-3, 1e-6  # bodies left without geoms
        return spec.compile()
    except (ValueError, RuntimeError) as exc:  # mujoco's parser and compiler errors
        raise KinematicsError(f"{path}: mujoco cannot load it: {exc}") from None


def _name(model: Any, kind: str, index: int) -> str:
    mujoco = _import_mujoco()
    obj = {"body": mujoco.mjtObj.mjOBJ_BODY, "site": mujoco.mjtObj.mjOBJ_SITE}[kind]
    return mujoco.mj_id2name(model, obj, index) or f"<{kind} {index}>"


def _names(model: Any, kind: str, count: int) -> list[str]:
    return [_name(model, kind, i) for i in range(count)]


def _lookup(model: Any, kind: str, name: str, path: str) -> int:
    mujoco = _import_mujoco()
    obj = {"body": mujoco.mjtObj.mjOBJ_BODY, "site": mujoco.mjtObj.mjOBJ_SITE}[kind]
    index = mujoco.mj_name2id(model, obj, name)
    if index < 0:
        known = _names(model, kind, model.nbody if kind == "body" else model.nsite)
        plural = {"body": "bodies", "site": "sites"}[kind]
        raise KinematicsError(f"{path}: no {kind} {name!r}; {plural}: {', '.join(known) or 'none'}")
    return int(index)


def _ancestors(model: Any, body: int) -> list[int]:
    """body, its parent, ... up to the world body (0)."""
    out = [body]
    while out[-1] != 0:
        out.append(int(model.body_parentid[out[-1]]))
    return out


def _joints(model: Any, body: int, path: str) -> tuple[Joint, ...]:
    mujoco = _import_mujoco()
    kinds = {int(mujoco.mjtJoint.mjJNT_HINGE): "hinge", int(mujoco.mjtJoint.mjJNT_SLIDE): "slide"}
    out = []
    for j in range(model.body_jntadr[body], model.body_jntadr[body] + model.body_jntnum[body]):
        name = model.joint(j).name or f"<joint {j}>"
        kind = kinds.get(int(model.jnt_type[j]))
        if kind is None:
            raise KinematicsError(f"{path}: joint {name!r} is a free or ball joint; a chain has hinge and slide joints")
        qpos0 = float(model.qpos0[model.jnt_qposadr[j]])
        out.append(Joint(name=name, kind=kind, anchor=model.jnt_pos[j].copy(), axis=model.jnt_axis[j].copy(),
                         qpos0=qpos0))  # fmt: skip
    return tuple(out)


def build_chain(model: Any, spec: KinematicsSpec) -> Chain:
    """The chain the entry names: base body down to the end-effector site or body."""
    path = spec.model
    if spec.ee_site is not None:
        site = _lookup(model, "site", spec.ee_site, path)
        ee_body = int(model.site_bodyid[site])
        tip_pos, tip_rot = model.site_pos[site].copy(), quat_to_matrix(model.site_quat[site], "wxyz")
    else:
        ee_body = _lookup(model, "body", spec.ee_body, path)
        tip_pos, tip_rot = np.zeros(3), np.eye(3)
    path_up = _ancestors(model, ee_body)
    if spec.base_body is not None:
        base = _lookup(model, "body", spec.base_body, path)
        if base not in path_up:
            chain = " <- ".join(_name(model, "body", b) for b in path_up)
            raise KinematicsError(f"{path}: base body {spec.base_body!r} is not above the end effector ({chain})")
    else:
        moving = [b for b in path_up if model.body_jntnum[b] > 0]
        if not moving:
            ee = spec.ee_site or spec.ee_body
            raise KinematicsError(f"{path}: no joint between the world and the end effector {ee!r}")
        base = int(model.body_parentid[moving[-1]])
    below = path_up[: path_up.index(base)][::-1]
    links = tuple(
        Link(
            name=_name(model, "body", b),
            pos=model.body_pos[b].copy(),
            rot=quat_to_matrix(model.body_quat[b], "wxyz"),
            joints=_joints(model, b, path),
        )
        for b in below
    )
    tip_pos = tip_pos + tip_rot @ np.asarray(spec.tcp_offset, dtype=np.float64)
    chain = Chain(model=path, base=_name(model, "body", base), ee=spec.ee_site or spec.ee_body, links=links,
                  tip_pos=tip_pos, tip_rot=tip_rot)  # fmt: skip
    if not chain.joints:
        raise KinematicsError(f"{path}: no joint between base body {chain.base!r} and the end effector {chain.ee!r}")
    return chain


@functools.lru_cache(maxsize=32)
def _cached_chain(spec: KinematicsSpec, resolved: str, mtime_ns: int) -> Chain:
    return build_chain(load_model(resolved), spec)


def chain_for(spec: KinematicsSpec) -> Chain:
    """The entry's chain, loaded once per model file version and process."""
    path = Path(spec.model)
    if not path.is_file():
        raise KinematicsError(f"{path}: no such model file (kinematics.model; relative paths start at {Path.cwd()})")
    return _cached_chain(spec, str(path.resolve()), path.stat().st_mtime_ns)


def joint_order(spec: KinematicsSpec, chain: Chain) -> np.ndarray:
    """int [J]: for each chain joint, its column in the data (identity when the entry names no joints)."""
    names = [j.name for j in chain.joints]
    if spec.joints is None:
        return np.arange(len(names))
    missing, extra = [n for n in names if n not in spec.joints], [n for n in spec.joints if n not in names]
    if missing or extra or len(set(spec.joints)) != len(spec.joints):
        raise KinematicsError(
            f"{spec.model}: kinematics.joints must name each joint between {chain.base!r} and {chain.ee!r} once "
            f"({', '.join(names)}); missing {missing}, not in the chain {extra}"
        )
    return np.array([spec.joints.index(n) for n in names])


def model_positions(spec: KinematicsSpec, chain: Chain, stored_TJ: np.ndarray) -> np.ndarray:
    """[T, J] stored joint positions (data column order, the entry's units) -> model units, chain order."""
    q_TJ = np.asarray(stored_TJ, dtype=np.float64)
    if spec.unit == "deg":
        hinge = np.array([j.kind == "hinge" for j in chain.joints])[np.argsort(joint_order(spec, chain))]
        q_TJ = np.where(hinge, np.radians(q_TJ), q_TJ)
    if spec.sign is not None:
        q_TJ = q_TJ * np.asarray(spec.sign)
    if spec.offset is not None:
        q_TJ = q_TJ + np.asarray(spec.offset)
    return q_TJ[:, joint_order(spec, chain)]


# -- proposing the tool centre point (lap inspect --suggest) -------------------------------------------------

_FINGERTIP = re.compile(r"finger|tip|pad|jaw", re.IGNORECASE)
_TCP_SITE = re.compile(r"tcp|grip|pinch|center|centre|ee|eef|end_?effector", re.IGNORECASE)
_MIN_OFFSET_M = 1e-3
"""A site or fingertip centre closer than this to the end-effector body's origin moves nothing."""


@dataclasses.dataclass(frozen=True)
class TcpProposal:
    """Where the gripper closes, relative to an end-effector body: a site fixed to it (`ee_site`), else an offset
    in its frame (`tcp_offset`, m) to the centre of its fingertip bodies; `evidence` says which and why."""

    ee_site: str | None
    tcp_offset: tuple[float, float, float] | None
    evidence: str


def _descendants(model: Any, body: int) -> list[int]:
    return [b for b in range(model.nbody) if b != body and body in _ancestors(model, b)]


def _welded(model: Any, body: int, ee: int) -> bool:
    """True when no joint lies between the body and its ancestor ee (the body moves with ee)."""
    up = _ancestors(model, body)
    return not any(model.body_jntnum[b] for b in up[: up.index(ee)])


def propose_tcp(model: Any, ee_body: str, path: str) -> TcpProposal | None:
    """The tool centre point below `ee_body` (a flange or hand link) of a compiled model (load_model): a site
    welded to it or to a body welded below it (a name like tcp/grip/pinch first, else the farthest), else the
    mean of the origins of its fingertip bodies (names with finger/tip/pad/jaw; the deepest of each branch) at
    the model's reference pose; None when the model has neither, or both sit at the body's origin."""
    mujoco = _import_mujoco()
    ee = _lookup(model, "body", ee_body, path)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    R, x = data.xmat[ee].reshape(3, 3), data.xpos[ee]

    def local(world: np.ndarray) -> np.ndarray:
        return R.T @ (np.asarray(world) - x)

    below = _descendants(model, ee)
    sites = [
        (s, float(np.linalg.norm(local(data.site_xpos[s]))))
        for s in range(model.nsite)
        if int(model.site_bodyid[s]) in (ee, *below) and _welded(model, int(model.site_bodyid[s]), ee)
    ]
    sites = [(s, d) for s, d in sites if d > _MIN_OFFSET_M]
    if sites:
        s, d = max(sites, key=lambda sd: (bool(_TCP_SITE.search(_name(model, "site", sd[0]))), sd[1]))
        name = _name(model, "site", s)
        return TcpProposal(name, None, f"site {name!r}, fixed {100 * d:.1f} cm from {ee_body!r} (the model's)")
    tips = [b for b in below if _FINGERTIP.search(_name(model, "body", b))]
    tips = [b for b in tips if not any(t != b and b in _ancestors(model, t) for t in tips)]  # the deepest
    if not tips:
        return None
    offset = np.mean([local(data.xpos[b]) for b in tips], axis=0)
    if np.linalg.norm(offset) <= _MIN_OFFSET_M:
        return None
    names = ", ".join(repr(_name(model, "body", b)) for b in tips)
    return TcpProposal(
        None,
        tuple(round(float(v), 4) + 0.0 for v in offset),  # + 0.0: no -0.0 in the YAML
        f"the centre of the fingertip bodies {names} at the model's reference pose, in the frame of "
        f"{ee_body!r}, {100 * float(np.linalg.norm(offset)):.1f} cm out (a body's origin: CHECK where the pads are)",
    )
