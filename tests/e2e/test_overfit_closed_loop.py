"""The embedded default's recipe can fit what it is shown: the tiny LAP model, trained with params.yaml's own
sections (sim, data, shards, language_action, loader, model, pretrain) on 10 Panda lift demonstrations, lifts the
cube from those demonstrations' own seeds through the evaluation's chain (checkpoint, serving path,
chunk-to-target conversion, the task's time limit and success check).

What differs from `make run` is only what makes it a memorization test: one training arm, 10 demonstrations
(the default records 65 per arm), no validation episodes, and one 2-thread rank in this process at the default's
global batch instead of two 1-thread DDP ranks under Ray. The demonstrations are clean, the prompt carries no
state tokens, augmentation is on, the steps, learning rate, schedule and EMA are the default's.

The bar: the 95% Clopper-Pearson lower bound of its rate above the blind expert's rate on the same seeds (the
scripted expert planning for the nominal cube, which never sees it). Measured at this bar's commit: 5/10 (bound
0.187), the blind expert 0/10, in 7 min on 2 cores. Issue 27 asks for >= 7/10 as well; the default's recipe does
not reach it (docs/experiments.md, "Overfitting"), so this test checks the bound only and that line of the
issue stays open. Where the oracle (test_eval_oracle.py) proves the chain with the recorded answers,
this proves that the chain can be driven by a model that learned them."""

from __future__ import annotations

import logging

import pytest
import torch

pytestmark = [pytest.mark.slow, pytest.mark.sim]
pytest.importorskip("mujoco")

log = logging.getLogger(__name__)

EPISODES = 10
CONFIDENCE = 0.95
"""Of the Clopper-Pearson bound that must clear the blind expert's rate."""


@pytest.fixture(scope="module")
def trained(tmp_path_factory, repo_root):
    from lap import config
    from lap.train import driver
    from pipelines import shards, sim, stats

    root = tmp_path_factory.mktemp("overfit")
    params = config.apply_overrides(
        config.load_params(repo_root / "params.yaml"),
        [
            "tracking.enabled=false",
            f"sim.out_dir={root / 'sim'}",
            "sim.training_embodiments=[panda]",
            "sim.held_out_embodiments=[]",
            f"sim.training_episodes={EPISODES}",
            "sim.executor=local",
            "sim.progress=false",
            "data.mixture=sim",
            f"data.mixtures.sim=[{{name: sim, path: {root / 'sim'}, entry: sim, weight: 1.0}}]",
            "data.val_episodes=0",  # every demonstration is trained on
            f"stats.out_dir={root / 'stats'}",
            "stats.executor=local",
            "stats.progress=false",
            f"shards.out_dir={root / 'shards'}",
            f"shards.stats_dir={root / 'stats'}",
            "shards.executor=local",
            "shards.progress=false",
            "pretrain.executor=local",
            f"pretrain.shards_dir={root / 'shards'}",
            f"pretrain.ray.storage_path={root / 'runs'}",
            "pretrain.micro_batch_size=32",  # = the default's global batch, on one rank
            "pretrain.num_threads=2",  # = the default's two 1-thread ranks
            "pretrain.val_every=null",  # no validation split
            "pretrain.log_checkpoint=false",
        ],
    )
    sim.run(params)
    stats.run(params)
    shards.run(params)
    manifest = driver.run(driver.pretrain_job(params, "lap", base_dir=root))
    assert manifest["step"] == params.pretrain.num_steps
    return params, manifest["checkpoint"], root / "sim"


def _trials(params, sim_dir, policy):
    from lap.eval.oracle import recorded_episodes
    from lap.sim.closed_loop import run_trial
    from lap.sim.embodiments import get_embodiment
    from lap.sim.env import SimEnv
    from lap.sim.tasks import get_task

    cl = params.evaluate.closed_loop
    task = get_task("lift")
    episodes = recorded_episodes(sim_dir, "panda", "lift")
    assert len(episodes) == EPISODES
    with SimEnv(get_embodiment("panda"), task, image_size=cl.image_size, fps=cl.fps) as env:
        return [run_trial(env, policy, seed=seed, actions_per_query=cl.trials.actions_per_query,
                          time_limit_s=task.time_limit_s) for _, seed in episodes]  # fmt: skip


def test_the_default_recipe_fits_ten_demonstrations_from_their_seeds(trained):
    from lap.eval.closed_loop import chunk_policy
    from lap.eval.intervals import clopper_pearson
    from lap.sim.policies import make_policy
    from lap.train.checkpoint import load_policy

    params, checkpoint, sim_dir = trained
    torch.set_num_threads(1)
    policy = chunk_policy(load_policy(checkpoint, use_ema=True), params.evaluate.closed_loop, None, "lap")
    learned = _trials(params, sim_dir, policy)
    blind = _trials(params, sim_dir, make_policy("blind"))
    wins, blind_wins = sum(o.success for o in learned), sum(o.success for o in blind)
    low, _ = clopper_pearson(wins, EPISODES, CONFIDENCE)
    log.info("overfit lap: %d/%d from the demonstrations' seeds (CP low %.3f); blind expert %d/%d",
             wins, EPISODES, low, blind_wins, EPISODES)  # fmt: skip
    detail = [(o.seed, o.success, o.steps) for o in learned]
    assert low > blind_wins / EPISODES, (low, blind_wins, detail)
