"""The embodiment catalog: which robosuite arm, gripper, controller and cameras make each robot.

Plain frozen records, no robosuite import (the config validator reads the names). Frames:

- Robot base frame: the body the arm's first joint is mounted on (+x forward, +y left, +z up). Every
  pose the simulator records or accepts is expressed in it. (robosuite's own "base" reference, the
  `robot0_right_center` site, sits on the first moving link of IIWA and xArm7, so it is not used.)
- End-effector frame: the gripper's `grip_site`, the point robosuite's OSC controller moves.
- Alignment A (3x3): the proper signed permutation closest to R_home^T, R_home being the end-effector
  orientation in the base frame at the embodiment's nominal start pose. Then A^T R_home^T = I up to the
  arm's small start tilt, so at the start pose the end-effector-frame text reads like the base-frame text.
  robosuite's grip sites point z down with x along the base +y (the fingers' closing axis), which gives
  A = [[0, 1, 0], [1, 0, 0], [0, 0, -1]] (a half turn about the x = y diagonal) for all arms but xArm7,
  whose grip site is turned a further half turn about z: A = diag(-1, 1, -1). The project's default
  (180 degrees about x) would be right for a gripper whose x axis points forward; none of robosuite's do.
  `tests/unit/test_sim_catalog.py` recomputes A from the simulator for every entry.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np

from lap.language_action.geometry import axis_angle_to_matrix, matrix_to_quat, quat_to_matrix

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Matrix3 = tuple[Vec3, Vec3, Vec3]


@dataclasses.dataclass(frozen=True, kw_only=True)
class CameraSpec:
    """One rendered view: a camera of the robosuite model, optionally moved (pose in its parent body frame)."""

    name: str  # camera in the compiled model, e.g. "agentview", "robot0_eye_in_hand"
    pos: Vec3 | None = None  # metres, parent body frame; None keeps robosuite's
    quat: Quat | None = None  # wxyz (MuJoCo layout), parent body frame; None keeps robosuite's
    fovy: float | None = None  # vertical field of view, degrees; None keeps robosuite's


@dataclasses.dataclass(frozen=True, kw_only=True)
class GripperSpec:
    """A robosuite gripper and how its opening is measured: one joint, linear between two positions."""

    model: str  # robosuite gripper class, e.g. "PandaGripper"
    joint: str  # joint name after the "gripper0_right_" prefix
    q_open: float  # joint position when fully open (rad or m)
    q_closed: float  # joint position when closed on nothing

    def opening(self, q: float) -> float:
        """Normalized finger opening: 1 = open, 0 = closed, clipped to [0, 1]."""
        return float(np.clip((q - self.q_closed) / (self.q_open - self.q_closed), 0.0, 1.0))


START_POS: tuple[float, float, float] = (0.46, 0.0, 0.10)
"""Where every arm's grip site starts a trial (base frame, m: 10 cm above the table top, 10 cm behind the middle of
the cube's placement range), pointing straight down at its home yaw. robosuite's home poses differ by up to 17 cm
between arms (the Sawyer starts 16.5 cm to the left, the IIWA 10 cm lower, the UR5e 13 cm closer), which a policy
would otherwise have to tell apart before it could reach the cube; a common start leaves the arms' kinematics,
looks, grippers and wrist cameras as what differs (docs/sim.md)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class ControllerSpec:
    """robosuite OSC_POSE, fed absolute end-effector targets (the simulator converts base to world frame)."""

    kp: float = 150.0  # stiffness, same for position and orientation
    damping_ratio: float = 1.0


@dataclasses.dataclass(frozen=True, kw_only=True)
class Embodiment:
    """One robot of the catalog."""

    name: str  # the LeRobot robot_type and the Episode embodiment
    arm: str  # robosuite robot class
    num_joints: int  # J of observation.state.joint_position
    gripper: GripperSpec
    alignment: Matrix3  # A, see the module docstring
    primary_camera: CameraSpec  # external view
    wrist_camera: CameraSpec  # wrist view, upright: fingers at the bottom, base +x up at the start pose
    controller: ControllerSpec = ControllerSpec()
    disabled_collision_geoms: tuple[str, ...] = ()  # geoms whose contacts are switched off (model defects)
    start_pos: Vec3 | None = START_POS  # grip site at reset (base frame, m), pointing straight down; None: robosuite's

    @property
    def alignment_matrix(self) -> np.ndarray:
        return np.array(self.alignment, dtype=np.float64)


def signed_permutations() -> list[np.ndarray]:
    """The 24 proper rotations that map coordinate axes onto coordinate axes."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            M = np.zeros((3, 3))
            M[range(3), perm] = signs
            if np.linalg.det(M) > 0:
                out.append(M)
    return out


def alignment_rule(R_home: np.ndarray) -> np.ndarray:
    """A: the proper signed permutation closest (Frobenius) to R_home^T."""
    return max(signed_permutations(), key=lambda M: float(np.sum(M * np.asarray(R_home).T)))


def look_at(eye: Vec3, target: Vec3) -> Quat:
    """MuJoCo camera quaternion (wxyz) of a camera at `eye` looking at `target`, world z up in the image."""
    forward = np.asarray(target, dtype=np.float64) - np.asarray(eye, dtype=np.float64)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    # A MuJoCo camera looks along its -z axis with +y up in the image.
    R = np.stack([right, up, -forward], axis=1)
    return tuple(float(v) for v in matrix_to_quat(R, layout="wxyz"))


def turned(quat: Quat, axis: Vec3, degrees: float) -> Quat:
    """`quat` (wxyz) followed by a turn about `axis` of its own frame."""
    R = quat_to_matrix(np.asarray(quat), layout="wxyz") @ axis_angle_to_matrix(np.radians(degrees) * np.asarray(axis))
    return tuple(float(v) for v in matrix_to_quat(R, layout="wxyz"))


# robosuite's tabletop: table top at world z = 0.8 centred on the origin, arms mounted at x ~ -0.56.
_EYE: Vec3 = (0.5, -0.55, 1.4)
EXTERNAL_CAMERA = CameraSpec(name="agentview", pos=_EYE, quat=look_at(_EYE, (-0.18, 0.0, 0.9)), fovy=55.0)
"""Front-right view of the workspace and the arm, shared by every embodiment (world frame)."""
_EYE_IN_HAND_QUAT: Quat = (0.0, 0.70710678, 0.70710678, 0.0)  # robosuite's eye_in_hand on every arm here
WRIST_CAMERA = CameraSpec(name="robot0_eye_in_hand")
"""robosuite's eye-in-hand camera as modelled (upright on every arm but xArm7)."""

FLIP_DIAGONAL: Matrix3 = ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0))
"""A of robosuite's grip sites: z down, x along the base +y (see the module docstring)."""
FLIP_Y: Matrix3 = ((-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, -1.0))
"""A of xArm7's grip site: 180 degrees about y."""

PANDA_GRIPPER = GripperSpec(model="PandaGripper", joint="finger_joint1", q_open=0.04, q_closed=0.0)
RETHINK_GRIPPER = GripperSpec(model="RethinkGripper", joint="l_finger_joint", q_open=0.0115, q_closed=-0.0118)
ROBOTIQ85_GRIPPER = GripperSpec(model="Robotiq85Gripper", joint="finger_joint", q_open=-0.027, q_closed=0.44)
ROBOTIQ140_GRIPPER = GripperSpec(model="Robotiq140Gripper", joint="finger_joint", q_open=0.014, q_closed=0.49)
XARM_GRIPPER = GripperSpec(model="XArm7Gripper", joint="left_driver_joint", q_open=0.04, q_closed=0.81)
GRIPPERS: dict[str, GripperSpec] = {
    g.model: g for g in (PANDA_GRIPPER, RETHINK_GRIPPER, ROBOTIQ85_GRIPPER, ROBOTIQ140_GRIPPER, XARM_GRIPPER)
}
"""Every gripper the catalogue can mount, by robosuite class (sim.variety.grippers draws from these)."""

_ENTRIES = (
    Embodiment(
        name="panda",
        arm="Panda",
        num_joints=7,
        gripper=PANDA_GRIPPER,
        alignment=FLIP_DIAGONAL,
        primary_camera=EXTERNAL_CAMERA,
        wrist_camera=WRIST_CAMERA,
    ),
    Embodiment(
        name="sawyer",
        arm="Sawyer",
        num_joints=7,
        gripper=RETHINK_GRIPPER,
        alignment=FLIP_DIAGONAL,
        primary_camera=EXTERNAL_CAMERA,
        wrist_camera=WRIST_CAMERA,
        # The first link's collision mesh rests on the base's: its friction holds joint 0 and leaves the
        # end effector centimetres off target whenever the arm turns sideways.
        disabled_collision_geoms=("robot0_base_col",),
    ),
    Embodiment(
        name="iiwa",
        arm="IIWA",
        num_joints=7,
        gripper=ROBOTIQ140_GRIPPER,
        alignment=FLIP_DIAGONAL,
        primary_camera=EXTERNAL_CAMERA,
        wrist_camera=WRIST_CAMERA,
    ),
    Embodiment(
        name="ur5e",
        arm="UR5e",
        num_joints=6,
        gripper=ROBOTIQ85_GRIPPER,
        alignment=FLIP_DIAGONAL,
        primary_camera=EXTERNAL_CAMERA,
        wrist_camera=WRIST_CAMERA,
    ),
    Embodiment(
        name="kinova3",
        arm="Kinova3",
        num_joints=7,
        gripper=ROBOTIQ85_GRIPPER,
        alignment=FLIP_DIAGONAL,
        primary_camera=EXTERNAL_CAMERA,
        wrist_camera=WRIST_CAMERA,
    ),
    Embodiment(
        # A Panda arm with a Robotiq 2F-85 and the wrist camera moved 4 cm sideways, tilted 15 degrees.
        name="custom_panda",
        arm="Panda",
        num_joints=7,
        gripper=ROBOTIQ85_GRIPPER,
        alignment=FLIP_DIAGONAL,
        primary_camera=EXTERNAL_CAMERA,
        wrist_camera=CameraSpec(
            name="robot0_eye_in_hand", pos=(0.05, 0.04, 0.0), quat=turned(_EYE_IN_HAND_QUAT, (1.0, 0.0, 0.0), 15.0)
        ),
    ),
    Embodiment(
        name="jaco",
        arm="Jaco",
        num_joints=7,
        gripper=ROBOTIQ85_GRIPPER,
        alignment=FLIP_DIAGONAL,
        primary_camera=EXTERNAL_CAMERA,
        wrist_camera=WRIST_CAMERA,
    ),
    Embodiment(
        name="xarm7",
        arm="XArm7",
        num_joints=7,
        gripper=XARM_GRIPPER,
        alignment=FLIP_Y,
        primary_camera=EXTERNAL_CAMERA,
        # xArm7's hand frame is turned a half turn about z: mount the camera on the other side, turned back.
        wrist_camera=CameraSpec(
            name="robot0_eye_in_hand", pos=(-0.05, 0.0, 0.0), quat=turned(_EYE_IN_HAND_QUAT, (0.0, 0.0, 1.0), 180.0)
        ),
    ),
)

EMBODIMENTS: dict[str, Embodiment] = {e.name: e for e in _ENTRIES}
"""Every embodiment by name."""
TRAINING_ARMS = ("panda", "sawyer", "iiwa")
"""The arms the default dataset trains on."""
HELD_OUT_ARMS = ("ur5e", "kinova3")
"""The arms it holds out (zero-shot evaluation, fine-tuning); custom_panda, jaco and xarm7 are available besides
(the study profile holds out all five). The default of sim.held_out_embodiments and of the evaluation's
unseen_embodiments."""


def get_embodiment(name: str) -> Embodiment:
    if name not in EMBODIMENTS:
        raise ValueError(f"unknown embodiment {name!r}; known: {', '.join(EMBODIMENTS)}")
    return EMBODIMENTS[name]
