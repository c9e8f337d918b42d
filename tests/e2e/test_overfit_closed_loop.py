"""A trained policy can succeed: the tiny LAP model, trained on a few Panda lift demonstrations, lifts the cube
from those demonstrations' own seeds through the evaluation's chain (checkpoint, serving path, chunk-to-target
conversion, the task's time limit and success check).

It is NOT the embedded default's recipe: the demonstrations are recorded with demonstrator noise (the default
records them clean), the prompt carries state tokens (the default's has none), augmentation is off and one
2-thread rank trains at batch 32. The default's own recipe measured 1/5 here; a test of that recipe (10
demonstrations' seeds, >= 7/10 with the Clopper-Pearson bound above the blind expert's rate) is issue 27's
open item. The bar below, 4/5, is what this recipe passed at.

Where the oracle (test_eval_oracle.py) proves the chain with the recorded answers, this proves that the
chain can be driven by a model that learned them: the images, prompt, statistics and tokenizer a checkpoint
carries reach the same closed loop as evaluate's."""

from __future__ import annotations

import logging

import pytest
import torch

from tests.helpers.sim import build_sim_shards

pytestmark = [pytest.mark.slow, pytest.mark.sim]
pytest.importorskip("mujoco")

log = logging.getLogger(__name__)

EPISODES = 5
MIN_RATE = 0.8
"""The criterion: at least this share of the training episodes' seeds succeed."""
STEPS = 1500
NOISE = {"translation_m": 0.01, "rotation_deg": 3.0}
"""The demonstrations are recorded with demonstrator noise (DART): they show how to get back to the path when the
policy's own small errors (a centimetre at its first query) take it off."""


@pytest.fixture(scope="module")
def trained(tmp_path_factory, repo_root):
    from lap import config
    from lap.train import driver

    root = tmp_path_factory.mktemp("overfit")
    shards, sim_dir = build_sim_shards(
        root, training=("panda",), held_out=(), training_episodes=EPISODES, val_fraction=0.0, demo_noise=NOISE
    )
    params = config.apply_overrides(
        config.load_params(repo_root / "params.yaml"),
        [
            "tracking.enabled=false",
            "language_action.prompt_state=true",  # the reference's prompt: the arm's state tokens besides the images
            "loader.augment=false",  # memorize the demonstrations' own images
            "pretrain.executor=local",
            f"pretrain.shards_dir={shards}",
            f"pretrain.ray.storage_path={root / 'runs'}",
            f"pretrain.num_steps={STEPS}",
            "pretrain.global_batch_size=32",
            "pretrain.micro_batch_size=32",
            "pretrain.num_threads=2",
            "pretrain.val_every=null",
            f"pretrain.checkpoint_every={STEPS}",
            "pretrain.log_every=100",
            "pretrain.log_checkpoint=false",
        ],
    )
    manifest = driver.run(driver.pretrain_job(params, "lap", base_dir=root))
    assert manifest["step"] == STEPS
    return params, manifest["checkpoint"], sim_dir


def test_a_policy_trained_on_a_few_demonstrations_succeeds_from_their_seeds(trained):
    from lap.eval.closed_loop import chunk_policy
    from lap.eval.oracle import recorded_episodes
    from lap.sim.closed_loop import run_trial
    from lap.sim.embodiments import get_embodiment
    from lap.sim.env import SimEnv
    from lap.sim.tasks import get_task
    from lap.train.checkpoint import load_policy

    params, checkpoint, sim_dir = trained
    cl = params.evaluate.closed_loop
    loaded = load_policy(checkpoint, use_ema=True)
    policy = chunk_policy(loaded, cl, None, "lap")
    task = get_task("lift")
    episodes = recorded_episodes(sim_dir, "panda", "lift")
    assert len(episodes) == EPISODES
    torch.set_num_threads(1)
    outcomes = []
    with SimEnv(get_embodiment("panda"), task, image_size=cl.image_size, fps=cl.fps) as env:
        for _, seed in episodes:
            outcomes.append(run_trial(env, policy, seed=seed, actions_per_query=cl.trials.actions_per_query,
                                      time_limit_s=task.time_limit_s))  # fmt: skip
    rate = sum(o.success for o in outcomes) / len(outcomes)
    log.info("overfit lap: %d/%d from the demonstrations' seeds", sum(o.success for o in outcomes), len(outcomes))
    assert rate >= MIN_RATE, [(o.seed, o.success, o.steps) for o in outcomes]
