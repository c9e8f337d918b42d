"""Joint execution in the simulator (SimEnv execution "joint": robosuite's JOINT_POSITION controller on joint targets
that lap.serve.ik solves from the end-effector targets), and the OSC default left as it was."""

from __future__ import annotations

import numpy as np
import pydantic
import pytest

pytestmark = pytest.mark.sim

OSC_MAIN = {  # the scripted expert on panda/lift, 4 actions per query, 10 s: main's a99a733 before joint execution
    0: (True, 46, [0.6106208329289712, 0.009068767563090328, -0.06001783313787801]),
    1: (True, 37, [0.5370254562260477, 0.018049917946222502, -0.05862974407352972]),
}
FAR_TILTED = ((0.70, 0.0, -0.08), (40.0, 0.0, 0.0))
"""A target past the Panda's reach: the far edge of the table box, low, the gripper tilted 40 degrees (x, y, z
Euler angles from the start rotation), as the policy's targets after a missed grasp."""


def _env(execution: str, arm: str = "panda"):
    from lap.serve.ik import sim_arm
    from lap.sim.embodiments import EMBODIMENTS
    from lap.sim.env import SimEnv
    from lap.sim.tasks import TASKS

    ik = sim_arm if execution == "joint" else None
    return SimEnv(EMBODIMENTS[arm], TASKS["lift"], render=False, execution=execution, ik=ik)


def _trial(env, seed: int, *, track: bool = False):
    from lap.sim.closed_loop import run_trial
    from lap.sim.policies import ScriptedPolicy

    return run_trial(env, ScriptedPolicy(), seed=seed, actions_per_query=4, time_limit_s=10.0, track=track)


@pytest.mark.parametrize("arm, num_joints", [("panda", 7), ("ur5e", 6)])
def test_the_scripted_expert_lifts_the_cube_in_joint_execution_and_tracks_its_path(arm, num_joints):
    with _env("joint", arm) as env:
        outcome = _trial(env, 0)
        assert env.arm is not None and env.arm.num_joints == num_joints
    assert outcome.success
    t = outcome.tracking
    assert t is not None and t.steps == outcome.steps
    assert t.position_rms_mm <= 5.0 and t.position_max_mm <= 15.0, t
    assert t.ik_position_max_mm is not None and t.ik_position_max_mm < 1.0  # the IK's tolerance is 0.5 mm
    assert t.reached_steps == t.steps and t.reached_position_rms_mm == pytest.approx(t.position_rms_mm)


def test_osc_execution_gives_mains_outcomes_with_and_without_tracking():
    with _env("osc") as env:
        for seed, (success, steps, ee_pos) in OSC_MAIN.items():
            for track in (False, True):  # tracking only reads the state
                outcome = _trial(env, seed, track=track)
                assert (outcome.success, outcome.steps) == (success, steps)
                np.testing.assert_allclose(env.ee_pose()[0], ee_pos, rtol=0, atol=1e-9)
                assert (outcome.tracking is not None) == track


def test_tracking_separates_the_steps_whose_target_the_ik_reached():
    from lap.sim.closed_loop import Tracking, tracking_summary

    t = Tracking.from_errors([0.001, 0.003, 0.05], [0.0, 0.0, 0.0], [0.0002, 0.0004, 0.04])
    assert (t.steps, t.reached_steps) == (3, 2)
    assert t.position_max_mm == pytest.approx(50.0) and t.reached_position_max_mm == pytest.approx(3.0)
    assert t.reached_position_rms_mm == pytest.approx(np.sqrt((1 + 9) / 2))
    assert t.ik_position_max_mm == pytest.approx(40.0)
    assert Tracking.from_errors([0.002], [0.0], []).reached_steps is None  # osc: no IK
    # free: no contact after the step nor after the one before
    touch = Tracking.from_errors([0.001, 0.02, 0.03, 0.002], [0.0] * 4, [0.0] * 4, [False, True, False, False])
    assert (touch.free_steps, touch.free_position_max_mm) == (2, pytest.approx(2.0))

    class _Outcome:
        tracking = t

    pooled = tracking_summary([_Outcome(), _Outcome()])
    assert (pooled["steps"], pooled["reached_steps"]) == (6, 4)
    assert pooled["reached_position_rms_mm"] == pytest.approx(t.reached_position_rms_mm)
    assert "joint_path_rms_mm" not in pooled and t.joint_path_rms_mm is None


def test_tracking_of_the_joint_path_is_the_controllers_part():
    from lap.sim.closed_loop import Tracking, tracking_summary

    # an unreachable target (50 mm IK residual) the controller followed to within 1 mm of the joint target's pose
    t = Tracking.from_errors([0.001, 0.05], [0.0, 0.0], [0.0002, 0.049], None, [0.001, 0.001])
    assert t.position_max_mm == pytest.approx(50.0)
    assert (t.joint_path_rms_mm, t.joint_path_max_mm) == (pytest.approx(1.0), pytest.approx(1.0))

    class _Outcome:
        tracking = t

    pooled = tracking_summary([_Outcome()] * 2)
    assert (pooled["joint_path_rms_mm"], pooled["joint_path_max_mm"]) == (pytest.approx(1.0), pytest.approx(1.0))


def test_the_joint_controller_config_and_its_errors():
    from lap.sim.embodiments import EMBODIMENTS
    from lap.sim.env import JOINT_KP, controller_config

    arm = controller_config(EMBODIMENTS["ur5e"], "joint")["body_parts"]["right"]
    assert (arm["type"], arm["input_type"], arm["kp"]) == ("JOINT_POSITION", "absolute", JOINT_KP)
    assert arm["interpolation"] is None  # robosuite's "linear" is no ramp (the interpolation test below)
    assert controller_config(EMBODIMENTS["ur5e"])["body_parts"]["right"]["type"] == "OSC_POSE"
    with pytest.raises(ValueError, match="execution must be one of osc, joint"):
        controller_config(EMBODIMENTS["panda"], "ik")


def test_closed_loop_configs_take_osc_or_joint_only():
    from lap.config import ClosedLoopEvalConfig
    from lap.sim.config import ClosedLoopConfig

    assert ClosedLoopConfig().execution == "osc"
    assert ClosedLoopEvalConfig().trials.execution == "osc"
    assert ClosedLoopConfig(execution="joint").execution == "joint"
    with pytest.raises(pydantic.ValidationError, match="execution"):
        ClosedLoopConfig(execution="ik")


def test_joint_execution_needs_an_ik_solver():
    from lap.sim.embodiments import EMBODIMENTS
    from lap.sim.env import SimEnv
    from lap.sim.tasks import TASKS

    with pytest.raises(ValueError, match="execution 'joint' needs an IK solver"):
        SimEnv(EMBODIMENTS["panda"], TASKS["lift"], render=False, execution="joint")


def test_step_joints_needs_joint_execution():
    with _env("osc") as env:
        env.reset(0)
        with pytest.raises(ValueError, match="step_joints needs execution 'joint'"):
            env.step_joints(np.zeros(7), True)


def test_the_table_box_keeps_the_grip_site_off_the_table_and_holds_every_start():
    env = _env("osc")
    try:
        low, high = env.table_workspace(0.015, 0.08, 1.5)
        for seed in range(3):
            obs = env.reset(seed)
            cube = env.objects()["cube"]
            bottom = cube.pos[2] - cube.half_size[2]  # placed a few mm above the table top at reset
            assert 0.0 <= bottom - (low[2] - 0.015) < 0.006
            assert low[2] < cube.pos[2]  # a grasp at the cube's centre stays inside
            assert np.all(cube.pos[:2] > np.array(low[:2]) + 0.07) and np.all(cube.pos[:2] < np.array(high[:2]) - 0.07)
            assert np.all(obs.ee_pos > np.array(low)) and np.all(obs.ee_pos < np.array(high))  # the start pose
        assert high[2] == 1.5
    finally:
        env.close()


def test_robosuites_linear_interpolation_holds_the_previous_joint_target_for_most_of_the_period():
    """Why the joint controller runs without robosuite's interpolation (lap.sim.env.controller_config): robosuite
    1.5.2's LinearInterpolator never advances its start (step i gives start + (goal - start) / (N - i)), so the
    target stays near the previous one and jumps to the new one in the period's last steps, just before the end
    of the period, where the tracking is measured."""
    from robosuite.utils.traj_utils import LinearInterpolator

    ramp = LinearInterpolator(ndim=1, controller_freq=500, policy_freq=10, ramp_ratio=1.0)
    ramp.set_states(dim=1)
    ramp.set_goal(np.zeros(1))
    ramp.set_goal(np.ones(1))
    path = [float(ramp.get_interpolated_goal()[0]) for _ in range(50)]
    assert path[24] < 0.05 and path[44] < 0.2 and path[-1] == 1.0  # a linear ramp: 0.5, 0.9, 1


def test_the_sim_ik_gives_up_orientation_before_position_on_an_unreachable_target():
    from lap.language_action.geometry import euler_to_matrix
    from lap.serve.ik import SIM_ORIENTATION_COST, sim_arm

    with _env("joint") as env:
        obs = env.reset(0)
        q0 = env.arm.clip_start(env.joints())
        pos_H3 = np.tile(FAR_TILTED[0], (10, 1))
        rot_H33 = np.tile(obs.ee_rot @ euler_to_matrix(np.radians(FAR_TILTED[1]), "xyz"), (10, 1, 1))
        position_first = env.arm.solve(q0, pos_H3, rot_H33)
        even = sim_arm(env, orientation_cost=1.0).solve(q0, pos_H3, rot_H33)
        assert env.arm.cfg.orientation_cost == SIM_ORIENTATION_COST
    assert even.position_error_m_H[-1] > 0.05  # out of the Panda's reach with that orientation: 72 mm
    assert position_first.position_error_m_H[-1] < 0.25 * even.position_error_m_H[-1]  # 12 mm, 15 degrees off
    assert position_first.rotation_error_rad_H[-1] > even.rotation_error_rad_H[-1]
