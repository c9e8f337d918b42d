"""Asynchronous chunk execution with an injected delay (lap/sim/async_run.py), with the scripted expert."""

from __future__ import annotations

import numpy as np
import pytest

from lap.sim.async_run import MODES, async_rollout, boundary_jerk
from lap.sim.closed_loop import rollout
from lap.sim.embodiments import EMBODIMENTS
from lap.sim.policies import ScriptedPolicy
from lap.sim.tasks import TASKS

pytestmark = pytest.mark.sim

MAX_STEPS = 60


@pytest.fixture(scope="module")
def env():
    from lap.sim.env import SimEnv

    with SimEnv(EMBODIMENTS["panda"], TASKS["lift"], render=False) as env:
        yield env


class Recording:
    """The scripted expert as an async chunk policy, keeping every rtc field it was sent."""

    def __init__(self) -> None:
        self.expert, self.fields = ScriptedPolicy(), []

    def reset(self, seed: int) -> None:
        self.expert.reset(seed)

    def __call__(self, obs, rtc):
        self.fields.append(rtc)
        return self.expert(obs)


def test_sync_mode_is_todays_rollout(env):
    policy = Recording()
    out = async_rollout(env, policy, seed=3, mode="sync", delay_steps=4, actions_per_query=4, max_steps=MAX_STEPS,
                        reset=policy.reset)  # fmt: skip
    expert = ScriptedPolicy()
    success, steps = rollout(env, expert, seed=3, actions_per_query=4, max_steps=MAX_STEPS)
    assert (out.success, out.steps) == (success, steps)
    assert out.late_steps == 0 and all(f is None for f in policy.fields)


@pytest.mark.parametrize("mode", MODES[1:])
def test_async_modes_run_and_rtc_sends_the_unexecuted_rest(env, mode):
    policy = Recording()
    out = async_rollout(env, policy, seed=3, mode=mode, delay_steps=2, actions_per_query=4, max_steps=MAX_STEPS,
                        reset=policy.reset)  # fmt: skip
    assert out.steps > 0 and out.num_boundaries >= 1 and out.late_steps == 0
    fields = [f for f in policy.fields if f is not None]
    if mode == "rtc":
        assert len(fields) == len(policy.fields) - 1  # every query but the first
        assert all(f["delay_steps"] == 2 and f["prev_actions"].shape == (16 - 4, 7) for f in fields)
    else:
        assert not fields


def test_a_late_chunk_holds_the_last_target_and_is_counted(env):
    policy = Recording()
    out = async_rollout(env, policy, seed=3, mode="naive", delay_steps=12, actions_per_query=4, max_steps=40,
                        reset=policy.reset)  # fmt: skip
    assert out.late_steps > 0  # 12 + 12 > 16: each chunk runs out 8 steps before the next arrives


def test_boundary_jerk_is_zero_on_a_constant_velocity_path():
    line = np.arange(10)[:, None] * np.array([[0.01, 0.0, 0.0]])
    assert boundary_jerk(line, [5], fps=10) == pytest.approx(0.0, abs=1e-9)
    kink = line.copy()
    kink[5:] += 0.01
    assert boundary_jerk(kink, [5], fps=10) > 0


def test_the_benchmark_parallel_path_gives_the_serial_outcomes():
    """benchmarks/rtc.py's blocks on two local Ray workers give what one process gives, trial by trial (a trial
    depends on its seed only), with the scripted expert standing in for a checkpoint."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    from benchmarks import rtc
    from lap.config import load_params

    cfg = load_params().evaluate.closed_loop
    blocks = rtc.plan(["scripted"], ["sync", "rtc"], [2], first_seed=7, trials=2, block_trials=1, embodiment="panda",
                      task="lift", max_steps=30, cfg=cfg)  # fmt: skip
    assert [(b.cell[1:], b.seeds) for b in blocks] == [
        (("sync", 0), range(7, 8)), (("sync", 0), range(8, 9)), (("rtc", 2), range(7, 8)), (("rtc", 2), range(8, 9))
    ]  # fmt: skip
    serial = rtc.run(blocks, executor="local", num_cpus=None)
    parallel = rtc.run(blocks[::-1], executor="ray", num_cpus=2)  # another order: other workers per trial
    assert serial == parallel
    assert [o["seed"] for o in serial[("scripted", "rtc", 2)]] == [7, 8]
