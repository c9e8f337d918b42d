"""Scripted expert geometry on hand-made observations (no simulation)."""

from __future__ import annotations

import numpy as np
import pytest

from lap.language_action.geometry import euler_to_matrix, matrix_to_euler

pytestmark = pytest.mark.sim

DOWN_Y = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])  # robosuite's grip site at the start pose (A^T)


def _obs(task: str, cube_yaw_deg: float = 0.0, target_xy: tuple[float, float] | None = None):
    from lap.sim.env import ObjectState, Observation

    cube_rot = euler_to_matrix(np.radians([0.0, 0.0, cube_yaw_deg]))
    objects = {"cube": ObjectState(pos=np.array([0.55, 0.0, -0.09]), rot=cube_rot, half_size=np.full(3, 0.02))}
    if target_xy is not None:
        objects["target"] = ObjectState(pos=np.array([*target_xy, -0.085]), rot=np.eye(3), half_size=np.full(3, 0.025))
    return Observation(
        image_primary=None, image_wrist=None, ee_pos=np.array([0.45, 0.0, 0.1]), ee_rot=DOWN_Y, gripper=1.0,
        joints=np.zeros(7), instruction="x", embodiment="panda", task=task, fps=10.0, step=0, objects=objects,
    )  # fmt: skip


def _yaw(R: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(R[1, 0], R[0, 0])))


def test_grasp_turns_the_least_onto_the_cube_faces():
    from lap.sim.experts import grasp_rotation

    obs = _obs("lift", cube_yaw_deg=30.0)
    R = grasp_rotation(obs.ee_rot, obs.objects["cube"])
    assert _yaw(R) == pytest.approx(120.0)  # start yaw 90 (x along base +y) turned by 30, not by -60
    assert R[2, 2] == pytest.approx(-1.0)  # still pointing down


def test_grasp_closes_across_a_near_neighbour():
    from lap.sim.experts import grasp_rotation

    # Green cube 9 cm in front (+x): the fingers (grip x axis) must close across x, i.e. along y.
    obs = _obs("stack", cube_yaw_deg=5.0, target_xy=(0.64, 0.0))
    R = grasp_rotation(obs.ee_rot, obs.objects["cube"], obs.objects["target"].pos)
    assert abs(R[0, 0]) < 0.2 and abs(R[1, 0]) > 0.98
    # Beside it (+y) instead: close along x.
    obs = _obs("stack", cube_yaw_deg=5.0, target_xy=(0.55, 0.09))
    R = grasp_rotation(obs.ee_rot, obs.objects["cube"], obs.objects["target"].pos)
    assert abs(R[0, 0]) > 0.98


def test_pick_plan_reaches_each_waypoint_in_order():
    from lap.sim.experts import plan_pick, sample_style

    obs = _obs("lift", cube_yaw_deg=10.0)
    style = sample_style(np.random.default_rng(0))
    plan = plan_pick(obs, style)
    cube = obs.objects["cube"].pos
    grasp = cube - [0, 0, style.grasp_dz]
    closing = np.flatnonzero(~plan.open)
    # Open until it stands at the grasp point, then closed; the last target is the lifted pose.
    np.testing.assert_allclose(plan.pos[closing[0] - 1], grasp, atol=1e-12)
    assert plan.open[: closing[0]].all() and not plan.open[closing[0] :].any()
    np.testing.assert_allclose(plan.pos[-1], grasp + [0, 0, style.lift_height], atol=1e-12)
    # Minimum-jerk moves: no step longer than 1.875x the average speed (its peak) / fps, plus rounding.
    step = np.linalg.norm(np.diff(plan.pos, axis=0), axis=1)
    assert step.max() <= 1.9 * style.speed / obs.fps
    np.testing.assert_allclose(matrix_to_euler(plan.rot[-1])[:2], matrix_to_euler(plan.rot[closing[0]])[:2])


def test_scripted_policy_chunks_are_deltas_from_the_observed_pose():
    from lap.sim.policies import ScriptedPolicy

    obs = _obs("lift")
    policy = ScriptedPolicy(horizon=16)
    policy.reset(3)
    chunk = policy(obs)
    pos, rot, grip = policy.targets(obs)
    assert chunk.shape == (16, 7) and chunk.dtype == np.float32
    np.testing.assert_allclose(chunk[:, :3], pos - obs.ee_pos, atol=1e-6)
    np.testing.assert_allclose(euler_to_matrix(chunk[:, 3:6].astype(np.float64)), obs.ee_rot.T @ rot, atol=1e-5)
    assert (chunk[:, 6] == grip).all()
    again = ScriptedPolicy(horizon=16)
    again.reset(3)
    np.testing.assert_array_equal(again(obs), chunk)  # deterministic for a seed
    assert not policy.finished(obs)


def test_wilson_interval_by_hand():
    from lap.sim.closed_loop import wilson_interval

    z2 = 1.96**2
    assert wilson_interval(0, 20) == pytest.approx((0.0, z2 / (20 + z2)))
    assert wilson_interval(20, 20) == pytest.approx((20 / (20 + z2), 1.0))
    lo, hi = wilson_interval(10, 20)
    assert lo == pytest.approx(1 - hi) and 0.29 < lo < 0.3


def test_the_blind_expert_plans_for_the_nominal_cube_whatever_the_scene_shows():
    """Its targets depend on nominal_objects only: moving the cube changes the expert's plan, not the blind one's."""
    import dataclasses

    from lap.sim.env import ObjectState
    from lap.sim.policies import BlindScriptedPolicy, ScriptedPolicy

    obs = _obs("lift")
    nominal = {"cube": ObjectState(pos=np.array([0.6, 0.05, -0.09]), rot=np.eye(3), half_size=np.full(3, 0.02))}
    moved = dataclasses.replace(
        obs, objects={"cube": dataclasses.replace(obs.objects["cube"], pos=np.array([0.5, -0.04, -0.09]))}
    )
    chunks = {}
    for name, scene in (("here", obs), ("moved", moved)):
        for policy in (ScriptedPolicy(), BlindScriptedPolicy()):
            policy.reset(3)
            chunks[name, type(policy).__name__] = policy(dataclasses.replace(scene, nominal_objects=nominal))
    assert not np.allclose(chunks["here", "ScriptedPolicy"], chunks["moved", "ScriptedPolicy"])
    np.testing.assert_array_equal(chunks["here", "BlindScriptedPolicy"], chunks["moved", "BlindScriptedPolicy"])
    # ... and it is the expert's plan for a scene whose cube is where the nominal one is.
    expert = ScriptedPolicy()
    expert.reset(3)
    np.testing.assert_array_equal(
        expert(dataclasses.replace(obs, objects=nominal)), chunks["here", "BlindScriptedPolicy"]
    )


def test_demonstrator_noise_is_a_seeded_process_of_the_configured_size():
    from lap.sim.config import DemoNoiseConfig
    from lap.sim.noise import perturbation

    assert not DemoNoiseConfig().enabled and DemoNoiseConfig(rotation_deg=1.0).enabled
    noise = DemoNoiseConfig(translation_m=0.01, rotation_deg=3.0, correlation_s=0.5)
    perturb, again = perturbation(noise, 7, 10.0, 4000), perturbation(noise, 7, 10.0, 4000)
    sent = [perturb(t, np.zeros(3), np.eye(3)) for t in range(4000)]
    offsets = np.array([pos for pos, _ in sent])
    assert np.allclose(offsets.std(axis=0), 0.01, rtol=0.2)  # the stationary std per axis
    angles = np.degrees([np.arccos(np.clip((np.trace(rot) - 1) / 2, -1, 1)) for _, rot in sent])
    assert 3.0 < np.sqrt(np.mean(angles**2)) < 7.0  # three axes of 3 degrees: ~5.2 degrees of rotation
    lag1 = np.corrcoef(offsets[1:, 0], offsets[:-1, 0])[0, 1]
    assert abs(lag1 - np.exp(-1 / (10.0 * 0.5))) < 0.05  # smooth: the OU correlation over one step
    assert np.array_equal(again(123, np.zeros(3), np.eye(3))[0], offsets[123])  # drawn from the episode seed
