"""One synthetic raw episode per standardization-table entry, written by hand in that dataset's own layout.

Every episode encodes the same canonical motion (base frame, gripper pointing down): over 6 steps the
end effector moves +5 cm x, -3 cm y, +2 cm z and yaws +10 degrees, and the gripper closes at step 3.
Each builder writes the raw values the way the dataset stores them (its axes, rotation format, units
and gripper polarity, from the dataset's documentation as summarized in docs/data.md), independently
of the table, so a wrong sign or axis in the table fails the test.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from lap.data.readers.raw import RawEpisode

T = 6
P0 = np.array([0.5, 0.1, 0.3])
V = np.array([0.01, -0.006, 0.004])
POS = P0 + np.arange(T)[:, None] * V  # canonical [T, 3]
ROT = Rotation.from_euler("z", 2.0 * np.arange(T)[:, None], degrees=True) * Rotation.from_euler("x", 180, degrees=True)
GRIPPER = np.array([1.0, 1, 1, 0, 0, 0])  # canonical: open, then closed from step 3
CLOSED = 1 - GRIPPER
CLOSE_CMD = np.array([0.0, 0, 0, 1, 0, 0])  # relative command: +1 close at step 3
EXPECTED_BASE = "move forward 5 cm, move up 2 cm, move right 3 cm, rotate counterclockwise 10 degrees, close gripper"


def _rot(C: np.ndarray | None = None) -> Rotation:
    """Raw rotations for a dataset whose base axes are C^T of ours (canonical R = C R_raw C^T)."""
    return ROT if C is None else Rotation.from_matrix(C.T @ ROT.as_matrix() @ C)


def _pos(C: np.ndarray | None = None) -> np.ndarray:
    return POS if C is None else POS @ C  # p_raw = C^T p, row-wise


def _mat_colmajor(C=None) -> np.ndarray:
    M = np.zeros((T, 4, 4))
    M[:, :3, :3], M[:, :3, 3], M[:, 3, 3] = _rot(C).as_matrix(), _pos(C), 1.0
    return np.stack([m.flatten(order="F") for m in M])  # column-major flattening, as the datasets store it


def f32(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float32)


def images(value: int) -> np.ndarray:
    return np.full((T, 8, 10, 3), value, dtype=np.uint8)


def wrist() -> np.ndarray:
    """A marker at the top-left pixel: after a 180-degree rotation it is at the bottom-right."""
    out = np.zeros((T, 8, 10, 3), dtype=np.uint8)
    out[:, 0, 0] = 255
    return out


def texts(text: str) -> np.ndarray:
    return np.array([text] * T, dtype=object)


def raw(name: str, steps: dict, metadata: dict | None = None) -> RawEpisode:
    return RawEpisode(
        metadata=metadata or {}, steps=steps, source=f"/data/{name}/{name}-train.tfrecord-00000-of-00001:0"
    )


def _concat(*parts) -> np.ndarray:
    return np.concatenate([np.asarray(p, dtype=np.float64).reshape(T, -1) for p in parts], axis=1)


# Hand-typed from the reference's descriptions (not imported from the table).
BC_Z_AXES = np.array([[0.0, -1, 0], [-1, 0, 0], [0, 0, -1]])  # x' = -y, y' = -x, z' = -z
JACO_AXES = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # x' = -y, y' = x, z' = z


def fractal20220817_data() -> RawEpisode:
    return raw("fractal", {
        "observation/base_pose_tool_reached": f32(_concat(POS, ROT.as_quat())),  # xyz + quaternion xyzw
        "action/gripper_closedness_action": f32(CLOSE_CMD[:, None]),  # +1 close, -1 open, 0 hold
        "observation/gripper_closed": f32(CLOSED[:, None]),
        "observation/image": images(10),
        "observation/natural_language_instruction": texts("pick coke can"),
    })  # fmt: skip


def bridge_v2_oxe() -> RawEpisode:
    # A first step with no relation to the motion: the reference drops it.
    state = _concat(POS, ROT.as_euler("xyz"), GRIPPER)
    state = np.concatenate([np.full((1, 7), 0.123), state])
    episode = raw("bridge", {
        "observation/state": f32(state),  # xyz, extrinsic-xyz rpy, gripper (1 = open)
        "action/open_gripper": np.concatenate([[False], GRIPPER > 0.5]),
        "observation/image": np.concatenate([images(99)[:1], images(10)]),
        "observation/natural_language_instruction": np.array(["put the spoon in the pot"] * (T + 1), dtype=object),
    })  # fmt: skip
    return episode


def bc_z() -> RawEpisode:
    target_close = np.zeros((T, 10))
    target_close[:, 0] = CLOSED  # 10 future steps of "close" (1 = close); the first is now
    return raw("bc_z", {
        "observation/present/xyz": f32(_pos(BC_Z_AXES)),
        "observation/present/axis_angle": f32(_rot(BC_Z_AXES).as_rotvec()),
        "observation/present/sensed_close": f32(np.where(GRIPPER > 0.5, 0.2, 1.0)[:, None]),  # ~0.2 open, 1 closed
        "action/future/target_close": f32(target_close),
        "observation/image": images(10),
        "observation/natural_language_instruction": texts("place the sponge in the bowl"),
    })  # fmt: skip


def taco_play() -> RawEpisode:
    robot_obs = _concat(POS, ROT.as_euler("xyz"), np.where(GRIPPER > 0.5, 0.085, 0.0), np.zeros((T, 7)), GRIPPER)
    rel = np.zeros((T, 7))
    rel[:, 6] = np.where(GRIPPER > 0.5, 1.0, -1.0)  # +1 open, -1 close (reference: (a + 1) / 2)
    return raw("taco_play", {
        "observation/robot_obs": f32(robot_obs),
        "action/rel_actions_world": f32(rel),
        "observation/rgb_static": images(10),
        "observation/rgb_gripper": wrist(),
        "observation/natural_language_instruction": texts("push the red block"),
    })  # fmt: skip


def jaco_play() -> RawEpisode:
    # The reference reads [0:3] position, [3:6] extrinsic-xyz Euler, [6] gripper (see docs/data.md).
    pos = _concat(_pos(JACO_AXES), _rot(JACO_AXES).as_euler("xyz"), np.where(GRIPPER > 0.5, 0.25, 0.0))
    return raw("jaco_play", {
        "observation/end_effector_cartesian_pos": f32(pos),
        "action/gripper_closedness_action": f32(CLOSE_CMD[:, None]),
        "observation/image": images(10),
        "observation/image_wrist": wrist(),
        "observation/natural_language_instruction": texts("pick up the milk dairy"),
    })  # fmt: skip


def furniture_bench_dataset_converted_externally_to_rlds() -> RawEpisode:
    state = _concat(POS, ROT.as_quat(), np.zeros((T, 27)), np.where(GRIPPER > 0.5, 0.08, 0.0))  # 35
    action = np.zeros((T, 8))
    action[:, -1] = np.where(GRIPPER > 0.5, -1.0, 1.0)  # +1 close
    return raw("furniture", {
        "observation/state": f32(state),
        "action": f32(action),
        "observation/image": images(10),
        "observation/wrist_image": wrist(),
        "language_instruction": texts("insert the leg"),
    })  # fmt: skip


def _franka_osc(name: str, state: np.ndarray, extra: dict, language: str = "put the bowl in the drawer") -> RawEpisode:
    action = np.zeros((T, 7))
    action[:, -1] = np.where(GRIPPER > 0.5, -1.0, 1.0)  # -1 open, +1 close
    return raw(name, {
        "observation/state": f32(state), "action": f32(action), "observation/image": images(10),
        "observation/wrist_image": wrist(), "language_instruction": texts(language), **extra,
    })  # fmt: skip


def _width() -> np.ndarray:
    return np.where(GRIPPER > 0.5, 0.08, 0.0)  # Franka finger width, ~0.079 m fully open


def utaustin_mutex() -> RawEpisode:
    return _franka_osc("mutex", _concat(np.zeros((T, 7)), _width(), _mat_colmajor()), {})  # 7 joints, width, EE matrix


def austin_buds_dataset_converted_externally_to_rlds() -> RawEpisode:
    return _franka_osc("buds", _concat(np.zeros((T, 7)), _width(), _mat_colmajor()), {}, language="")  # no language


def austin_sailor_dataset_converted_externally_to_rlds() -> RawEpisode:
    state = _concat(POS, ROT.as_quat(), _width())  # ee pos, quat, gripper
    return _franka_osc("sailor", state, {"observation/state_ee": f32(_mat_colmajor())})


def austin_sirius_dataset_converted_externally_to_rlds() -> RawEpisode:
    state = _concat(np.zeros((T, 7)), _width())  # 7 joints + gripper
    return _franka_osc("sirius", state, {"observation/state_ee": f32(_mat_colmajor())})


def berkeley_fanuc_manipulation() -> RawEpisode:
    state = _concat(np.zeros((T, 6)), CLOSED, np.zeros((T, 6)))  # 6 joints, gripper (1 = closed), 6 joint vel
    return raw("fanuc", {
        "observation/end_effector_state": f32(_concat(POS, ROT.as_quat())),
        "observation/state": f32(state),
        "observation/image": images(10),
        "observation/wrist_image": wrist(),
        "language_instruction": texts("open the door"),
    })  # fmt: skip


def fmb() -> RawEpisode:
    action = np.zeros((T, 7))
    action[:, -1] = CLOSED  # reference inverts it: raw 1 = closed
    return raw("fmb", {
        "observation/eef_pose": f32(_concat(POS, ROT.as_quat())),
        "action": f32(action),
        "observation/image_side_1": images(10),
        "observation/image_wrist_2": wrist(),
        "language_instruction": texts("insert the peg"),
    })  # fmt: skip


def berkeley_autolab_ur5() -> RawEpisode:
    robot_state = _concat(
        np.zeros((T, 6)), POS, ROT.as_quat(), CLOSED, np.zeros(T)
    )  # joints, xyz, quat, closed, blocked
    return raw("ur5", {
        "observation/robot_state": f32(robot_state),
        "action/gripper_closedness_action": f32(CLOSE_CMD),
        "observation/image": images(10),
        "observation/hand_image": wrist(),
        "observation/natural_language_instruction": texts("take the tiger out of the red bowl"),
    })  # fmt: skip


def viola() -> RawEpisode:
    return raw("viola", {
        "observation/ee_states": f32(_mat_colmajor()),
        "observation/gripper_states": f32(_width()[:, None]),
        "action/gripper_closedness_action": f32(np.where(GRIPPER > 0.5, -1.0, 1.0)),  # -1 open, +1 close
        "observation/agentview_rgb": images(10),
        "observation/eye_in_hand_rgb": wrist(),
        "observation/natural_language_instruction": texts("put the cup in the tray"),
    })  # fmt: skip


def droid() -> RawEpisode:
    meta = {
        "episode_metadata/file_path": "gs://droid/1.0.1/IRIS/success/2023-07-07/Fri_Jul__7_09:42:23_2023/trajectory.h5",
        "episode_metadata/recording_folderpath": "gs://droid/1.0.1/IRIS/success/2023-07-07/recordings/MP4",
    }
    closed = np.where(GRIPPER > 0.5, 0.02, 0.93)  # 0 = open, 1 = closed
    return raw("droid", {
        "observation/cartesian_position": _concat(POS, ROT.as_euler("xyz")),  # float64
        "observation/gripper_position": closed[:, None],
        "observation/joint_position": np.zeros((T, 7)),
        "action_dict/gripper_position": closed[:, None],
        "observation/exterior_image_1_left": images(10),
        "observation/exterior_image_2_left": images(20),
        "observation/wrist_image_left": wrist(),
        "language_instruction": texts(""),
        "language_instruction_2": texts("put the marker in the cup"),
        "language_instruction_3": texts("place the marker into the mug"),
    }, meta)  # fmt: skip


def _lerobot(name: str, steps: dict, task: str, fps: float = 15, side: dict | None = None) -> RawEpisode:
    meta = {"task": task, "episode_index": 0, "fps": fps, "robot_type": "franka"}
    if side is not None:
        meta["lap"] = side
    return RawEpisode(metadata=meta, steps=steps, source=f"/data/{name}:0")


def droid_lerobot() -> RawEpisode:
    closed = np.where(GRIPPER > 0.5, 0.02, 0.93)
    return _lerobot("droid_lerobot", {
        "observation.state.cartesian_position": _concat(POS, ROT.as_euler("xyz")),
        "observation.state.gripper_position": closed[:, None],
        "observation.state.joint_position": np.zeros((T, 7)),
        "action.gripper_position": closed[:, None],
        "is_episode_successful": np.ones((T, 1), dtype=bool),
        "observation.images.exterior_1_left": images(10),
        "observation.images.exterior_2_left": images(20),
        "observation.images.wrist_left": wrist(),
    }, "put the marker in the cup")  # fmt: skip


def molmoact_dataset() -> RawEpisode:
    action = np.zeros((T, 7))
    action[:, 6] = CLOSED  # reference inverts: raw 1 = closed
    return _lerobot("molmoact", {
        "state": f32(_concat(POS, ROT.as_euler("xyz"), CLOSED)),
        "action": f32(action),
        "first_view_image": images(10),
        "wrist_image": wrist(),
    }, "fold the towel")  # fmt: skip


def libero() -> RawEpisode:
    qpos = np.where(GRIPPER > 0.5, 0.041, 0.0)
    action = np.zeros((T, 7))
    action[:, 6] = np.where(GRIPPER > 0.5, -1.0, 1.0)  # -1 open, +1 close
    return raw("libero", {
        "observation/state": f32(_concat(POS, ROT.as_rotvec(), qpos, -qpos)),  # xyz, axis-angle, 2 finger qpos
        "observation/joint_state": f32(np.zeros((T, 7))),
        "action": f32(action),
        "observation/image": images(10),
        "observation/wrist_image": wrist(),
        "language_instruction": texts("put both the alphabet soup and the tomato sauce in the basket"),
    })  # fmt: skip


SIM_ALIGNMENT = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]


def sim() -> RawEpisode:
    action = np.zeros((T, 7), dtype=np.float32)
    action[:, 6] = np.where(GRIPPER > 0.5, -1.0, 1.0)  # robosuite: -1 open, +1 close
    side = {"embodiment": "panda", "task": "lift", "alignment": SIM_ALIGNMENT, "held_out": False, "source": "robosuite"}
    return _lerobot("sim", {
        "observation.state.ee_pos": POS.copy(),
        "observation.state.ee_quat": ROT.as_quat(),
        "observation.state.gripper": f32(GRIPPER[:, None]),
        "observation.state.joint_position": f32(np.zeros((T, 7))),
        "action": action,
        "observation.images.primary": images(10),
        "observation.images.wrist": wrist(),
    }, "pick up the red cube", fps=20, side=side)  # fmt: skip


BUILDERS = {
    f.__name__: f
    for f in (
        fractal20220817_data, bridge_v2_oxe, bc_z, taco_play, jaco_play,
        furniture_bench_dataset_converted_externally_to_rlds, utaustin_mutex, berkeley_fanuc_manipulation, fmb,
        berkeley_autolab_ur5, austin_buds_dataset_converted_externally_to_rlds,
        austin_sailor_dataset_converted_externally_to_rlds, austin_sirius_dataset_converted_externally_to_rlds,
        viola, droid, droid_lerobot, molmoact_dataset, libero, sim,
    )
}  # fmt: skip

# The end-effector-frame text: with A = 180 degrees about x and the gripper pointing down it equals the
# base text; jaco_play and berkeley_autolab_ur5 write the reference's translation overrides.
EXPECTED_EE = {
    "jaco_play": "move back 3 cm, move down 2 cm, move left 5 cm, rotate clockwise 10 degrees, close gripper",
    "berkeley_autolab_ur5": "move forward 3 cm, move up 2 cm, move left 5 cm, rotate counterclockwise 10 degrees, "
    "close gripper",
}
