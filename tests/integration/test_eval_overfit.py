"""A trained policy can succeed: a tiny LAP model trained on a few lift demonstrations of one arm (the default
recipe's model and prompt, more epochs) succeeds in closed loop from those demonstrations' own seeds, through
the checkpoint, the serving path and the environment that evaluation uses. ~6 minutes on 2 cores."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from lap.config import ClosedLoopEvalConfig
from lap.train import driver
from tests.integration.test_eval_oracle import build_sim_shards
from tests.unit.test_train_support import make_params

pytestmark = [pytest.mark.sim, pytest.mark.slow]

NUM_EPISODES = 5
MIN_RATE = 0.8
"""The criterion: at least this share of the demonstrations' seeds succeed."""

RECIPE = {
    "num_steps": 1000,
    "micro_batch_size": 32,
    "global_batch_size": 32,
    "num_threads": 2,
    "checkpoint_every": 1000,
    "optim": {"lr": 3e-3, "schedule": "cosine", "warmup_steps": 100},
    "ema": None,
}
"""The default's optimiser at the default's batch; the EMA is derived from the run length."""


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("overfit")
    noise = {"translation_m": 0.01, "rotation_deg": 3.0, "correlation_s": 0.5}  # the default's demonstrator
    shards_dir, sim_dir = build_sim_shards(
        root, training=("panda",), held_out=(), training_episodes=NUM_EPISODES, demo_noise=noise
    )
    params = make_params(
        root,
        shards_dir,
        pretrain={k: v for k, v in RECIPE.items() if v is not None},
        model={"preset": "tiny", "vision": {"patch_size": 8, "pool": 2}},
        language_action={"prompt_state": False},
    )
    previous = torch.get_num_threads()
    try:
        manifest = driver.run(driver.pretrain_job(params, "lap", base_dir=root), root / "lap.json")
    finally:
        torch.set_num_threads(previous)
    return Path(manifest["checkpoint"]), sim_dir


def test_a_tiny_lap_trained_on_five_panda_lifts_succeeds_from_their_seeds(trained):
    from lap.eval.closed_loop import run_closed_loop
    from lap.eval.oracle import recorded_episodes
    from lap.train.checkpoint import load_policy

    checkpoint, sim_dir = trained
    policy = load_policy(checkpoint, use_ema=True)
    assert policy.config.language_action.prompt_state is False  # the checkpoint carries the prompt it learned
    seeds = [seed for _, seed in recorded_episodes(sim_dir, "panda", "lift")]
    assert len(seeds) == NUM_EPISODES
    successes = 0
    for seed in seeds:
        cfg = ClosedLoopEvalConfig.model_validate({
            "seen_embodiments": ["panda"], "unseen_embodiments": [], "tasks": ["lift"], "executor": "local",
            "trials": {"num_trials": 1, "seed": seed, "num_videos": 0, "render": True},
        })  # fmt: skip
        result = run_closed_loop(policy, cfg, policy.config.language_action, method="lap")
        successes += result.tasks[0].estimate.successes
    assert successes >= MIN_RATE * len(seeds), f"{successes}/{len(seeds)} of the demonstrations' seeds succeeded"
