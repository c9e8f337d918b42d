"""Inverse kinematics of joint-space serving (lap/serve/ik.py): along a smooth chunk, the forward kinematics of the
solved joints (computed independently, by lap.data.readers.kinematics) reach the targets within a millimetre on
robosuite's Panda and on an SO-101-like URDF; joint ranges and per-step velocity limits hold even for targets the
arm cannot reach; and the config and request errors name the field."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from lap.config import RobotConfig, ServeConfig, format_validation_error
from lap.data.entry import KinematicsSpec
from lap.data.readers.kinematics import build_chain, load_model
from lap.language_action.geometry import matrix_to_axis_angle, matrix_to_euler
from lap.serve.ik import Arm, chunk_targets
from lap.serve.protocol import RequestError
from lap.serve.request import example_request, parse_request
from tests.helpers.robot_models import SO101_JOINTS, SO101_TOOL, write_so101

pytest.importorskip("mink")
PANDA_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
PANDA_HOME = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
SO101_HOME = np.array([0.1, -0.4, 0.8, 0.6, 0.2])


def panda_xml() -> Path:
    robosuite = pytest.importorskip("robosuite")
    return Path(robosuite.__file__).parent / "models/assets/robots/panda/robot.xml"


@pytest.fixture(scope="module")
def panda() -> Arm:
    cfg = RobotConfig(model=str(panda_xml()), end_effector="right_hand", joints=PANDA_JOINTS, fps=20.0,
                      max_joint_velocity=(2.0,) * 7)  # fmt: skip
    return Arm(cfg)


def so101_arm(path: Path, mounted: bool = False) -> Arm:
    cfg = RobotConfig(model=str(write_so101(path, mounted)), end_effector=SO101_TOOL, joints=SO101_JOINTS, fps=30.0,
                      max_joint_velocity=(3.0,) * 5)  # fmt: skip
    return Arm(cfg)


@pytest.fixture(scope="module")
def so101(tmp_path_factory) -> Arm:
    return so101_arm(tmp_path_factory.mktemp("so101") / "so101.urdf")


@pytest.fixture(scope="module")
def so101_mounted(tmp_path_factory) -> Arm:
    """The base frame shifted and turned against the world: targets must be taken from base to world."""
    arm = so101_arm(tmp_path_factory.mktemp("so101") / "so101_mounted.urdf", mounted=True)
    assert np.abs(arm._base_pos).max() > 0.1
    return arm


def independent_fk(arm: Arm, q_HJ: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame poses [H, 3], [H, 3, 3] from the data readers' numpy chain, not from mujoco's data in Arm."""
    spec = KinematicsSpec(model=arm.cfg.model, keys=("q",), joints=arm.cfg.joints,
                          **{f"ee_{arm.ee_kind}": arm.cfg.end_effector})  # fmt: skip
    chain = build_chain(load_model(arm.cfg.model), spec)
    order = [arm.cfg.joints.index(j.name) for j in chain.joints]
    return chain.forward(q_HJ[:, order])


def smooth_joints(home: np.ndarray, sweep: np.ndarray, horizon: int = 16) -> np.ndarray:
    """[H, J]: a smooth joint path from home (a minimum-jerk-like ramp), so its poses are reachable."""
    s = np.linspace(0.0, 1.0, horizon + 1)[1:, None]
    return home + (3 * s**2 - 2 * s**3) * sweep


def tracking_errors(arm: Arm, q_HJ: np.ndarray, pos_H3: np.ndarray, rot_H33: np.ndarray) -> tuple[float, float]:
    """(max position error m, max rotation error rad) of the independent FK of q_HJ against the targets."""
    p_H3, R_H33 = independent_fk(arm, q_HJ)
    pos = np.linalg.norm(p_H3 - pos_H3, axis=1)
    rot = np.linalg.norm(matrix_to_axis_angle(np.swapaxes(rot_H33, 1, 2) @ R_H33), axis=-1)
    return float(pos.max()), float(rot.max())


def assert_within_limits(arm: Arm, q0_J: np.ndarray, q_HJ: np.ndarray) -> None:
    lim = arm.limits
    assert (q_HJ >= lim.lower - 1e-9).all() and (q_HJ <= lim.upper + 1e-9).all()
    steps = np.abs(np.diff(np.concatenate([q0_J[None], q_HJ]), axis=0))
    assert (steps <= lim.max_step * (1 + 1e-6)).all(), steps.max(axis=0)


@pytest.mark.parametrize("name, home, sweep", [
    ("panda", PANDA_HOME, np.array([0.4, 0.3, -0.3, 0.4, 0.3, -0.3, 0.5])),
    ("so101", SO101_HOME, np.array([0.5, 0.3, -0.4, 0.3, 0.6])),
    ("so101_mounted", SO101_HOME, np.array([0.5, 0.3, -0.4, 0.3, 0.6])),
])  # fmt: skip
def test_solved_joints_reach_a_smooth_chunk_within_a_millimetre(name, home, sweep, request):
    arm = request.getfixturevalue(name)
    pos_H3, rot_H33 = independent_fk(arm, smooth_joints(home, sweep))
    solution = arm.solve(home, pos_H3, rot_H33)
    pos_err, rot_err = tracking_errors(arm, solution.joints_HJ, pos_H3, rot_H33)
    assert pos_err < 1e-3 and np.degrees(rot_err) < 0.5, (pos_err, np.degrees(rot_err))
    np.testing.assert_allclose(solution.position_error_m_H.max(), pos_err, atol=1e-6)  # its own report agrees
    assert_within_limits(arm, home, solution.joints_HJ)


def test_forward_kinematics_agrees_with_the_data_readers(so101):
    q_HJ = smooth_joints(SO101_HOME, np.array([0.5, 0.3, -0.4, 0.3, 0.6]), horizon=4)
    p_H3, R_H33 = independent_fk(so101, q_HJ)
    for q, p, R in zip(q_HJ, p_H3, R_H33, strict=True):
        pos, rot = so101.forward(q)
        np.testing.assert_allclose(pos, p, atol=1e-9)
        np.testing.assert_allclose(rot, R, atol=1e-9)


def test_unreachable_and_fast_targets_stay_within_joint_and_velocity_limits(panda):
    pos, rot = panda.forward(PANDA_HOME)
    far_H3 = pos + np.linspace(0.0, 1.0, 8)[:, None] * np.array([0.0, 0.0, 1.5])  # 1.5 m up: beyond the reach
    solution = panda.solve(PANDA_HOME, far_H3, np.repeat(rot[None], 8, axis=0))
    assert_within_limits(panda, PANDA_HOME, solution.joints_HJ)
    assert solution.position_error_m_H[-1] > 0.3  # it could not get there, and says so
    # A joint near its upper limit asked to go past it: the targets stop at the limit.
    q0 = PANDA_HOME.copy()
    q0[3] = -0.1  # joint4's upper limit is -0.0698
    p_H3, R_H33 = independent_fk(panda, smooth_joints(q0, np.array([0, 0, 0, 0.5, 0, 0, 0])))
    solution = panda.solve(q0, p_H3, R_H33)
    assert_within_limits(panda, q0, solution.joints_HJ)
    assert solution.joints_HJ[:, 3].max() > panda.limits.upper[3] - 0.01


def test_chunk_targets_compose_the_cumulative_chunk_with_the_state(panda):
    state = panda.state(PANDA_HOME, 1.0)
    pos, rot = panda.forward(PANDA_HOME)
    q_HJ = smooth_joints(PANDA_HOME, np.full(7, 0.2), horizon=4)
    p_H3, R_H33 = independent_fk(panda, q_HJ)
    chunk_H7 = np.concatenate([p_H3 - pos, matrix_to_euler(rot.T @ R_H33, "xyz"), np.ones((4, 1))], axis=1)
    got_pos, got_rot = chunk_targets(chunk_H7, state)
    np.testing.assert_allclose(got_pos, p_H3, atol=1e-9)
    np.testing.assert_allclose(got_rot, R_H33, atol=1e-9)


def test_a_frozen_joint_is_not_moved_and_an_unknown_one_is_named(so101, tmp_path):
    assert so101.model.nq == 5  # the jaw joint of the URDF is not the solver's
    with pytest.raises(ValueError, match=r"serve.robot.joints: \['nope'\] not in"):
        Arm(so101.cfg.model_copy(update={"joints": (*SO101_JOINTS[:4], "nope")}))
    with pytest.raises(ValueError, match="serve.robot.end_effector: no site or body 'tcp'"):
        Arm(so101.cfg.model_copy(update={"end_effector": "tcp"}))


def test_robot_config_names_a_bad_velocity_list():
    robot = {"model": "a.urdf", "end_effector": "tool", "joints": ["a", "b"], "fps": 10.0, "max_joint_velocity": [1]}
    with pytest.raises(ValidationError) as info:
        ServeConfig.model_validate({"robot": robot})
    assert "robot.max_joint_velocity: expected one speed per joint (2: a, b), got 1" in format_validation_error(
        info.value
    )


def _joint_request(arm: Arm, q_J) -> dict:
    request = example_request({"image_size": 32, "robot": arm.metadata()})
    request["observation"]["joint_position"] = np.asarray(q_J, dtype=np.float32)
    return request


def test_a_joint_state_request_gets_its_state_by_forward_kinematics(so101):
    q = parse_request(_joint_request(so101, SO101_HOME), arm=so101)
    pos, rot = so101.forward(SO101_HOME)
    np.testing.assert_allclose(q.state[:3], pos, atol=1e-6)
    np.testing.assert_allclose(q.state[3:9], np.concatenate([rot[:, 0], rot[:, 1]]), atol=1e-6)
    assert q.state[9] == 1.0 and q.joint_position.shape == (5,)


def test_joint_state_errors_name_the_key(so101):
    request = _joint_request(so101, SO101_HOME)
    del request["observation"]["joint_position"]
    with pytest.raises(RequestError, match="missing key 'joint_position'"):
        parse_request(request, arm=so101)
    with pytest.raises(RequestError, match=r"joint_position: expected shape \[5\]"):
        parse_request(_joint_request(so101, SO101_HOME[:4]), arm=so101)
    far = SO101_HOME.copy()
    far[1] = 2.5
    with pytest.raises(RequestError, match="joint 'shoulder_lift' at 2.5000 is outside its range"):
        parse_request(_joint_request(so101, far), arm=so101)
    near = SO101_HOME.copy()
    near[1] = 1.76  # 0.01 past the limit: clipped, within joint_limit_tolerance
    assert parse_request(_joint_request(so101, near), arm=so101).joint_position[1] == pytest.approx(1.75)
