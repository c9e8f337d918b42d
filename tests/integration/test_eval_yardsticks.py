"""The evaluation's yardsticks and guards: the mean-chunk and zero-chunk predictors scored as models are, the
trial seeds checked against the demonstrations', and closed-loop trial blocks that give the same outcomes
whether they run in this process or as Ray tasks."""

from __future__ import annotations

import collections
import json

import numpy as np
import pytest

from lap.config import ClosedLoopConfig, ClosedLoopEvalConfig, EvaluateConfig, LanguageActionConfig, OfflineEvalConfig
from lap.data.rows import row_to_sample
from lap.data.shard_files import iter_rows, load_manifest
from lap.eval.metrics import chunk_errors, decode_scores
from lap.eval.offline import (
    _groups,
    evaluate_constant_chunk,
    evaluate_constant_text,
    mean_training_chunk,
    read_split,
    trivial_texts,
)
from lap.language_action import NormStats
from lap.language_action.text import quantize_motion

LANG = LanguageActionConfig()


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


def test_the_trivial_answers_are_the_train_splits_and_are_scored_on_the_rows_a_model_decodes(shards):
    train = [r for r in iter_rows(shards, load_manifest(shards)["splits"]["train"]["files"], None, 10**9)]
    train = [r for r in train if not r["is_vqa"]]
    counts = collections.Counter(r["target_text"] for r in train)
    opened = sum(float(r["motion"][6]) >= LANG.gripper_threshold for r in train)
    texts = trivial_texts(shards, LANG)
    assert texts["frequent_text"] == min(t for t, c in counts.items() if c == max(counts.values()))
    assert texts["constant_text"] == ("open gripper" if 2 * opened >= len(train) else "close gripper")
    cfg = OfflineEvalConfig(max_samples_per_split=30, decode_samples=5)
    still = evaluate_constant_text(texts["constant_text"], shards, cfg, LANG)
    frequent = evaluate_constant_text(texts["frequent_text"], shards, cfg, LANG)
    unseen = [split for split in load_manifest(shards)["splits"] if split.startswith("eval/")]
    decoded = [m[:5] for split in unseen for m in _groups(read_split(shards, split, 30)[0]).values()]
    truth = np.stack([s.motion for rows in decoded for s in rows])
    # No motion states the direction of exactly the axes the true text leaves out (by hand, not decode_scores).
    silent = np.mean(quantize_motion(truth, LANG)[:, :6] == 0)
    assert still.unseen["decode_direction_accuracy"] == pytest.approx(silent, rel=1e-12)
    assert still.unseen["decode_parsed"] == 1.0 and "action_l2" not in still.unseen
    expected = decode_scores([texts["frequent_text"]] * len(truth), truth, LANG)["decode_exact"].mean()
    assert frequent.unseen["decode_exact"] == pytest.approx(expected, rel=1e-12)
    assert [g.num_samples for g in still.groups] == [g.num_samples for g in frequent.groups]


def test_the_evaluate_stage_scores_the_trivial_answers_beside_the_chunks_with_intervals(shards, tmp_path):
    from pipelines.evaluate import _constant_chunks, _dvc_outputs, _method_intervals, _yardstick_metrics, _yardsticks

    offline = OfflineEvalConfig(max_samples_per_split=30, decode_samples=5, bootstrap_resamples=200)
    cfg = EvaluateConfig(shards_dir=str(shards), offline=offline)
    horizon = len(mean_training_chunk(shards))
    constant = _constant_chunks(cfg, [horizon, 4], LANG)
    yardsticks = _yardsticks(constant, None, cfg)
    assert set(yardsticks) == {"mean_chunk", "zero_chunk", "mean_chunk_h4", "zero_chunk_h4", "constant_text",
                               "frequent_text"}  # fmt: skip
    assert yardsticks["constant_text"]["text"] == trivial_texts(shards, LANG)["constant_text"]
    json.dumps(yardsticks)  # analyses.json
    text_keys = _yardstick_metrics("frequent_text", yardsticks["frequent_text"])
    assert {"offline/unseen/decode_direction_accuracy", "offline/seen/decode_exact",
            "offline_interval/unseen/decode_direction_accuracy/low"} <= set(text_keys)  # fmt: skip
    chunk_keys = _yardstick_metrics("mean_chunk", yardsticks["mean_chunk"])
    assert {"offline/unseen/action_mse", "offline_interval/seen/action_l2/high"} <= set(chunk_keys)
    # A 4-step "model" predicting the zero chunk is read against the mean chunk's first 4 steps, on the same rows.
    part = {"offline": constant["zero_chunk_h4"]["result"], "action_horizon": 4}
    intervals = _method_intervals(part, constant, cfg)
    diff = intervals["differences"]["unseen"]["action_mse"]["mean_chunk_h4"]
    zero, mean = (yardsticks[n]["offline"]["unseen"]["action_mse"] for n in ("zero_chunk_h4", "mean_chunk_h4"))
    assert diff["estimate"] == pytest.approx(zero - mean, rel=1e-9) and diff["low"] <= diff["estimate"] <= diff["high"]
    record = {"offline": yardsticks["zero_chunk_h4"]["offline"], "closed_loop": None, "offline_intervals": intervals}
    analyses = {"methods": ["zero4"], "yardsticks": yardsticks, "data_efficiency": [], "compute_efficiency": [],
                "scaling": []}  # fmt: skip
    metrics = _dvc_outputs(tmp_path, {"zero4": record}, analyses)
    assert json.loads((tmp_path / "metrics.json").read_text()) == metrics
    assert metrics["zero4"]["offline_difference/unseen/action_mse/mean_chunk_h4/low"] == diff["low"]
    assert metrics["zero4"]["offline/unseen/action_mse"] == zero  # the existing keys stay
    assert "offline/unseen/decode_direction_accuracy" in metrics["constant_text"]


def test_trial_seeds_that_a_demonstration_was_recorded_from_are_refused(tmp_path):
    from pipelines.evaluate import check_trial_seeds

    meta = tmp_path / "sim" / "panda__lift" / "meta"
    meta.mkdir(parents=True)
    (meta / "lap.json").write_text(json.dumps({"episode_seeds": [5, 100_003, 123456]}))
    cl = ClosedLoopEvalConfig(trials=ClosedLoopConfig(seed=100_000, num_trials=20))
    cfg = EvaluateConfig(closed_loop=cl, sim_dir=str(tmp_path / "sim"))
    with pytest.raises(ValueError, match=r"trial seeds \[100003\] are also recorded demonstrations' seeds"):
        check_trial_seeds(cfg)
    moved = cfg.model_copy(update={"closed_loop": cl.model_copy(update={"trials": ClosedLoopConfig(seed=102_000)})})
    assert check_trial_seeds(moved) == {
        "trial_seeds": [102_000, 102_019], "role": "test",
        "seed_ranges": {"tuning": [1000, 99_999], "test": [100_000, 199_999]},
        "recorded_seeds_checked": 3, "sim_dir": str(tmp_path / "sim"),
    }  # fmt: skip


def test_results_are_refused_on_tuning_seeds_and_levers_on_test_seeds(tmp_path):
    from pipelines.evaluate import check_trial_seeds

    tuning = ClosedLoopEvalConfig(trials=ClosedLoopConfig(seed=1000, num_trials=20))
    with pytest.raises(ValueError, match=r"trial seeds 1000-1019 are not all test seeds"):
        EvaluateConfig(closed_loop=tuning, sim_dir=None)
    assert EvaluateConfig(closed_loop=tuning, role="tuning", sim_dir=None).trial_seeds == (1000, 1019)
    test = ClosedLoopEvalConfig(trials=ClosedLoopConfig(seed=100_000, num_trials=20))
    with pytest.raises(ValueError, match=r"100000-100019 are not all tuning seeds"):
        EvaluateConfig(closed_loop=test, role="tuning", sim_dir=None)
    # A range that straddles the boundary, and the most trials of any population decide (seen_trials 30).
    straddle = ClosedLoopEvalConfig(seen_trials=30, trials=ClosedLoopConfig(seed=99_980, num_trials=10))
    with pytest.raises(ValueError, match=r"99980-100009 are not all test seeds"):
        EvaluateConfig(closed_loop=straddle, sim_dir=None)
    # The stage checks again before any trial, whatever built the config (no validation here).
    unchecked = EvaluateConfig.model_construct(**{**EvaluateConfig(sim_dir=None).__dict__, "closed_loop": tuning})
    with pytest.raises(ValueError, match=r"trial seeds 1000-1019 are tuning seeds, but evaluate.role is 'test'"):
        check_trial_seeds(unchecked)


def test_the_seed_ranges_must_be_disjoint_and_the_params_file_reports_on_test_seeds(repo_root):
    from lap.config import SeedRangesConfig, load_params

    with pytest.raises(ValueError, match=r"\[5000, 200000\] overlaps tuning \[1000, 99999\]"):
        SeedRangesConfig(test=(5000, 200_000))
    evaluate = load_params(repo_root / "params.yaml").evaluate
    assert evaluate.role == "test" and evaluate.seed_ranges.role_of(*evaluate.trial_seeds) == "test"


def test_the_params_file_names_the_key_of_a_result_on_tuning_seeds(repo_root, tmp_path):
    from lap.config import ConfigError, load_params

    text = (repo_root / "params.yaml").read_text()
    assert "      seed: 100000 " in text
    params = tmp_path / "params.yaml"
    params.write_text(text.replace("      seed: 100000 ", "      seed: 5000   ", 1))
    with pytest.raises(ConfigError, match=r"evaluate.closed_loop.trials.seed: trial seeds 5000-5019 are not all test"):
        load_params(params)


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


def test_a_trial_seed_left_out_is_the_first_of_the_roles_range():
    two = {"closed_loop": {"trials": {"num_trials": 2}}, "finetune_trials": None}  # no fine-tuning trials of 20
    assert EvaluateConfig.model_validate(two).trial_seeds == (
        100_000,
        100_001,
    )
    assert EvaluateConfig.model_validate({"role": "tuning", "sim_dir": None}).trial_seeds == (1000, 1019)
    moved = {"role": "tuning", "seed_ranges": {"tuning": [5000, 5999], "test": [100_000, 199_999]}}
    assert EvaluateConfig.model_validate(moved).trial_seeds == (5000, 5019)
