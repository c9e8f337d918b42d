"""The comparison over training seeds (lap/eval/seeds.py) on generated outcomes with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from lap.eval.closed_loop import ClosedLoopResult, TaskSuccess
from lap.eval.intervals import estimate_success
from lap.eval.seeds import compare_over_seeds, outcome_matrix, seed_analysis, seed_spread, shared_trials


def _method(rng, rate: float, seeds: int, difficulty: np.ndarray, seed_sd: float) -> np.ndarray:
    """bool [seeds, T]: each seed a model of success rate ~ rate + N(0, seed_sd), on trials of shared difficulty."""
    out = []
    for _ in range(seeds):
        r = float(np.clip(rate + rng.normal(0, seed_sd), 0.02, 0.98))
        p = 1 / (1 + np.exp(-(np.log(r / (1 - r)) + difficulty)))
        out.append(rng.random(difficulty.size) < p)
    return np.array(out)


def test_with_no_difference_it_rejects_at_about_its_level():
    rng = np.random.default_rng(0)
    rejected = 0
    for i in range(120):
        difficulty = rng.normal(0, 1.5, 100)
        a, b = (_method(rng, 0.4, 3, difficulty, seed_sd=0.1) for _ in range(2))
        rejected += compare_over_seeds(a, b, resamples=400, seed=i).p_value < 0.05
    assert rejected / 120 <= 0.08  # nominal 0.05; 3% measured over 300 datasets (module docstring)


def test_a_real_difference_is_found_and_its_interval_holds_it():
    rng = np.random.default_rng(1)
    difficulty = rng.normal(0, 1.5, 100)
    a, b = _method(rng, 0.65, 3, difficulty, 0.05), _method(rng, 0.3, 3, difficulty, 0.05)
    result = compare_over_seeds(a, b, resamples=2000, seed=0)
    assert result.p_value < 0.01 and result.low > 0 and result.low < result.difference < result.high
    assert result.difference == pytest.approx(a.mean() - b.mean())
    assert result.seeds == (3, 3) and result.trials == 100


def test_the_spread_of_seeds_widens_the_interval_a_trial_test_would_give():
    # The same pooled outcomes, once as three equal models and once as three models that differ: only the
    # second has seed variance, and only its interval widens for it.
    rng = np.random.default_rng(2)
    trials = 60
    equal = rng.random((3, trials)) < 0.5
    differing = np.stack([rng.random(trials) < r for r in (0.15, 0.5, 0.85)])
    base = rng.random((1, trials)) < 0.5
    tight = compare_over_seeds(equal, np.repeat(base, 3, axis=0), resamples=2000, seed=0)
    wide = compare_over_seeds(differing, np.repeat(base, 3, axis=0), resamples=2000, seed=0)
    assert (wide.high - wide.low) > 1.5 * (tight.high - tight.low)


def test_one_seed_each_is_a_paired_bootstrap_over_trials():
    a = np.array([[True] * 12 + [False] * 8])
    b = np.array([[True] * 2 + [False] * 18])
    result = compare_over_seeds(a, b, resamples=2000, seed=0)
    assert result.difference == pytest.approx(0.5) and result.p_value < 0.01
    assert compare_over_seeds(a, a, resamples=500).p_value == 1.0  # identical models: no difference at all


def test_outcomes_are_aligned_on_the_trials_every_seed_ran_and_a_missing_one_is_named():
    s0 = {("panda", "lift", 100_000): True, ("panda", "lift", 100_001): False, ("ur5e", "lift", 100_000): True}
    s1 = {("panda", "lift", 100_000): False, ("panda", "lift", 100_001): False}
    keys = shared_trials([s0, s1], [s1])
    assert keys == [("panda", "lift", 100_000), ("panda", "lift", 100_001)]
    assert outcome_matrix([s0, s1], keys).tolist() == [[True, False], [False, False]]
    with pytest.raises(ValueError, match=r"training seed #1 has no outcome for trials \[\('ur5e', 'lift', 100000\)\]"):
        outcome_matrix([s0, s1], sorted(s0))
    with pytest.raises(ValueError, match=r"the same T > 0 trials"):
        compare_over_seeds(np.ones((2, 3)), np.ones((2, 4)))


def test_spread_over_seeds():
    assert seed_spread([3, 6, 9], [30, 30, 30]) == pytest.approx(
        {"mean_rate": 0.2, "sd_rate": 0.1, "min_rate": 0.1, "max_rate": 0.3, "seeds": 3}
    )
    assert seed_spread([5], [20])["sd_rate"] == 0.0


def _result(method: str, seen: list[bool], unseen: list[bool]) -> ClosedLoopResult:
    tasks = []
    for emb, flag, outcomes in (("panda", True, seen), ("ur5e", False, unseen)):
        trials = tuple(
            {"seed": 100_000 + i, "success": ok, "steps": 40, "seconds": 4.0} for i, ok in enumerate(outcomes)
        )
        est = estimate_success(sum(outcomes), len(outcomes), u=0.5)
        tasks.append(TaskSuccess(embodiment=emb, task="lift", seen=flag, estimate=est, trials=trials, videos=()))
    return ClosedLoopResult(method=method, tasks=tuple(tasks), seen=None, unseen=None)


def test_the_analysis_reports_every_seed_and_corrects_the_pairs_of_each_population():
    rng = np.random.default_rng(3)
    strong = [(s, _result("lap", list(rng.random(40) < 0.8), list(rng.random(40) < 0.5))) for s in range(3)]
    weak = [(s, _result("pi0", list(rng.random(40) < 0.1), list(rng.random(40) < 0.5))) for s in range(3)]
    one = [(0, _result("vla0", list(rng.random(40) < 0.1), list(rng.random(40) < 0.5)))]
    doc = seed_analysis({"lap": strong, "pi0": weak, "vla0": one}, resamples=500)
    assert doc["correction"] == "holm" and "every pair of methods" in doc["family"]
    seen = doc["seen"]
    assert seen["trials"] == 40 and [r["seed"] for r in seen["methods"]["lap"]["per_seed"]] == [0, 1, 2]
    assert seen["methods"]["lap"]["per_seed"][1]["successes"] == sum(strong[1][1].tasks[0].trials[i]["success"]
                                                                 for i in range(40))  # fmt: skip
    assert seen["methods"]["vla0"]["per_seed"] == [
        {"seed": 0, "successes": seen["methods"]["vla0"]["per_seed"][0]["successes"], "trials": 40}
    ]
    pairs = {(c["a"], c["b"]): c for c in seen["comparisons"]}
    assert set(pairs) == {("lap", "pi0"), ("lap", "vla0"), ("pi0", "vla0")}
    raw = sorted(c["p_value"] for c in pairs.values())
    assert sorted(c["p_holm"] for c in pairs.values()) == pytest.approx(
        [
            min(1, 3 * raw[0]),
            max(min(1, 3 * raw[0]), min(1, 2 * raw[1])),
            max(min(1, 3 * raw[0]), min(1, 2 * raw[1]), raw[2]),
        ]
    )
    assert pairs[("lap", "pi0")]["p_holm"] < 0.05 and pairs[("lap", "pi0")]["seeds"] == [3, 3]
