"""One simulated embodiment on one task, driven by absolute end-effector targets in the robot base frame.

`SimEnv` wraps a robosuite scene: `reset(seed)` places the arm and objects deterministically,
`observe()` renders both cameras and reads the robot state, `step(pos, rot, open)` sends one OSC target
and advances one control period (1 / fps). Frames are defined in lap/sim/embodiments.py.

Execution (`execution`): "osc" drives the arm with robosuite's OSC_POSE controller on the end-effector targets;
"joint" with its JOINT_POSITION controller on absolute joint targets, which `solve_joints` computes from the
end-effector targets by inverse kinematics (the `ik` given, lap.serve.ik.sim_arm: lap.serve.ik.Arm on the arm's
own compiled model, as a joint-commanded robot is served); `step_joints` sends one.

Seeds: the arm's joint noise and the object placement come from separate streams of the trial seed,
so a seed places the objects identically on every embodiment.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Mapping
from typing import Any

import mujoco
import numpy as np
from robosuite.controllers import load_composite_controller_config

from lap.language_action.geometry import (
    axis_angle_to_matrix,
    euler_to_matrix,
    matrix_to_axis_angle,
    state10,
    validate_finite,
)
from lap.sim import scenes
from lap.sim.config import PHYSICS_HZ
from lap.sim.embodiments import CameraSpec, Embodiment
from lap.sim.tasks import Task

logger = logging.getLogger(__name__)

JOINT_NOISE = 0.02
"""Std (rad) of the Gaussian noise on the arm's start joints (robosuite's default magnitude)."""
ARM_GEOM_GROUP = 3
"""MuJoCo geom group of the arm's visual meshes (drawn by the external camera only)."""
ROBOT_STREAM, PLACEMENT_STREAM = 0, 1
"""Streams of a trial seed: np.random.default_rng((seed, stream))."""
IK_ITERATIONS, IK_DAMPING = 200, 0.05
"""The start pose's inverse kinematics: damped least squares steps and damping."""
EXECUTIONS = ("osc", "joint")
"""How the arm is driven: robosuite's OSC_POSE on end-effector targets, or JOINT_POSITION on IK joint targets."""
JOINT_KP = 1000.0
"""Stiffness of the joint position controller, 1/s^2: robosuite multiplies kp * error - kd * velocity by the arm's
mass matrix (computed torque), so one value gives every arm the same closed-loop dynamics while no actuator
saturates, natural frequency sqrt(kp) = 31.6 rad/s (critically damped: a step target is ~18% short after one 0.1 s
control period at 10 fps, a steady motion lags by 2 / sqrt(kp) = 63 ms). kp 2500 (~4% short) asks the Panda's
actuators for kp * step rad/s^2, where their torque limits over the inertia allow 10-16 rad/s^2 at the start pose
(joints 1, 2, 6, 7; the UR5e's 22-64): on a policy's 3-5 cm steps they sat at their limits and the arm under- then
overshot by up to 37 mm. Of 500, 1000, 1500 and 2500 on tuning seeds, 1000 gave the smallest largest error
(docs/results.md "Joint-space execution")."""
JOINT_DAMPING_RATIO = 1.0
"""Critical damping of the joint position controller (kd = 2 sqrt(kp) damping_ratio)."""
JOINT_MAX_VELOCITY = 2.0
"""rad/s per joint the IK's targets may use (lap.serve.ik max_step = 2.0 / fps): below every catalogue arm's
rating (Panda 2.175-2.61, UR5e 3.14), far above what the policies command."""
_START_JOINTS: dict[tuple[str, str, tuple[float, ...]], np.ndarray] = {}
"""Solved start joints per (embodiment, gripper, start position): one solve per process."""
LINK_JITTER = 0.25
"""Largest change of each rgb channel of a link's colour under sim.variety.link_colours (colours clip to [0, 1])."""
_DEFAULT_GEOM_RGBA = np.array([0.5, 0.5, 0.5, 1.0], dtype=np.float32)
"""MuJoCo's default geom rgba: a geom with a material and this rgba is drawn in the material's colour."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class ObjectState:
    """Privileged state of one object, in the robot base frame."""

    pos: np.ndarray  # float64 [3] centre, m
    rot: np.ndarray  # float64 [3, 3]
    half_size: np.ndarray  # float64 [3] half extents of its box, m


@dataclasses.dataclass(frozen=True, kw_only=True)
class Observation:
    """What a policy receives at one control step. Poses are in the robot base frame."""

    image_primary: np.ndarray | None  # uint8 [H, W, 3] external camera; None when the env does not render
    image_wrist: np.ndarray | None  # uint8 [H, W, 3] wrist camera, upright
    ee_pos: np.ndarray  # float64 [3] m
    ee_rot: np.ndarray  # float64 [3, 3]
    gripper: float  # finger opening, 1 = open, 0 = closed
    joints: np.ndarray  # float64 [J] arm joint positions, rad
    instruction: str
    embodiment: str
    task: str
    fps: float
    step: int  # control steps since reset
    objects: Mapping[str, ObjectState]  # privileged (scripted experts only): "cube", and "target" if any
    nominal_objects: Mapping[str, ObjectState] = dataclasses.field(default_factory=dict)
    # the same objects where the task places them on average (centre of the placement ranges, their
    # resting height): what a blind expert plans from (lap/sim/policies.py BlindScriptedPolicy)

    @property
    def state(self) -> np.ndarray:
        """float32 [10]: [p, first two columns of R, gripper], the model state."""
        return state10(self.ee_pos, self.ee_rot, self.gripper).astype(np.float32)


def command_vector(pos: np.ndarray, rot: np.ndarray, gripper_open: bool) -> np.ndarray:
    """float32 [7]: an absolute target as the recorder stores it: [x, y, z (m), axis-angle (rad)] in the base
    frame and robosuite's gripper command (-1 open, +1 close)."""
    pos = validate_finite(pos, name="target position")
    rot = validate_finite(rot, name="target rotation")
    return np.concatenate([pos, matrix_to_axis_angle(rot), [-1.0 if gripper_open else 1.0]]).astype(np.float32)


def controller_config(embodiment: Embodiment, execution: str = "osc") -> dict:
    """robosuite's BASIC composite config with the arm on absolute OSC_POSE targets in the world frame ("osc") or
    on absolute JOINT_POSITION targets ("joint", JOINT_KP, JOINT_DAMPING_RATIO); the gripper as robosuite's."""
    if execution not in EXECUTIONS:
        raise ValueError(f"execution must be one of {', '.join(EXECUTIONS)}, got {execution!r}")
    cfg = load_composite_controller_config(controller="BASIC", robot=embodiment.arm)
    arm = dict(cfg["body_parts"]["right"])
    if execution == "joint":
        arm = {
            "type": "JOINT_POSITION",
            "input_type": "absolute",
            "impedance_mode": "fixed",
            "kp": JOINT_KP,
            "damping_ratio": JOINT_DAMPING_RATIO,
            "qpos_limits": None,
            "interpolation": None,  # robosuite 1.5.2's "linear" holds the previous target until the period's end
            "ramp_ratio": 0.2,
            "gripper": arm["gripper"],
        }
        return {**cfg, "body_parts": {"right": arm}}
    arm.update(
        input_type="absolute",
        input_ref_frame="world",
        kp=embodiment.controller.kp,
        damping_ratio=embodiment.controller.damping_ratio,
    )
    # Only the arm: robosuite warns about every other body part of the composite config.
    return {**cfg, "body_parts": {"right": arm}}


class SimEnv:
    """A robosuite scene for (embodiment, task) with the catalog's cameras, frames and gripper reading."""

    def __init__(
        self,
        embodiment: Embodiment,
        task: Task,
        *,
        image_size: int = 64,
        fps: int = 10,
        render: bool = True,
        execution: str = "osc",
        ik: Callable[[SimEnv], Any] | None = None,
    ):
        if image_size < 8 or image_size % 2:
            raise ValueError(f"image_size must be an even number >= 8, got {image_size}")
        if not 1 <= fps <= 100 or PHYSICS_HZ % fps:
            raise ValueError(f"fps must divide {PHYSICS_HZ} (the physics rate) and be at most 100, got {fps}")
        self.embodiment, self.task = embodiment, task
        self.image_size, self.fps, self.render, self.execution = image_size, fps, render, execution
        self.raw = scenes.SCENES[task.name](
            task,
            robots=embodiment.arm,
            gripper_types=embodiment.gripper.model,
            controller_configs=controller_config(embodiment, execution),
            initialization_noise={"type": "gaussian", "magnitude": JOINT_NOISE},
            has_renderer=False,
            has_offscreen_renderer=render,
            use_camera_obs=False,
            control_freq=fps,
            horizon=10**9,
            ignore_done=True,
            hard_reset=False,  # a hard reset would rebuild the model and drop the fixes below
            seed=0,
        )
        # Raw MuJoCo structs (robosuite's wrappers hide some fields); read-only use except the fixes below.
        self._m: mujoco.MjModel = self.raw.sim.model._model
        self._d: mujoco.MjData = self.raw.sim.data._data
        robot = self.raw.robots[0]
        first_joint = self._m.joint(robot.robot_joints[0]).id
        self._base_body = int(self._m.body_parentid[self._m.jnt_bodyid[first_joint]])
        self._ee_site = self._m.site(robot.gripper["right"].important_sites["grip_site"]).id
        self._joint_qpos = np.array([self._m.joint(j).qposadr[0] for j in robot.robot_joints])
        self._gripper_qpos = int(self._m.joint(f"gripper0_right_{embodiment.gripper.joint}").qposadr[0])
        self._objects = self.raw.lap_objects()
        self._context = None
        if embodiment.start_pos is not None:  # before the first reset: robosuite resets to init_qpos (+ noise)
            robot.init_qpos = self._start_joints(np.asarray(embodiment.start_pos, dtype=np.float64))
        # Everything is read from the simulator directly: skip robosuite's observables (~7% of a step).
        for name in self.raw.observation_names:
            self.raw.modify_observable(name, "enabled", False)
        self._apply_model_fixes()
        wrist = self._m.camera(embodiment.wrist_camera.name).id
        self._wrist_nominal = (wrist, self._m.cam_pos[wrist].copy(), self._m.cam_quat[wrist].copy())
        self._link_geoms = self._arm_visual_geoms()
        self._link_rgba_nominal = self._m.geom_rgba[self._link_geoms].copy()
        root = self._m.body(robot.robot_model.root_body).id  # a child of the world: the arm and its mount
        self._root_nominal = (root, self._m.body_pos[root].copy())
        self._step = 0
        self._instruction = task.instruction
        self._nominal: dict[str, ObjectState] = {}
        self.arm = None
        if execution == "joint":
            if ik is None:
                raise ValueError("execution 'joint' needs an IK solver: SimEnv(..., ik=lap.serve.ik.sim_arm)")
            self.arm = ik(self)

    # -- set-up -----------------------------------------------------------------------------------

    def _apply_model_fixes(self) -> None:
        for name in self.embodiment.disabled_collision_geoms:
            gid = self._m.geom(name).id
            self._m.geom_contype[gid] = 0
            self._m.geom_conaffinity[gid] = 0
        for spec in (self.embodiment.primary_camera, self.embodiment.wrist_camera):
            self._place_camera(spec)
        if self.render:
            self._configure_renderer()

    def _place_camera(self, spec: CameraSpec) -> None:
        cid = self._m.camera(spec.name).id
        if spec.pos is not None:
            self._m.cam_pos[cid] = spec.pos
        if spec.quat is not None:
            self._m.cam_quat[cid] = spec.quat
        if spec.fovy is not None:
            self._m.cam_fovy[cid] = spec.fovy

    def _configure_renderer(self) -> None:
        # Software GL (Mesa llvmpipe) is vertex-bound; reflections and 4x multisampling cost ~3x the time of
        # a plain pass. A buffer the size of the images keeps the read-back small.
        self._m.vis.quality.offsamples = 0
        self._context = self.raw.sim._render_context_offscreen
        self._context.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._context.update_offscreen_size(self.image_size, self.image_size)
        # The arm's link meshes (~75% of the triangles) sit behind the wrist camera: move their visual geoms to
        # a group of their own that only the external view draws. The body carrying the wrist camera and all
        # below it (hand, gripper) stay in every view, and so does the mount (its foot shows past the fingers).
        hand = int(self._m.cam_bodyid[self._m.camera(self.embodiment.wrist_camera.name).id])
        for gid in range(self._m.ngeom):
            body = int(self._m.geom_bodyid[gid])
            name = mujoco.mj_id2name(self._m, mujoco.mjtObj.mjOBJ_BODY, body) or ""
            arm = name.startswith("robot0_") and not self._descends_from(body, hand)
            if self._m.geom_group[gid] == 1 and arm:
                self._m.geom_group[gid] = ARM_GEOM_GROUP

    def _start_joints(self, start_pos: np.ndarray) -> np.ndarray:
        """Arm joints that put the grip site at `start_pos` (base frame) pointing straight down at the home yaw
        (damped least squares from robosuite's home joints); cached per (embodiment, start)."""
        key = (self.embodiment.name, self.embodiment.gripper.model, tuple(start_pos))
        if key not in _START_JOINTS:
            _START_JOINTS[key] = self._solve_start(start_pos)
        return _START_JOINTS[key].copy()

    def _solve_start(self, start_pos: np.ndarray) -> np.ndarray:
        from lap.sim.embodiments import alignment_rule

        robot = self.raw.robots[0]
        data = mujoco.MjData(self._m)
        data.qpos[self._joint_qpos] = robot.init_qpos
        mujoco.mj_forward(self._m, data)
        base_pos, base_rot = data.xpos[self._base_body].copy(), data.xmat[self._base_body].reshape(3, 3).copy()
        home_rot = base_rot.T @ data.site_xmat[self._ee_site].reshape(3, 3)
        goal_pos, goal_rot = base_pos + base_rot @ start_pos, base_rot @ alignment_rule(home_rot).T
        dofs = np.array([self._m.jnt_dofadr[self._m.joint(j).id] for j in robot.robot_joints])
        jacp, jacr = np.zeros((3, self._m.nv)), np.zeros((3, self._m.nv))
        for _ in range(IK_ITERATIONS):
            err = np.concatenate([
                goal_pos - data.site_xpos[self._ee_site],
                matrix_to_axis_angle(goal_rot @ data.site_xmat[self._ee_site].reshape(3, 3).T),
            ])  # fmt: skip
            if np.linalg.norm(err[:3]) < 1e-4 and np.linalg.norm(err[3:]) < 1e-3:
                return data.qpos[self._joint_qpos].copy()
            mujoco.mj_jacSite(self._m, data, jacp, jacr, self._ee_site)
            J = np.concatenate([jacp[:, dofs], jacr[:, dofs]])
            dq = J.T @ np.linalg.solve(J @ J.T + IK_DAMPING**2 * np.eye(6), err)
            data.qpos[self._joint_qpos] += np.clip(dq, -0.2, 0.2)
            mujoco.mj_forward(self._m, data)
        raise ValueError(
            f"{self.embodiment.name}: no joint solution puts the grip site at start_pos {start_pos.tolist()} "
            f"(residual {np.linalg.norm(err[:3]) * 1000:.1f} mm, {np.degrees(np.linalg.norm(err[3:])):.1f} deg)"
        )

    def _arm_visual_geoms(self) -> np.ndarray:
        """Visual geoms (robosuite's group 1, or ARM_GEOM_GROUP once moved there) of the arm's links: the robot0_
        bodies (the gripper's are gripper0_, the mount's mount0_)."""
        out = []
        for gid in range(self._m.ngeom):
            name = mujoco.mj_id2name(self._m, mujoco.mjtObj.mjOBJ_BODY, int(self._m.geom_bodyid[gid])) or ""
            if name.startswith("robot0_") and self._m.geom_group[gid] in (1, ARM_GEOM_GROUP):
                out.append(gid)
        return np.array(out, dtype=np.int64)

    def _link_rgba(self) -> np.ndarray:
        """float32 [G, 4]: the colour each arm link geom is drawn in (its material's where its rgba is the default)."""
        rgba = self._m.geom_rgba[self._link_geoms].copy()
        for k, gid in enumerate(self._link_geoms):
            mat = int(self._m.geom_matid[gid])
            if mat >= 0 and np.array_equal(rgba[k], _DEFAULT_GEOM_RGBA):
                rgba[k] = self._m.mat_rgba[mat]
        return rgba

    def link_rgba_mean(self) -> np.ndarray:
        """float64 [4]: the mean drawn colour of the arm's link geoms (what sim.variety.link_colours changes)."""
        return self._link_rgba().astype(np.float64).mean(axis=0)

    def apply_variety(
        self,
        camera_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
        camera_tilt_deg: tuple[float, float] = (0.0, 0.0),
        link_colour_seed: int | None = None,
        mount_height_m: float = 0.0,
    ) -> None:
        """Move the wrist camera by an offset (its parent body frame, m) and turn it about its own x then y axis
        (degrees) from its catalogue pose, jitter the arm's link colours (one rgb draw per link body from
        `link_colour_seed`, None: the model's own), and raise the robot (arm and mount) by `mount_height_m` (m;
        every recorded pose is in the base frame, so the table and objects move the other way in it). The model
        keeps it until the next call; zeros and None restore the catalogue's model exactly (lap/sim/variety.py
        draws the values). Call before `reset`: the base moves at the next forward pass."""
        root, root_pos = self._root_nominal
        self._m.body_pos[root] = root_pos + np.array([0.0, 0.0, mount_height_m]) if mount_height_m else root_pos
        cid, pos, quat = self._wrist_nominal
        self._m.cam_pos[cid] = pos + np.asarray(camera_offset_m, dtype=np.float64) if any(camera_offset_m) else pos
        if any(camera_tilt_deg):
            from lap.sim.embodiments import turned

            tilted = turned(tuple(quat), (1.0, 0.0, 0.0), camera_tilt_deg[0])
            self._m.cam_quat[cid] = turned(tilted, (0.0, 1.0, 0.0), camera_tilt_deg[1])
        else:
            self._m.cam_quat[cid] = quat
        self._m.geom_rgba[self._link_geoms] = self._link_rgba_nominal
        if link_colour_seed is not None:
            rng = np.random.default_rng(link_colour_seed)
            rgba = self._link_rgba()
            bodies = self._m.geom_bodyid[self._link_geoms]
            shift = {int(b): rng.uniform(-LINK_JITTER, LINK_JITTER, 3) for b in np.unique(bodies)}
            for k, body in enumerate(bodies):
                rgba[k, :3] = np.clip(rgba[k, :3] + shift[int(body)], 0.0, 1.0)
            self._m.geom_rgba[self._link_geoms] = rgba

    def kinematics(self) -> dict[str, Any]:
        """What an IK solver of this arm needs (lap.serve.ik.sim_arm): the scene's compiled MJCF, the arm's joints,
        the grip site (end effector), the base body, the control rate and the joint speed cap."""
        joints = tuple(self.raw.robots[0].robot_joints)
        return {
            "xml": self.raw.sim.model.get_xml(),
            "joints": joints,
            "end_effector": self._m.site(self._ee_site).name,
            "base": self._m.body(self._base_body).name,
            "fps": float(self.fps),
            "max_joint_velocity": (JOINT_MAX_VELOCITY,) * len(joints),
        }

    def _descends_from(self, body: int, ancestor: int) -> bool:
        while body > 0:
            if body == ancestor:
                return True
            body = int(self._m.body_parentid[body])
        return False

    # -- episode ----------------------------------------------------------------------------------

    def reset(self, seed: int, instruction: str | None = None) -> Observation:
        """Start a trial: joint noise and object placement drawn from `seed` only."""
        self.raw.rng = np.random.default_rng((seed, ROBOT_STREAM))
        scenes.reseed_placement(self.raw.placement_initializer, np.random.default_rng((seed, PLACEMENT_STREAM)))
        self.raw.reset()
        self._step = 0
        self._instruction = instruction or self.task.instruction
        self._nominal = self._nominal_objects()
        return self.observe()

    def step(self, pos: np.ndarray, rot: np.ndarray, gripper_open: bool) -> np.ndarray:
        """Send one absolute target (base frame) for one control period; returns the command, float32 [7]:
        [x, y, z (m), axis-angle (rad)] in the base frame and robosuite's gripper command (-1 open, +1 close)."""
        command = command_vector(pos, rot, gripper_open)
        base_pos, base_rot = self.base_pose()
        world = np.concatenate([base_pos + base_rot @ pos, matrix_to_axis_angle(base_rot @ rot), command[6:]])
        self.raw.step(world)
        self._step += 1
        return command

    def solve_joints(self, pos_H3: np.ndarray, rot_H33: np.ndarray) -> Any:
        """Joint targets [H, J] reaching base-frame targets in turn from the current joints (execution "joint"):
        lap.serve.ik.IKSolution."""
        if self.arm is None:
            raise ValueError("solve_joints needs execution 'joint'")
        return self.arm.solve(self.arm.clip_start(self.joints()), pos_H3, rot_H33)

    def step_joints(self, q_J: np.ndarray, gripper_open: bool) -> None:
        """Send absolute arm joint targets [J] (rad) and the gripper for one control period (execution "joint")."""
        if self.execution != "joint":
            raise ValueError("step_joints needs execution 'joint'")
        q_J = validate_finite(np.asarray(q_J, dtype=np.float64), name="joint targets")
        self.raw.step(np.concatenate([q_J, [-1.0 if gripper_open else 1.0]]))
        self._step += 1

    def step_command(self, command: np.ndarray) -> np.ndarray:
        """Replay a recorded command (the float32 [7] that `step` returned)."""
        command = np.asarray(command, dtype=np.float64)
        return self.step(command[:3], axis_angle_to_matrix(command[3:6]), command[6] < 0)

    def success(self) -> bool:
        """The task's own success check."""
        return bool(self.raw._check_success())

    def close(self) -> None:
        """Free the renderer and the simulation. Always close an env before making the next one render."""
        if self._context is not None:
            # Free this env's GL objects while its own context is current. Left to robosuite, they are freed
            # at garbage collection in whatever context is current then, deleting another env's buffers.
            self._context.gl_ctx.make_current()
            self._context.con.free()
            self._context.gl_ctx.free()
            self._context = None
        self.raw.close()

    def __enter__(self) -> SimEnv:
        return self

    def __exit__(self, *_: Any) -> None:
        self.close()

    # -- state ------------------------------------------------------------------------------------

    def base_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World pose of the robot base frame: position [3], rotation [3, 3]."""
        return self._d.xpos[self._base_body].copy(), self._d.xmat[self._base_body].reshape(3, 3).copy()

    def table_workspace(self, clearance_m: float, margin_m: float, ceiling_m: float) -> tuple[list[float], list[float]]:
        """A safety box (SafetyConfig.workspace_min / _max, base frame) around this task's table region: the grip
        site at least `clearance_m` above the table top, x and y within `margin_m` of the cube's placement range
        (and of the start pose); the top at `ceiling_m`. What a deployment's box does on a real
        table: targets pressed into the table or past the task's reach are clipped before any controller sees
        them."""
        base_pos, base_rot = self.base_pose()
        place = self.task.cube
        corners = np.array([[x, y, 0.0] for x in place.x for y in place.y]) + scenes.TABLE_TOP
        xy = (corners - base_pos) @ base_rot  # rows: base_rot.T @ (corner - base_pos)
        if self.embodiment.start_pos is not None:
            xy = np.vstack([xy, np.asarray(self.embodiment.start_pos, dtype=np.float64)])
        top = float((base_rot.T @ (scenes.TABLE_TOP - base_pos))[2])
        low, high = xy[:, :2].min(axis=0) - margin_m, xy[:, :2].max(axis=0) + margin_m
        return [float(low[0]), float(low[1]), top + clearance_m], [float(high[0]), float(high[1]), ceiling_m]

    def _to_base(self, pos: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        base_pos, base_rot = self.base_pose()
        return base_rot.T @ (pos - base_pos), base_rot.T @ rot

    def ee_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self._to_base(self._d.site_xpos[self._ee_site], self._d.site_xmat[self._ee_site].reshape(3, 3))

    def robot_in_contact(self) -> bool:
        """Whether a geom of the arm, its mount or its gripper touches anything outside the robot (table, cube)."""
        if not hasattr(self, "_robot_bodies"):
            prefixes = ("robot0_", "gripper0_", "mount0_")
            self._robot_bodies = {
                b for b in range(self._m.nbody) if (mujoco.mj_id2name(self._m, mujoco.mjtObj.mjOBJ_BODY, b) or "")
                .startswith(prefixes)
            }  # fmt: skip
        for i in range(self._d.ncon):
            c = self._d.contact[i]
            a, b = (int(self._m.geom_bodyid[g]) in self._robot_bodies for g in (c.geom1, c.geom2))
            if a != b:
                return True
        return False

    def gripper_opening(self) -> float:
        return self.embodiment.gripper.opening(float(self._d.qpos[self._gripper_qpos]))

    def joints(self) -> np.ndarray:
        return self._d.qpos[self._joint_qpos].copy()

    def objects(self) -> dict[str, ObjectState]:
        out = {}
        for name, (body, half) in self._objects.items():
            pos, rot = self._to_base(self._d.xpos[body], self._d.xmat[body].reshape(3, 3))
            out[name] = ObjectState(pos=pos, rot=rot, half_size=half.copy())
        return out

    def _nominal_objects(self) -> dict[str, ObjectState]:
        """Each object at the centre of its placement range (x, y, yaw), at the height it rests at now."""
        placements = {"cube": self.task.cube, "target": self.task.target}
        out = {}
        for name, (body, half) in self._objects.items():
            placement = placements[name]
            world = np.array([
                scenes.TABLE_TOP[0] + np.mean(placement.x),
                scenes.TABLE_TOP[1] + np.mean(placement.y),
                self._d.xpos[body][2],
            ])  # fmt: skip
            yaw = euler_to_matrix(np.array([0.0, 0.0, float(np.mean(placement.yaw))]))
            pos, rot = self._to_base(world, yaw)
            out[name] = ObjectState(pos=pos, rot=rot, half_size=half.copy())
        return out

    def camera_info(self, spec: CameraSpec) -> dict[str, Any]:
        """The camera as placed in the compiled model: parent body, pose in it (wxyz), vertical fov."""
        cid = self._m.camera(spec.name).id
        body = mujoco.mj_id2name(self._m, mujoco.mjtObj.mjOBJ_BODY, int(self._m.cam_bodyid[cid]))
        return {
            "name": spec.name,
            "body": body,
            "pos": self._m.cam_pos[cid].tolist(),
            "quat_wxyz": self._m.cam_quat[cid].tolist(),
            "fovy": float(self._m.cam_fovy[cid]),
        }

    def camera_pose(self, spec: CameraSpec) -> tuple[np.ndarray, np.ndarray]:
        """The camera's current pose in the robot base frame (MuJoCo cameras look along -z, image up is +y)."""
        cid = self._m.camera(spec.name).id
        return self._to_base(self._d.cam_xpos[cid], self._d.cam_xmat[cid].reshape(3, 3))

    def render_camera(self, spec: CameraSpec, size: int | None = None, *, draw_arm: bool = True) -> np.ndarray:
        """uint8 [size, size, 3], upright (MuJoCo renders bottom-up); `draw_arm` False skips the arm's links."""
        size = size or self.image_size
        # Another env's GL context may have been made current (or freed) since: robosuite does not rebind.
        self._context.gl_ctx.make_current()
        self._context.vopt.geomgroup[ARM_GEOM_GROUP] = int(draw_arm)
        return self.raw.sim.render(width=size, height=size, camera_name=spec.name)[::-1].copy()

    def observe(self, *, images: bool = True) -> Observation:
        """The current observation; `images` False skips rendering (image fields None)."""
        pos, rot = self.ee_pose()
        primary = wrist = None
        if self.render and images:
            primary = self.render_camera(self.embodiment.primary_camera)
            wrist = self.render_camera(self.embodiment.wrist_camera, draw_arm=False)
        return Observation(
            image_primary=primary,
            image_wrist=wrist,
            ee_pos=pos,
            ee_rot=rot,
            gripper=self.gripper_opening(),
            joints=self.joints(),
            instruction=self._instruction,
            embodiment=self.embodiment.name,
            task=self.task.name,
            fps=float(self.fps),
            step=self._step,
            objects=self.objects(),
            nominal_objects=self._nominal,
        )


def chunk_targets(obs: Observation, chunk_H7: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Absolute targets of an action chunk: a_k = [p_k - p_t, euler_xyz(R_t^T R_k), gripper (1 = open)].

    Returns positions [H, 3], rotations [H, 3, 3] (both base frame) and gripper-open flags [H] (>= 0.5).
    """
    pos_H3 = obs.ee_pos + chunk_H7[:, :3]
    rot_H33 = obs.ee_rot @ euler_to_matrix(chunk_H7[:, 3:6], "xyz")
    return pos_H3, rot_H33, chunk_H7[:, 6] >= 0.5
