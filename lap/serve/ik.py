"""Joint-space execution: a chunk of end-effector targets -> a chunk of joint-position targets, by inverse kinematics.

LAP predicts end-effector motion; arms such as SO-100/SO-101 or Koch are commanded in joint positions. `Arm` loads
the robot's MJCF or URDF (geometry dropped, joints not in serve.robot.joints frozen), computes the end-effector
pose of a joint state (forward kinematics, the request's 10-D state) and solves the targets of a chunk one step
after the other, each warm-started from the previous step's solution, with mink (differential IK as a QP):

    per step k:  repeat up to `iterations` times, until within the tolerances:
                   dq = argmin |J dq + e(q)|^2_W + damping |dq|^2   (mink.FrameTask, mink.solve_ik)
                   s.t. q + dq inside the joint range               (mink.ConfigurationLimit)
                        |q + dq - q_{k-1}| <= max_step per joint    (_StepLimit: the velocity limit per control step)
                   q <- q + dq

max_step = velocity_limit_scale * max_joint_velocity / fps. mink's own VelocityLimit bounds each iteration's dq,
not the whole step's; _StepLimit is the same kind of mink Limit, relative to the previous step's solution.
Poses are in the robot base frame (serve.robot.base), as the served chunk's targets are.

Legend: H chunk length, J joints (serve.robot.joints order).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from lap.config import RobotConfig
from lap.language_action.geometry import euler_to_matrix, matrix_to_axis_angle, rot6d_to_matrix

log = logging.getLogger(__name__)

QP_SOLVER = "quadprog"
"""qpsolvers backend of mink.solve_ik (the one the environment installs with mink 0.0.5)."""
SIM_ORIENTATION_COST = 0.1
"""orientation_cost of the simulator's arms (sim_arm): 1 rad of rotation error weighs as 10 cm of position error, so
a target the arm cannot reach (the policy's far-edge targets tilted 30-40 degrees, past the Panda's reach that low)
gives up orientation before position; a reachable one is solved within both tolerances whatever the weight.
Chosen on tuning seeds (docs/results.md "Joint-space execution"): the Panda's largest IK residual 73 -> 5 mm."""
_DROPPED = ("sensors", "pairs", "excludes", "skins", "geoms", "meshes", "hfields", "materials", "textures",
            "actuators", "tendons", "equalities", "keys")  # fmt: skip
"""Model elements IK does not need; dropping them lets a URDF whose meshes are not on disk load, and a scene's
MJCF (a simulator's: grippers' actuators, tendons and keyframes on joints removed below) compile."""


def _imports() -> tuple[Any, Any]:
    try:
        import mink
        import mujoco
    except ImportError:
        raise ValueError("serve.robot: joint-space serving needs mujoco and mink: pip install 'lap[sim]'") from None
    return mujoco, mink


def load_arm_model(cfg: RobotConfig) -> Any:
    """The compiled kinematic skeleton of cfg.model with only cfg.joints movable (every other joint removed: fixed
    at its reference position)."""
    mujoco, _ = _imports()
    path = Path(cfg.model)
    if not path.is_file():
        raise ValueError(f"serve.robot.model: no such file {path} (relative paths start at {Path.cwd()})")
    try:
        spec = mujoco.MjSpec.from_file(str(path))
    except (ValueError, RuntimeError) as exc:
        raise ValueError(f"serve.robot.model: mujoco cannot load {path}: {exc}") from None
    for kind in _DROPPED:
        for element in list(getattr(spec, kind)):
            spec.delete(element)
    names = [j.name for j in spec.joints]
    missing = [n for n in cfg.joints if n not in names]
    if missing:
        raise ValueError(f"serve.robot.joints: {missing} not in {path}; its joints: {', '.join(names) or 'none'}")
    for joint in list(spec.joints):
        if joint.name not in cfg.joints:
            spec.delete(joint)
    spec.compiler.fusestatic = False  # keep fixed-joint URDF links (flanges, tool frames) as bodies
    spec.compiler.boundmass, spec.compiler.boundinertia = 1e-3, 1e-6  # bodies left without geoms
    return spec.compile()


@dataclasses.dataclass(frozen=True)
class JointLimits:
    """What a joint-target chunk must respect, in serve.robot.joints order (rad for hinges, m for slides)."""

    names: tuple[str, ...]
    lower: np.ndarray  # float64 [J]; -inf where the model sets no range
    upper: np.ndarray  # float64 [J]; +inf likewise
    max_step: np.ndarray  # float64 [J]: largest change between consecutive targets (the first from the state)


@dataclasses.dataclass(frozen=True)
class IKSolution:
    """Joint targets of a chunk and how closely their forward kinematics reach the end-effector targets."""

    joints_HJ: np.ndarray  # float64 [H, J]
    position_error_m_H: np.ndarray  # float64 [H]: |p(q_k) - p*_k|
    rotation_error_rad_H: np.ndarray  # float64 [H]: angle of R*_k^T R(q_k)
    solve_s: float
    num_iterations: int

    def to_dict(self) -> dict[str, float]:
        """The summary a response carries (mm, degrees, ms)."""
        return {
            "position_error_max_mm": round(float(self.position_error_m_H.max()) * 1000.0, 3),
            "rotation_error_max_deg": round(float(np.degrees(self.rotation_error_rad_H.max())), 3),
            "solve_ms": round(self.solve_s * 1000.0, 3),
            "iterations": self.num_iterations,
        }


class _StepLimit:
    """|q + dq - q_prev| <= max_step per dof, as mink Limit inequalities G dq <= h (the model has only the arm's
    dofs). q_prev is set before each chunk step."""

    def __init__(self, max_step_V: np.ndarray) -> None:
        _, mink = _imports()
        self._mink = mink
        self.max_step_V = max_step_V
        self.prev_V = np.zeros_like(max_step_V)
        eye = np.eye(len(max_step_V))
        self._G = np.vstack([eye, -eye])

    def compute_qp_inequalities(self, configuration: Any, dt: float) -> Any:
        moved = configuration.q - self.prev_V
        return self._mink.Constraint(G=self._G, h=np.concatenate([self.max_step_V - moved, self.max_step_V + moved]))


def _frame(model: Any, name: str, path: str) -> tuple[str, int]:
    """("site" | "body", id) of the end effector: a site of that name, else a body."""
    mujoco, _ = _imports()
    for kind, obj in (("site", mujoco.mjtObj.mjOBJ_SITE), ("body", mujoco.mjtObj.mjOBJ_BODY)):
        index = mujoco.mj_name2id(model, obj, name)
        if index >= 0:
            return kind, int(index)
    sites = [model.site(i).name for i in range(model.nsite)]
    bodies = [model.body(i).name for i in range(model.nbody)]
    raise ValueError(f"serve.robot.end_effector: no site or body {name!r} in {path}; sites: {sites}, bodies: {bodies}")


def _path_to_world(model: Any, body: int) -> list[int]:
    out = [body]
    while out[-1] != 0:
        out.append(int(model.body_parentid[out[-1]]))
    return out


class Arm:
    """Forward and inverse kinematics of serve.robot's arm; joint vectors are in cfg.joints order."""

    def __init__(self, cfg: RobotConfig) -> None:
        mujoco, mink = _imports()
        self.cfg, self._mink = cfg, mink
        self.model = model = load_arm_model(cfg)
        if model.nq != model.nv or model.nq != len(cfg.joints):
            raise ValueError(f"serve.robot.joints: expected hinge or slide joints only, {cfg.model} has nq {model.nq}")
        ids = [model.joint(n).id for n in cfg.joints]
        self._qadr = np.array([model.jnt_qposadr[j] for j in ids])
        self.ee_kind, self._ee = _frame(model, cfg.end_effector, cfg.model)
        ee_body = self._ee if self.ee_kind == "body" else int(model.site_bodyid[self._ee])
        self._base = self._base_body(ids, ee_body)
        limited = model.jnt_limited[ids].astype(bool)
        lower = np.where(limited, model.jnt_range[ids, 0], -np.inf)
        upper = np.where(limited, model.jnt_range[ids, 1], np.inf)
        max_step = cfg.velocity_limit_scale * np.asarray(cfg.max_joint_velocity) / cfg.fps
        self.limits = JointLimits(names=cfg.joints, lower=lower, upper=upper, max_step=max_step)
        self.configuration = mink.Configuration(model)
        self.task = mink.FrameTask(cfg.end_effector, self.ee_kind, position_cost=1.0,
                                   orientation_cost=cfg.orientation_cost, lm_damping=cfg.damping)  # fmt: skip
        step_V = np.empty(model.nv)
        step_V[[model.jnt_dofadr[j] for j in ids]] = max_step
        self._step_limit = _StepLimit(step_V)
        self._qp_limits = [mink.ConfigurationLimit(model), self._step_limit]
        self._base_pos, self._base_rot = self._base_pose()
        log.info("arm %s: %d joints, end effector %s %r, base body %r", cfg.model, len(cfg.joints), self.ee_kind,
                 cfg.end_effector, model.body(self._base).name)  # fmt: skip

    def _base_body(self, joint_ids: list[int], ee_body: int) -> int:
        """The base body (cfg.base, else the parent of the topmost body moved by a listed joint); each listed
        joint must move the end effector."""
        up = _path_to_world(self.model, ee_body)
        bodies = [int(self.model.jnt_bodyid[j]) for j in joint_ids]
        off = [n for n, b in zip(self.cfg.joints, bodies, strict=True) if b not in up]
        if off:
            raise ValueError(f"serve.robot.joints: {off} do not move the end effector {self.cfg.end_effector!r}")
        if self.cfg.base is None:
            return int(self.model.body_parentid[max(bodies, key=up.index)])
        base = self.model.body(self.cfg.base).id if self.cfg.base in _body_names(self.model) else -1
        if base < 0 or base not in up or any(up.index(b) >= up.index(base) for b in bodies):
            raise ValueError(f"serve.robot.base: {self.cfg.base!r} is not a body above every joint of serve.robot")
        return base

    def _base_pose(self) -> tuple[np.ndarray, np.ndarray]:
        data = self.configuration.data  # the base is above every movable joint: its pose never changes
        return data.xpos[self._base].copy(), data.xmat[self._base].reshape(3, 3).copy()

    @property
    def num_joints(self) -> int:
        return len(self.cfg.joints)

    def _set(self, q_J: np.ndarray) -> None:
        q = np.empty(self.model.nq)
        q[self._qadr] = q_J
        self.configuration.update(q)

    def _get(self) -> np.ndarray:
        return self.configuration.q[self._qadr]

    def _ee_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The end effector's current pose in the base frame: position [3], rotation [3, 3]."""
        data = self.configuration.data
        if self.ee_kind == "site":
            pos, rot = data.site_xpos[self._ee], data.site_xmat[self._ee].reshape(3, 3)
        else:
            pos, rot = data.xpos[self._ee], data.xmat[self._ee].reshape(3, 3)
        return self._base_rot.T @ (pos - self._base_pos), self._base_rot.T @ rot

    def forward(self, q_J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """End-effector pose of joint positions [J]: position [3] (m) and rotation [3, 3], base frame."""
        self._set(np.asarray(q_J, dtype=np.float64))
        return self._ee_pose()

    def state(self, q_J: np.ndarray, gripper: float) -> np.ndarray:
        """The policy's 10-D state of a joint state: [p, first two columns of R, gripper]."""
        pos, rot = self.forward(q_J)
        return np.concatenate([pos, rot[:, 0], rot[:, 1], [gripper]])

    def example_joints(self) -> np.ndarray:
        """A joint state for warm-up requests: the middle of each range (0 for an unlimited joint)."""
        mid = (self.limits.lower + self.limits.upper) / 2
        return np.where(np.isfinite(mid), mid, 0.0)

    def metadata(self) -> dict[str, Any]:
        """What a joint-space server advertises: the joints in request order, their ranges and step limits."""
        return {
            "model": self.cfg.model,
            "end_effector": self.cfg.end_effector,
            "base": self.model.body(self._base).name,
            "joints": list(self.limits.names),
            "lower": [float(x) for x in self.limits.lower],
            "upper": [float(x) for x in self.limits.upper],
            "max_step": [float(x) for x in self.limits.max_step],
            "fps": self.cfg.fps,
            "example_joint_position": [float(x) for x in self.example_joints()],
        }

    def clip_start(self, q_J: np.ndarray) -> np.ndarray:
        """q_J inside the joint range (a start a little past a limit would make the QP infeasible)."""
        return np.clip(q_J, self.limits.lower, self.limits.upper)

    def solve(self, q0_J: np.ndarray, pos_H3: np.ndarray, rot_H33: np.ndarray) -> IKSolution:
        """Joint targets reaching the base-frame poses (pos_H3, rot_H33) in turn from the joint state q0_J (inside
        the limits), each within joint limits and one step's velocity budget of the one before."""
        start = time.perf_counter()
        mink = self._mink
        tol_pos, tol_rot = self.cfg.position_tolerance_m, np.radians(self.cfg.rotation_tolerance_deg)
        dt = 1.0 / self.cfg.fps
        H = len(pos_H3)
        q_HJ, pos_err, rot_err, iterations = np.empty((H, self.num_joints)), np.empty(H), np.empty(H), 0
        self._set(q0_J)
        for k in range(H):
            world_pos, world_rot = self._base_pos + self._base_rot @ pos_H3[k], self._base_rot @ rot_H33[k]
            self.task.set_target(mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(world_rot), world_pos))
            self._step_limit.prev_V = self.configuration.q
            for _ in range(self.cfg.iterations):
                pos_err[k], rot_err[k] = _pose_error(self._ee_pose(), pos_H3[k], rot_H33[k])
                if pos_err[k] < tol_pos and (rot_err[k] < tol_rot or self.cfg.orientation_cost == 0):
                    break
                v = mink.solve_ik(self.configuration, [self.task], dt, QP_SOLVER, damping=self.cfg.damping,
                                  limits=self._qp_limits)  # fmt: skip
                self.configuration.integrate_inplace(v, dt)
                iterations += 1
            pos_err[k], rot_err[k] = _pose_error(self._ee_pose(), pos_H3[k], rot_H33[k])
            q_HJ[k] = self._get()
        return IKSolution(joints_HJ=q_HJ, position_error_m_H=pos_err, rotation_error_rad_H=rot_err,
                          solve_s=time.perf_counter() - start, num_iterations=iterations)  # fmt: skip


def _body_names(model: Any) -> list[str]:
    return [model.body(i).name for i in range(model.nbody)]


def _pose_error(pose: tuple[np.ndarray, np.ndarray], pos: np.ndarray, rot: np.ndarray) -> tuple[float, float]:
    """(position error m, rotation error rad) of a pose against a target."""
    return float(np.linalg.norm(pose[0] - pos)), float(np.linalg.norm(matrix_to_axis_angle(rot.T @ pose[1])))


def chunk_targets(chunk_H7: np.ndarray, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Absolute base-frame targets of a cumulative chunk a_k = [p_k - p_t, euler_xyz(R_t^T R_k), gripper] from the
    10-D state (p_t, R_t): positions [H, 3], rotations [H, 3, 3] (as lap.sim.env.chunk_targets)."""
    return state[:3] + chunk_H7[:, :3], rot6d_to_matrix(state[3:9]) @ euler_to_matrix(chunk_H7[:, 3:6], "xyz")


def sim_arm(env: Any, orientation_cost: float = SIM_ORIENTATION_COST) -> Arm:
    """The Arm of a simulated arm (lap.sim.env.SimEnv with execution "joint"): env.kinematics()'s compiled scene
    MJCF, only the arm's joints movable, its grip site as end effector and its base body as base."""
    import tempfile

    kin = env.kinematics()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "scene.xml"
        path.write_text(kin["xml"])
        cfg = RobotConfig(model=str(path), end_effector=kin["end_effector"], joints=kin["joints"], base=kin["base"],
                          fps=kin["fps"], max_joint_velocity=kin["max_joint_velocity"],
                          orientation_cost=orientation_cost)  # fmt: skip
        return Arm(cfg)
