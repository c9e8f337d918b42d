"""The evaluation's yardsticks and guards: the mean-chunk and zero-chunk predictors scored as models are, the
trial seeds checked against the demonstrations', and closed-loop trial blocks that give the same outcomes
whether they run in this process or as Ray tasks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lap.config import ClosedLoopConfig, ClosedLoopEvalConfig, EvaluateConfig, OfflineEvalConfig
from lap.data.rows import row_to_sample
from lap.data.shard_files import iter_rows, load_manifest
from lap.eval.metrics import chunk_errors
from lap.eval.offline import evaluate_constant_chunk, mean_training_chunk, read_split
from lap.language_action import NormStats


def test_the_mean_chunk_is_the_train_splits_mean_and_is_scored_like_a_model(shards):
    manifest = load_manifest(shards)
    rows = [row_to_sample(r) for r in iter_rows(shards, manifest["splits"]["train"]["files"], None, 10**9)]
    robot = np.stack([r.actions for r in rows if not r.is_vqa])
    mean = mean_training_chunk(shards)
    np.testing.assert_allclose(mean, robot.mean(axis=0), atol=1e-6)
    cfg = OfflineEvalConfig(max_samples_per_split=None)
    norm = NormStats.load(shards / "stats" / "global.json")
    result = evaluate_constant_chunk(mean, norm, shards, cfg)
    unseen = [split for split in manifest["splits"] if split.startswith("eval/")]
    truth = np.concatenate([np.stack([s.actions for s in read_split(shards, split, None)[0]]) for split in unseen])
    expected = chunk_errors(np.broadcast_to(mean, truth.shape), truth)["action_mse"].mean()
    assert result.unseen["action_mse"] == pytest.approx(expected, rel=1e-9)
    assert {"translation_error_m", "rotation_error_rad", "gripper_error", "action_l2"} <= set(result.unseen)
    zero = evaluate_constant_chunk(np.zeros_like(mean), norm, shards, cfg)
    assert zero.unseen["action_mse"] == pytest.approx(float((truth.astype(np.float64) ** 2).mean()), rel=1e-6)
    # Read against a 5-step model (VLA-0 has a short chunk), the mean chunk is scored on the same first 5 steps.
    short = evaluate_constant_chunk(mean, norm, shards, cfg, horizon=5)
    first = chunk_errors(np.broadcast_to(mean[:5], truth[:, :5].shape), truth[:, :5])["action_mse"].mean()
    assert short.unseen["action_mse"] == pytest.approx(first, rel=1e-9) != result.unseen["action_mse"]


def test_trial_seeds_that_a_demonstration_was_recorded_from_are_refused(tmp_path):
    from pipelines.evaluate import check_trial_seeds

    meta = tmp_path / "sim" / "panda__lift" / "meta"
    meta.mkdir(parents=True)
    (meta / "lap.json").write_text(json.dumps({"episode_seeds": [5, 1003, 123456]}))
    cl = ClosedLoopEvalConfig(trials=ClosedLoopConfig(seed=1000, num_trials=20))
    cfg = EvaluateConfig(closed_loop=cl, sim_dir=str(tmp_path / "sim"))
    with pytest.raises(ValueError, match=r"trial seeds \[1003\] are also recorded demonstrations' seeds"):
        check_trial_seeds(cfg)
    moved = cfg.model_copy(update={"closed_loop": cl.model_copy(update={"trials": ClosedLoopConfig(seed=2000)})})
    assert check_trial_seeds(moved) == {
        "trial_seeds": [2000, 2019], "recorded_seeds_checked": 3, "sim_dir": str(tmp_path / "sim")
    }  # fmt: skip


@pytest.mark.sim
def test_trial_blocks_give_the_same_outcomes_in_process_and_as_ray_tasks():
    from lap.eval.closed_loop import PolicySource, plan_blocks, run_blocks, summarize

    cfg = ClosedLoopEvalConfig(
        seen_embodiments=("panda",), unseen_embodiments=(), tasks=("lift",), trials_per_task=2, num_cpus=2,
        trials=ClosedLoopConfig(num_trials=3, seed=77, time_limit_s=2.0, render=False, num_videos=0),
    )  # fmt: skip
    blocks = plan_blocks("blind", PolicySource(builtin="blind"), cfg)
    assert [(b.first_seed, b.num_trials) for b in blocks] == [(77, 2), (79, 1)]
    local = summarize(blocks, run_blocks(blocks, executor="local"))
    remote = summarize(blocks, run_blocks(blocks, executor="ray", num_cpus=2))
    local_doc, remote_doc = local.to_dict(), remote.to_dict()
    for doc in (local_doc, remote_doc):  # each trial's own wall time differs between runs; everything else is equal
        assert all(t.pop("wall_seconds") > 0 for task in doc["tasks"] for t in task["trials"])
    assert local_doc == remote_doc
    assert [t["seed"] for t in local.tasks[0].trials] == [77, 78, 79]
    with pytest.raises(ValueError, match="Ray workers load policies from a PolicySource"):
        run_blocks([b.__class__(**{**b.__dict__, "source": None}) for b in blocks], executor="ray")
