"""sim.recording and evaluate.closed_loop.embodiment_fps: off by default, and the validators refuse a rate that does
not divide the physics, a convention outside the closed list, an arm that is not recorded or evaluated, and a
closed loop at another rate than the arm was recorded at, naming the key path."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from lap import config
from lap.data.conventions import ACTION_CONVENTION, ACTION_CONVENTIONS
from lap.language_action.geometry import axis_angle_to_matrix
from lap.sim.conventions import native_action
from lap.sim.env import command_vector


def _params(recording=None, embodiment_fps=None) -> config.Params:
    raw = {"sim": {"recording": recording or {}}, "evaluate": {"closed_loop": {"embodiment_fps": embodiment_fps or {}}}}
    return config.validate_params(raw)


def test_default_is_off():
    p = config.load_params("params.yaml")
    assert p.sim.recording == {} and p.evaluate.closed_loop.embodiment_fps == {}
    assert {p.sim.fps_of(a) for a in p.sim.training_embodiments} == {p.sim.fps}
    assert {p.sim.convention_of(a) for a in p.sim.held_out_embodiments} == {ACTION_CONVENTION}


def test_a_rate_and_convention_per_arm_validate_and_the_closed_loop_follows():
    p = _params(
        {"ur5e": {"fps": 20, "action_convention": "ee_delta_ee"}, "panda": {"fps": 5}}, {"ur5e": 20, "panda": 5}
    )
    assert (p.sim.fps_of("ur5e"), p.sim.convention_of("ur5e")) == (20, "ee_delta_ee")
    assert (p.sim.fps_of("panda"), p.sim.convention_of("panda")) == (5, ACTION_CONVENTION)
    assert p.sim.fps_of("sawyer") == 10 and p.evaluate.closed_loop.fps_of("ur5e") == 20


@pytest.mark.parametrize(
    ("recording", "embodiment_fps", "message"),
    [
        ({"panda": {"fps": 30}}, None, "sim.recording.panda.fps: fps must divide 500"),
        ({"panda": {"action_convention": "joint_delta"}}, None, "unknown convention 'joint_delta'; known: ee_absolute"),
        ({"nope": {"fps": 20}}, None, "sim.recording.nope: 'nope' is not recorded"),
        (None, {"panda": 30}, "embodiment_fps.panda: fps must divide 500"),
        (None, {"jaco": 20}, "embodiment_fps.jaco: 'jaco' is not evaluated"),
        ({"ur5e": {"fps": 20}}, None, "evaluate.closed_loop.embodiment_fps.ur5e (10) must equal the rate sim records"),
        (None, {"ur5e": 20}, "evaluate.closed_loop.embodiment_fps.ur5e (20) must equal the rate sim records it at (10"),
    ],
)
def test_bad_rates_conventions_and_arms_are_refused_naming_the_key(recording, embodiment_fps, message):
    with pytest.raises(config.ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        _params(recording, embodiment_fps)


def test_native_actions_keep_the_command_in_the_default_and_re_express_it_otherwise():
    rng = np.random.default_rng(0)
    pos, rot = rng.normal(size=3), axis_angle_to_matrix(rng.normal(size=3))
    p_t, R_t = rng.normal(size=3), axis_angle_to_matrix(rng.normal(size=3))
    command = command_vector(pos, rot, gripper_open=False)
    assert native_action(ACTION_CONVENTION, command, p_t, R_t) is command
    delta_ee = native_action("ee_delta_ee", command, p_t, R_t)
    np.testing.assert_allclose(p_t + R_t @ delta_ee[:3], command[:3], atol=1e-5)
    np.testing.assert_allclose(R_t @ axis_angle_to_matrix(delta_ee[3:6].astype(float)), rot, atol=1e-5)
    delta_base = native_action("ee_delta_base", command, p_t, R_t)
    np.testing.assert_allclose(p_t + delta_base[:3], command[:3], atol=1e-5)
    assert native_action("ee_absolute_base_grip01", command, p_t, R_t)[6] == 1.0  # closed: 1
    with pytest.raises(ValueError, match=f"known: {', '.join(ACTION_CONVENTIONS)}"):
        native_action("nope", command, p_t, R_t)


def test_a_closed_loop_block_runs_at_its_embodiments_own_rate(monkeypatch):
    import lap.sim.closed_loop as sim_loop
    from lap.eval import closed_loop

    rates = {}

    def evaluate(policy, embodiment, task, trials, *, fps, **_):
        rates[embodiment.name] = fps
        return SimpleNamespace(outcomes=())

    monkeypatch.setattr(closed_loop, "_sim_policy", lambda *_: None)
    monkeypatch.setattr(sim_loop, "evaluate", evaluate)
    cfg = _params({"ur5e": {"fps": 25}}, {"ur5e": 25}).evaluate.closed_loop
    for block in closed_loop.plan_blocks("expert", None, cfg, num_trials=1):
        closed_loop.run_block(block, policy=object())
    assert rates == {"panda": 10, "sawyer": 10, "iiwa": 10, "ur5e": 25, "kinova3": 10}
