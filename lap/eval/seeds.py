"""Comparisons over training seeds: a method is several models (pretrain_seeds.runs), each run on the same seeded
trials, so a difference between two methods has two sources of variance: the trials (which starting states were
drawn) and the training seed (which model the initialisation, data order and augmentation gave).

The test is a two-level bootstrap (docs/evaluation.md, "Training seeds"). Each resample draws, with
replacement, each method's seeds (as many as it has), then the trials (as many as were run, the same draw for
both methods: the trials are paired by seed of the simulator); the difference is the mean success of A's drawn
models on the drawn trials minus B's. Its interval is the resamples' percentile interval and its two-sided
p-value twice the smaller tail at zero, (k + 1) / (B + 1) as a bootstrap p-value must be. A bootstrap of S
values has (S - 1) / S of their variance, which at three seeds understates the seed level by a third: each
seed's deviation from the seeds' mean (per trial) is widened by sqrt(S / (S - 1)) before seeds are drawn. On
outcomes generated with no difference (3 seeds, 100 trials, seed sd 0.1), it rejects at 0.05 in 3% of the
datasets (8% without the widening); tests/unit/test_eval_seeds.py keeps that. With one seed per method it is
a paired bootstrap over trials.

Shapes: S seeds of a method, T trials shared by both methods; outcomes are bool [S, T].
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from lap.eval.closed_loop import ClosedLoopResult
from lap.eval.paired import holm, trial_outcomes

TrialKey = tuple[str, str, int]  # (embodiment, task, trial seed), as lap.eval.paired.trial_outcomes keys them


@dataclasses.dataclass(frozen=True)
class SeedComparison:
    """A minus B, over both methods' training seeds and their shared trials."""

    difference: float  # observed: mean success of A's seeds minus B's, on every shared trial
    low: float
    high: float
    p_value: float  # two-sided, of no difference
    seeds: tuple[int, int]  # seeds of A, of B
    trials: int
    resamples: int
    confidence: float

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self) | {"seeds": list(self.seeds)}


def outcome_matrix(per_seed: Sequence[Mapping[TrialKey, bool]], trials: Sequence[TrialKey]) -> np.ndarray:
    """bool [S, T]: each seed's outcome of each trial of `trials` (every seed must have run every trial)."""
    out = np.zeros((len(per_seed), len(trials)), dtype=bool)
    for s, outcomes in enumerate(per_seed):
        missing = [t for t in trials if t not in outcomes]
        if missing:
            raise ValueError(f"training seed #{s} has no outcome for trials {missing[:3]} (of {len(missing)})")
        out[s] = [outcomes[t] for t in trials]
    return out


def shared_trials(*methods: Sequence[Mapping[TrialKey, bool]]) -> list[TrialKey]:
    """The trials every seed of every method ran, in a fixed order."""
    keys = [set(outcomes) for per_seed in methods for outcomes in per_seed]
    return sorted(set.intersection(*keys)) if keys else []


def compare_over_seeds(
    a: np.ndarray, b: np.ndarray, *, resamples: int = 2000, seed: int = 0, confidence: float = 0.95
) -> SeedComparison:
    """The two-level bootstrap of mean success A - B (module docstring); a, b: bool [S, T] on the same trials."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or min(a.shape + b.shape) == 0:
        raise ValueError(f"expected outcomes [S_a, T] and [S_b, T] on the same T > 0 trials, got {a.shape}, {b.shape}")
    rng = np.random.default_rng(seed)
    num_trials = a.shape[1]
    trials = rng.integers(num_trials, size=(resamples, num_trials))  # [B, T], the same draw for both methods
    diffs = _resampled_mean(a, trials, rng) - _resampled_mean(b, trials, rng)
    tail = (1 - confidence) / 2
    low, high = np.quantile(diffs, [tail, 1 - tail])
    smaller = min(int((diffs <= 0).sum()), int((diffs >= 0).sum()))
    return SeedComparison(
        difference=float(a.mean() - b.mean()),
        low=float(low),
        high=float(high),
        p_value=min(1.0, 2 * (smaller + 1) / (resamples + 1)),
        seeds=(a.shape[0], b.shape[0]),
        trials=num_trials,
        resamples=resamples,
        confidence=confidence,
    )


def _resampled_mean(x: np.ndarray, trials: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """[B]: per resample, the mean of x over a draw of its seeds (rows) and the given draw of trials."""
    num_seeds = x.shape[0]
    if num_seeds > 1:  # a bootstrap of S values has variance (S - 1) / S of theirs: widen the seeds' deviations
        centre = x.mean(axis=0, keepdims=True)
        x = centre + np.sqrt(num_seeds / (num_seeds - 1)) * (x - centre)
    seeds = rng.integers(num_seeds, size=(trials.shape[0], num_seeds))  # [B, S]
    per_trial = x[seeds].mean(axis=1)  # [B, T]: the drawn models' mean outcome on each trial
    return np.take_along_axis(per_trial, trials, axis=1).mean(axis=1)


def seed_spread(successes: Sequence[int], trials: Sequence[int]) -> dict[str, float]:
    """Mean and sample standard deviation over seeds of the per-seed success rate (sd 0 with one seed)."""
    rates = np.asarray(successes, dtype=np.float64) / np.asarray(trials, dtype=np.float64)
    return {
        "mean_rate": float(rates.mean()),
        "sd_rate": float(rates.std(ddof=1)) if len(rates) > 1 else 0.0,
        "min_rate": float(rates.min()),
        "max_rate": float(rates.max()),
        "seeds": len(rates),
    }


POPULATIONS = ("seen", "unseen")
FAMILY = "every pair of methods, per population (seen; held-out pooled), over their training seeds"


def seed_analysis(
    runs: Mapping[str, Sequence[tuple[int, ClosedLoopResult]]],
    *,
    resamples: int = 2000,
    seed: int = 0,
    confidence: float = 0.95,
) -> dict[str, Any]:
    """Per method and population: each training seed's successes, their mean and spread; per population, every
    pair of methods compared over seeds and trials (compare_over_seeds), Holm-corrected over the population's
    pairs (FAMILY). runs: method -> [(training seed, its closed-loop result)], every result on the same trials."""
    out: dict[str, Any] = {"family": FAMILY, "correction": "holm", "confidence": confidence, "resamples": resamples}
    for population in POPULATIONS:
        outcomes = {m: [trial_outcomes(r, population) for _, r in rs] for m, rs in runs.items()}
        outcomes = {m: o for m, o in outcomes.items() if o and all(o)}
        if not outcomes:
            continue
        keys = shared_trials(*outcomes.values())
        methods = {}
        for method, per_seed in outcomes.items():
            rows = [{"seed": s, "successes": int(sum(o[k] for k in keys)), "trials": len(keys)}
                    for (s, _), o in zip(runs[method], per_seed, strict=True)]  # fmt: skip
            methods[method] = {"per_seed": rows, **seed_spread([r["successes"] for r in rows], [len(keys)] * len(rows))}
        pairs = list(itertools.combinations(outcomes, 2))
        found = [
            compare_over_seeds(outcome_matrix(outcomes[a], keys), outcome_matrix(outcomes[b], keys),
                               resamples=resamples, seed=seed, confidence=confidence)
            for a, b in pairs
        ]  # fmt: skip
        adjusted = holm([c.p_value for c in found]) if found else []
        comparisons = [
            {"a": a, "b": b, **c.to_dict(), "p_holm": p} for (a, b), c, p in zip(pairs, found, adjusted, strict=True)
        ]
        out[population] = {"trials": len(keys), "methods": methods, "comparisons": comparisons}
    return out
