"""The evaluation chain, proven with the oracle: recorded episodes' ground-truth chunks, read from the shards in
their normalized form, pushed through the server's unnormalization and safety limits, the chunk-to-target
conversion and the closed-loop env, from each episode's own seed, succeed as the recorded expert did; and
the same replay fails once one sign of the chain is flipped."""

from __future__ import annotations

import numpy as np
import pytest

from lap.config import ClosedLoopConfig
from tests.helpers.sim import build_sim_shards

pytestmark = pytest.mark.sim

MIN_RATE = 0.95
"""The oracle's criterion: at least this share of the replayed episodes succeed."""


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    return build_sim_shards(tmp_path_factory.mktemp("oracle"), training=("panda",), held_out=("ur5e",))


def _replay(recorded, embodiment):
    from lap.eval.oracle import run_oracle

    shards_dir, sim_dir = recorded
    return run_oracle(shards_dir, sim_dir, embodiment, "lift", ClosedLoopConfig())


@pytest.mark.parametrize("embodiment", ["panda", "ur5e"])
def test_recorded_chunks_replayed_through_the_evaluation_chain_succeed(recorded, embodiment):
    result = _replay(recorded, embodiment)
    assert len(result.outcomes) >= 2
    assert result.success_rate >= MIN_RATE, [(o.seed, o.success, o.steps) for o in result.outcomes]


def test_the_oracle_fails_when_one_sign_of_the_chain_is_flipped(recorded, monkeypatch):
    """The criterion can fail: forward-back flipped in the chunk-to-target conversion, the replay misses the cube."""
    from lap.sim import closed_loop, env

    def flipped(obs, chunk_H7):
        pos_H3, rot_H33, open_H = env.chunk_targets(obs, chunk_H7)
        pos_H3[:, 0] = obs.ee_pos[0] - chunk_H7[:, 0]
        return pos_H3, rot_H33, open_H

    monkeypatch.setattr(closed_loop, "chunk_targets", flipped)
    result = _replay(recorded, "panda")
    assert result.success_rate < MIN_RATE
    assert result.num_successes == 0, [(o.seed, o.success) for o in result.outcomes]


def test_recorded_chunks_describe_the_commanded_targets(recorded):
    """Why the replay works: chunk k executed from the measured pose is the command the expert sent at t+k."""
    from lap.data.readers.lerobot import LeRobotDataset
    from lap.eval.oracle import load_chunks
    from lap.language_action import NormStats, unnormalize
    from lap.language_action.geometry import axis_angle_to_matrix, euler_to_matrix, quat_to_matrix

    shards_dir, sim_dir = recorded
    ep = LeRobotDataset(sim_dir / "panda__lift").episode(0)
    chunks = load_chunks(shards_dir, ["panda__lift:0"])["panda__lift:0"]
    norm = NormStats.load(shards_dir / "stats/global.json")
    pos, rot = ep["observation.state.ee_pos"], quat_to_matrix(ep["observation.state.ee_quat"])
    command = ep["action"].astype(np.float64)
    T, k = len(command), 4
    # Values beyond the 1st/99th percentiles are clipped when the shards are written: compare the others.
    unclipped = [t for t in range(T - k) if np.abs(chunks[t][:k, :6]).max() < 1.0]
    assert len(unclipped) > T // 2
    for t in unclipped:
        chunk = unnormalize(chunks[t], norm["actions"])[:k]
        np.testing.assert_allclose(pos[t] + chunk[:, :3], command[t : t + k, :3], atol=1e-5)
        target_rot = axis_angle_to_matrix(command[t : t + k, 3:6])
        np.testing.assert_allclose(rot[t] @ euler_to_matrix(chunk[:, 3:6]), target_rot, atol=1e-5)
        assert np.array_equal(chunk[:, 6] >= 0.5, command[t : t + k, 6] < 0)


@pytest.mark.slow
def test_every_recorded_episode_of_the_default_arms_replays_to_success(tmp_path_factory):
    """Every recorded lift episode of the default's arms, the training arms' with demonstrator noise, replayed from
    its own seed: >= 95% of them succeed (the held-out arms' chunks clipped at the pooled percentiles included)."""
    training, held_out = ("panda", "sawyer", "iiwa"), ("ur5e", "kinova3")
    recorded = build_sim_shards(
        tmp_path_factory.mktemp("oracle_all"), training=training, held_out=held_out, training_episodes=8,
        held_out_episodes=4, demo_noise={"translation_m": 0.01, "rotation_deg": 3.0},
    )  # fmt: skip
    outcomes = {arm: _replay(recorded, arm).outcomes for arm in training + held_out}
    assert [len(outcomes[arm]) for arm in training + held_out] == [8, 8, 8, 4, 4]  # every recorded one replayed
    pooled = [o.success for arm in outcomes for o in outcomes[arm]]
    assert np.mean(pooled) >= MIN_RATE, {arm: [(o.seed, o.success) for o in out] for arm, out in outcomes.items()}
