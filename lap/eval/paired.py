"""Two policies' closed-loop outcomes on the same seeded trials, paired, and the exact tests on them.

Trial i of an (embodiment, task) has the same seed, hence the same initial state and flow noise, for every
policy, so two policies' trials pair up; only the discordant pairs carry information. With b trials only
the first policy ("challenger") solved and c only the second ("champion"), H0 "no difference" gives
b ~ Bin(b + c, 1/2): McNemar's exact test, one-sided (the retraining gate) or two-sided (the report).

The report tests a family of such pairs at once and corrects it with Holm's step-down method (`holm`), which
controls the family-wise error rate at alpha under any dependence between the tests (Holm 1979).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from lap.eval.closed_loop import ClosedLoopResult
from lap.eval.intervals import clopper_pearson_bound


@dataclasses.dataclass(frozen=True, kw_only=True)
class PairedTrials:
    """Closed-loop outcomes of two models on the same seeded trials."""

    trials: int
    challenger_successes: int
    champion_successes: int
    challenger_only: int  # b: trials the challenger solved and the champion did not
    champion_only: int  # c: the reverse

    @property
    def improvement(self) -> float:
        return (self.challenger_successes - self.champion_successes) / self.trials

    @property
    def discordant(self) -> int:
        return self.challenger_only + self.champion_only

    def p_value(self) -> float:
        """One-sided exact sign test on the discordant pairs: P(Bin(b + c, 1/2) >= b); 1 when b + c = 0."""
        from scipy import stats

        if self.discordant == 0:
            return 1.0
        return float(stats.binom.sf(self.challenger_only - 1, self.discordant, 0.5))

    def lower_bound(self, confidence: float) -> float | None:
        """One-sided Clopper-Pearson lower bound on P(challenger wins | exactly one model wins)."""
        if self.discordant == 0:
            return None
        return clopper_pearson_bound(self.challenger_only, self.discordant, "lower", confidence)

    def two_sided_p_value(self) -> float:
        """Two-sided exact McNemar test: 2 min(P(X <= b), P(X >= b)) for X ~ Bin(b + c, 1/2), at most 1."""
        from scipy import stats

        n, b = self.discordant, self.challenger_only
        if n == 0:
            return 1.0
        return float(min(1.0, 2 * min(stats.binom.cdf(b, n, 0.5), stats.binom.sf(b - 1, n, 0.5))))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self) | {"improvement": self.improvement, "p_value": self.p_value()}


def trial_outcomes(result: ClosedLoopResult, population: str) -> dict[tuple[str, str, int], bool]:
    """(embodiment, task, seed) -> success, for the population's trials (all, seen or unseen embodiments)."""
    out = {}
    for task in result.tasks:
        if population == "all" or task.seen == (population == "seen"):
            for trial in task.trials:
                out[(task.embodiment, task.task, int(trial["seed"]))] = bool(trial["success"])
    return out


def pair_trials(challenger: ClosedLoopResult, champion: ClosedLoopResult, population: str) -> PairedTrials:
    """Match the two models' trials by (embodiment, task, seed); they must have run the same ones."""
    mine, theirs = trial_outcomes(challenger, population), trial_outcomes(champion, population)
    if set(mine) != set(theirs):
        only = sorted(set(mine) ^ set(theirs))[:5]
        raise ValueError(f"challenger and champion ran different closed-loop trials (e.g. {only}); cannot pair them")
    if not mine:
        raise ValueError(f"no closed-loop trials of the {population!r} embodiments to compare")
    return PairedTrials(
        trials=len(mine),
        challenger_successes=sum(mine.values()),
        champion_successes=sum(theirs.values()),
        challenger_only=sum(mine[k] and not theirs[k] for k in mine),
        champion_only=sum(theirs[k] and not mine[k] for k in mine),
    )


def holm(p_values: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values, in the order given: with p_(1) <= ... <= p_(m) sorted ascending,
    adjusted p_(i) = max over j <= i of min(1, (m - j + 1) p_(j)). Rejecting where adjusted < alpha controls the
    family-wise error rate at alpha (the same decisions as comparing p_(i) with alpha / (m - i + 1) in turn and
    stopping at the first that fails). Ties keep their given order (they get the same adjusted value)."""
    p = np.asarray(p_values, dtype=np.float64)
    if p.ndim != 1 or np.any(~np.isfinite(p)) or np.any((p < 0) | (p > 1)):
        raise ValueError(f"holm: expected a list of p-values in [0, 1], got {list(p_values)}")
    m = len(p)
    order = np.argsort(p, kind="stable")
    stepped = np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * p[order]))
    out = np.empty(m)
    out[order] = stepped
    return out.tolist()
