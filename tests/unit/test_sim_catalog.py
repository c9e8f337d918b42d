"""The embodiment catalog: records, the alignment rule, and every entry built in robosuite."""

from __future__ import annotations

import numpy as np
import pytest

from lap.config import ConfigError, validate_params
from lap.language_action.geometry import FLIP_X, euler_to_matrix, quat_to_matrix, validate_rotation
from lap.sim.embodiments import (
    EMBODIMENTS,
    HELD_OUT_ARMS,
    TRAINING_ARMS,
    GripperSpec,
    alignment_rule,
    get_embodiment,
    look_at,
    signed_permutations,
)
from lap.sim.tasks import TASKS, get_task


def test_signed_permutations_are_the_24_axis_rotations():
    perms = signed_permutations()
    assert len(perms) == 24
    assert len({p.tobytes() for p in perms}) == 24
    for p in perms:
        validate_rotation(p)
        assert set(np.abs(p).sum(axis=0)) == {1.0}


def test_alignment_rule_by_hand():
    # A gripper pointing down with x forward: R_home = 180 deg about x, so A = R_home^T = FLIP_X.
    assert np.array_equal(alignment_rule(FLIP_X), FLIP_X)
    # robosuite's grip sites: x along base +y, z down; tilted 7 degrees as Panda's start pose is.
    R_home = euler_to_matrix(np.radians([7.0, 0.0, 0.0])) @ np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])
    A = alignment_rule(R_home)
    assert np.array_equal(A, [[0, 1, 0], [1, 0, 0], [0, 0, -1]])
    np.testing.assert_allclose(A.T @ R_home.T, np.eye(3), atol=0.13)  # = I up to the 7 degree tilt


def test_catalog_records():
    assert set(TRAINING_ARMS) | set(HELD_OUT_ARMS) | {"custom_panda", "jaco", "xarm7"} == set(EMBODIMENTS)
    assert not set(TRAINING_ARMS) & set(HELD_OUT_ARMS)
    for e in EMBODIMENTS.values():
        A = validate_rotation(e.alignment_matrix, name=f"{e.name} alignment")
        assert any(np.array_equal(A, p) for p in signed_permutations()), e.name
        assert e.num_joints in (6, 7)
        assert e.gripper.opening(e.gripper.q_open) == 1.0 and e.gripper.opening(e.gripper.q_closed) == 0.0
    custom, panda = get_embodiment("custom_panda"), get_embodiment("panda")
    assert custom.arm == panda.arm and custom.gripper != panda.gripper
    assert custom.wrist_camera != panda.wrist_camera
    with pytest.raises(ValueError, match="unknown embodiment 'pandaa'"):
        get_embodiment("pandaa")
    with pytest.raises(ValueError, match="unknown task"):
        get_task("push")


def test_gripper_opening_is_linear_and_clipped():
    spec = GripperSpec(model="X", joint="j", q_open=0.0, q_closed=0.8)  # closing increases q (Robotiq)
    assert spec.opening(0.2) == pytest.approx(0.75)
    assert spec.opening(-1.0) == 1.0 and spec.opening(2.0) == 0.0


def test_look_at_aims_the_camera():
    eye, target = np.array([0.5, -0.5, 1.4]), np.array([-0.2, 0.0, 0.9])
    R = quat_to_matrix(np.array(look_at(tuple(eye), tuple(target))), layout="wxyz")
    forward = (target - eye) / np.linalg.norm(target - eye)
    np.testing.assert_allclose(-R[:, 2], forward, atol=1e-12)  # MuJoCo cameras look along -z
    assert R[2, 1] > 0  # image up has world +z in it


def test_config_rejects_unknown_names_and_overlap():
    with pytest.raises(ConfigError, match="unknown embodiment 'robot9'"):
        validate_params({"sim": {"held_out_embodiments": ["robot9"]}})
    with pytest.raises(ConfigError, match="both training and held out"):
        validate_params({"sim": {"held_out_embodiments": ["panda"]}})
    with pytest.raises(ConfigError, match="fps must divide 500"):
        validate_params({"sim": {"fps": 30}})
    assert validate_params({}).sim.closed_loop.actions_per_query == 4  # re-plan every 4 actions (docs/experiments.md)


@pytest.mark.sim
@pytest.mark.parametrize("name", list(EMBODIMENTS))
def test_embodiment_builds_with_declared_frames(name):
    from lap.sim.env import SimEnv

    emb = EMBODIMENTS[name]
    with SimEnv(emb, TASKS["lift"], render=False) as env:
        obs = env.reset(seed=0)
        # A follows the rule from the start pose (joint noise of 0.02 rad does not change the nearest one).
        assert np.array_equal(alignment_rule(obs.ee_rot), emb.alignment_matrix)
        assert obs.joints.shape == (emb.num_joints,)
        assert 0.0 <= obs.gripper <= 1.0
        # The base frame is fixed (not on a moving link) and has +z up.
        base_pos, base_rot = env.base_pose()
        assert base_rot[2, 2] > 0.999
        env.step(obs.ee_pos + [0.0, 0.05, 0.0], obs.ee_rot, True)
        np.testing.assert_allclose(env.base_pose()[0], base_pos, atol=1e-9)
        # Upright wrist view at the start pose: base +x points up the image, the fingers sit below the centre.
        cam_pos, cam_rot = env.camera_pose(emb.wrist_camera)
        assert (cam_rot.T @ [1.0, 0.0, 0.0])[1] > 0.5, "base +x should point up the wrist image"
        tip = cam_rot.T @ (env.ee_pose()[0] - cam_pos)
        assert tip[2] < 0 and tip[1] < 0, "the grip site should be in front of the wrist camera, below its centre"
