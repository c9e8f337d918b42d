"""Slow: the scripted expert through `lap sim eval` on every catalog embodiment, a random policy, and the
catalog's gripper calibration."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from lap.cli import main as lap_main
from lap.sim.embodiments import EMBODIMENTS
from lap.sim.tasks import TASKS

pytestmark = [pytest.mark.sim, pytest.mark.slow]


def _eval(tmp_path, policy: str, embodiment: str, trials: int = 20) -> dict[str, float]:
    params, out = tmp_path / "params.yaml", tmp_path / f"{policy}_{embodiment}.json"
    params.write_text(json.dumps({"sim": {"tasks": list(TASKS)}}) + "\n")  # every task (the default records lift)
    args = ["sim", "eval", "--policy", policy, "--embodiment", embodiment, "--trials", str(trials), "--no-render",
            "--json", str(out), "--params", str(params)]  # fmt: skip
    result = CliRunner().invoke(lap_main, args)
    assert result.exit_code == 0, result.output
    rows = json.loads(out.read_text())
    assert {r["task"] for r in rows} == set(TASKS) and all(len(r["trials"]) == trials for r in rows)
    return {r["task"]: r["success_rate"] for r in rows}


@pytest.mark.parametrize("embodiment", list(EMBODIMENTS))
def test_scripted_expert_succeeds_on_every_embodiment(tmp_path, embodiment):
    rates = _eval(tmp_path, "scripted", embodiment)
    assert all(rate >= 0.9 for rate in rates.values()), rates


@pytest.mark.parametrize("embodiment", ["panda", "ur5e"])
def test_random_policy_rarely_succeeds(tmp_path, embodiment):
    rates = _eval(tmp_path, "random", embodiment)
    assert all(rate <= 0.05 for rate in rates.values()), rates


@pytest.mark.parametrize("embodiment", list(EMBODIMENTS))
def test_gripper_calibration_matches_the_simulator(embodiment):
    from lap.sim.env import SimEnv

    with SimEnv(EMBODIMENTS[embodiment], TASKS["lift"], render=False) as env:
        obs = env.reset(0)
        lifted = obs.ee_pos + [0.0, 0.0, 0.08]  # clear of the cube
        for _ in range(20):
            env.step(lifted, obs.ee_rot, True)
        assert env.gripper_opening() > 0.95
        for _ in range(25):
            env.step(lifted, obs.ee_rot, False)
        assert env.gripper_opening() < 0.08
