"""Joint-space serving end to end on loopback with a tiny LAP model: a client sends an SO-101-like arm's joint
state and gets joint-position targets [H, J] within the joint ranges and per-step velocity limits, the same as the
in-process policy; a request with the end-effector state only is a bad request naming the missing key."""

from __future__ import annotations

import numpy as np
import pytest

from lap.serve.client import PolicyClient
from lap.serve.ik import chunk_targets
from lap.serve.protocol import ServeError
from lap.serve.request import example_request
from tests.helpers.robot_models import SO101_JOINTS, SO101_TOOL, write_so101
from tests.helpers.serve import running, serve_config, tiny_policy

pytest.importorskip("mink")
pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)
HOME = np.array([0.1, -0.4, 0.8, 0.6, 0.2], dtype=np.float32)


@pytest.fixture(scope="module")
def cfg(tmp_path_factory):
    urdf = write_so101(tmp_path_factory.mktemp("so101") / "so101.urdf")
    robot = {"model": str(urdf), "end_effector": SO101_TOOL, "joints": list(SO101_JOINTS), "fps": 30.0,
             "max_joint_velocity": [3.0] * 5}  # fmt: skip
    return serve_config(robot=robot, warmup=True)  # warm-up: the example request of a joint-space server


@pytest.fixture(scope="module")
def policy(cfg):
    return tiny_policy(cfg)


def joint_request(metadata, q_J=HOME, seed=0):
    request = example_request({**metadata, "image_size": 80}, seed=seed)
    request["observation"]["joint_position"] = q_J
    request["observation"].pop("state")
    return request


def test_a_client_sends_joint_state_and_gets_joint_targets_within_limits(policy, cfg):
    with running(policy, cfg) as server, PolicyClient(server.url) as client:
        md = client.metadata
        assert md["action_space"] == "joint" and md["robot"]["joints"] == list(SO101_JOINTS)
        lower, upper, max_step = (np.array(md["robot"][k]) for k in ("lower", "upper", "max_step"))
        for seed in (0, 1):
            served = client.infer(joint_request(md, seed=seed))
            q_HJ = served["actions"]
            assert q_HJ.shape == (16, 5) and q_HJ.dtype == np.float32
            assert (q_HJ >= lower - 1e-6).all() and (q_HJ <= upper + 1e-6).all()
            steps = np.abs(np.diff(np.concatenate([HOME[None], q_HJ]), axis=0))
            assert (steps <= max_step + 1e-5).all()
            assert served["ee_actions"].shape == (16, 7) and served["gripper"].shape == (16,)
            assert set(served["ik"]) == {"position_error_max_mm", "rotation_error_max_deg", "solve_ms", "iterations"}
            assert {"joint_position", "joint_velocity"} <= set(served["safety"])
            np.testing.assert_array_equal(q_HJ, policy.infer(joint_request(md, seed=seed))["actions"])
        with pytest.raises(ServeError, match="missing key 'joint_position'"):
            client.infer(example_request({"image_size": 80}))


def test_the_joint_targets_reach_the_served_end_effector_chunk(policy):
    """A tiny random model's chunk may leave the arm's reach; where the step limits allow, IK follows it: the
    solved joints' end-effector poses equal the served chunk's targets up to the reported error."""
    md = policy.metadata
    served = policy.infer(joint_request(md))
    arm = policy.arm
    state = arm.state(HOME.astype(np.float64), 1.0)
    pos_H3, _ = chunk_targets(served["ee_actions"].astype(np.float64), state)
    reached = np.array([arm.forward(q)[0] for q in served["actions"].astype(np.float64)])
    error_mm = np.linalg.norm(reached - pos_H3, axis=1).max() * 1000
    assert error_mm == pytest.approx(served["ik"]["position_error_max_mm"], abs=0.05)
