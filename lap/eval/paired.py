"""Two policies' closed-loop outcomes on the same seeded trials, paired, and the exact tests on them.

Trial i of an (embodiment, task) has the same seed, hence the same initial state and flow noise, for every
policy, so two policies' trials pair up; only the discordant pairs carry information. With b trials only
the first policy ("challenger") solved and c only the second ("champion"), H0 "no difference" gives
b ~ Bin(b + c, 1/2): McNemar's exact test, one-sided (the retraining gate) or two-sided (the report).

Non-inferiority (`PairedTrials.noninferiority`): H0 "the challenger's success rate is lower by the margin or
more", Delta = p_challenger - p_champion <= -margin, against Delta > -margin, by Tango's score test for paired
proportions (Tango 1998, Stat Med 17:891; the score statistic with the restricted maximum-likelihood estimate
of the discordant cell under H0), and its one-sided score confidence bound on Delta (the test rejects exactly
when the bound lies above -margin).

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

    def tango_z(self, delta0: float) -> float:
        """Tango's score statistic for H0: Delta = delta0 (-1 < delta0 < 1), with b = challenger_only,
        c = champion_only, n = trials:

            Z = (b - c - n delta0) / sqrt(n (2 q + delta0 (1 - delta0)))
            q = (-B + sqrt(B^2 + 8 n c delta0 (1 - delta0))) / (4 n),  B = -(b + c) + (2n - b + c) delta0

        q: the restricted MLE of P(champion only) under H0. At delta0 = 0 it is McNemar's (b - c) / sqrt(b + c)."""
        if not -1.0 < delta0 < 1.0:
            raise ValueError(f"tango_z: delta0 must lie in (-1, 1), got {delta0}")
        n, b, c = self.trials, self.challenger_only, self.champion_only
        big_b = -(b + c) + (2 * n - b + c) * delta0
        q = (-big_b + np.sqrt(big_b**2 + 8 * n * c * delta0 * (1 - delta0))) / (4 * n)
        var = n * (2 * q + delta0 * (1 - delta0))
        diff = b - c - n * delta0
        if var <= 0:
            return float(np.copysign(np.inf, diff)) if diff else 0.0
        return float(diff / np.sqrt(var))

    def tango_lower_bound(self, confidence: float) -> float:
        """One-sided Tango score lower confidence bound on Delta: the smallest delta0 with Z(delta0) <= z_conf
        (Z decreases in delta0; bisection to 1e-9)."""
        from scipy import stats

        z = float(stats.norm.ppf(confidence))
        lo, hi = -1.0 + 1e-12, self.improvement
        if self.tango_z(lo) <= z:
            return -1.0
        for _ in range(100):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if self.tango_z(mid) > z else (lo, mid)
            if hi - lo < 1e-9:
                break
        return float(hi)

    def noninferiority(self, margin: float, alpha: float = 0.05) -> dict[str, Any]:
        """Tango's one-sided score test of H0: Delta <= -margin at level alpha: z, p = 1 - Phi(z), the
        (1 - alpha) lower bound on Delta, and whether non-inferiority is shown (p < alpha)."""
        from scipy import stats

        if not 0 < margin < 1 or not 0 < alpha < 0.5:
            raise ValueError(f"noninferiority: margin in (0, 1) and alpha in (0, 0.5), got {margin}, {alpha}")
        z = self.tango_z(-margin)
        p = float(stats.norm.sf(z))
        return {
            "test": "Tango score test, paired proportions, one-sided",
            "margin": margin,
            "alpha": alpha,
            "difference": self.improvement,
            "z": z,
            "p_value": p,
            "lower_bound": self.tango_lower_bound(1 - alpha),
            "noninferior": p < alpha,
        }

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
    keys = sorted(mine)
    return paired_outcomes([mine[k] for k in keys], [theirs[k] for k in keys])


def paired_outcomes(challenger: Sequence[bool], champion: Sequence[bool]) -> PairedTrials:
    """The counts of two policies' successes on the same trials, given in the same (seed) order."""
    if len(challenger) != len(champion) or not challenger:
        raise ValueError(
            "paired outcomes: expected two equally long, non-empty sequences, "
            f"got {len(challenger)} and {len(champion)}"
        )
    pairs = [(bool(a), bool(b)) for a, b in zip(challenger, champion, strict=True)]
    return PairedTrials(
        trials=len(pairs),
        challenger_successes=sum(a for a, _ in pairs),
        champion_successes=sum(b for _, b in pairs),
        challenger_only=sum(a and not b for a, b in pairs),
        champion_only=sum(b and not a for a, b in pairs),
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
