"""The promotion gate: every criterion must pass for the challenger to become champion.

Absolute criteria (checked on every run, and the only ones when there is no champion yet):
- closed loop: the challenger's success rate over the gated trials >= min_success_rate;
- offline: each gated error <= its max_value, where one is set.

Criteria against the champion (both evaluated in the same retrain, on the same trials and rows):
- closed loop, improvement: challenger rate - champion rate >= min_improvement;
- closed loop, significance (when required): the trials are paired (trial i has the same seed, hence
  the same initial state, for both models), so the exact test is the one-sided sign test on the
  discordant pairs (McNemar's exact test): with b trials only the challenger solved and c only the
  champion solved, H0 "the challenger is no better" gives b ~ Bin(b + c, 1/2). It rejects at
  `confidence` exactly when the one-sided Clopper-Pearson lower bound on b / (b + c)
  (lap.eval.intervals) lies above 1/2;
- offline, no regression: each gated error <= champion's x (1 + max_regression).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from lap.config import ClosedLoopGateConfig, GateConfig, OfflineGateConfig
from lap.eval.closed_loop import ClosedLoopResult
from lap.eval.paired import PairedTrials, pair_trials, trial_outcomes
from lap.retrain.evaluation import Evaluation


@dataclasses.dataclass(frozen=True, kw_only=True)
class Criterion:
    """One check: its name, whether it passed, the measured value, the threshold, and a readable line."""

    name: str
    passed: bool
    value: float | None
    threshold: float | None
    detail: str

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True, kw_only=True)
class GateResult:
    passed: bool
    compared_to: str | None  # the champion version, None on the first run
    criteria: tuple[Criterion, ...]
    paired: PairedTrials | None
    notes: tuple[str, ...] = ()

    @property
    def reasons(self) -> list[str]:
        """The failed criteria's lines when rejected; every criterion's line when passed."""
        failed = [c.detail for c in self.criteria if not c.passed]
        return failed if failed else [c.detail for c in self.criteria] + list(self.notes)

    def to_dict(self) -> dict[str, Any]:
        return {
            "passed": self.passed,
            "compared_to": self.compared_to,
            "criteria": [c.to_dict() for c in self.criteria],
            "paired_trials": None if self.paired is None else self.paired.to_dict(),
            "notes": list(self.notes),
        }


# -- closed loop -------------------------------------------------------------------------------------------


def absolute_success(result: ClosedLoopResult, cfg: ClosedLoopGateConfig) -> Criterion:
    outcomes = trial_outcomes(result, cfg.population)
    if not outcomes:
        raise ValueError(f"no closed-loop trials of the {cfg.population!r} embodiments were run")
    k, n = sum(outcomes.values()), len(outcomes)
    ok = k / n >= cfg.min_success_rate
    detail = f"closed loop ({cfg.population}): success {k}/{n} = {k / n:.3f} {_cmp(ok)} {cfg.min_success_rate:.3f}"
    return Criterion(
        name="closed_loop/min_success_rate", passed=ok, value=k / n, threshold=cfg.min_success_rate, detail=detail
    )


def comparison(paired: PairedTrials, cfg: ClosedLoopGateConfig, confidence: float) -> list[Criterion]:
    """The improvement criterion, and the paired significance test when required."""
    gain = paired.improvement
    ok = gain >= cfg.min_improvement
    detail = (
        f"closed loop ({cfg.population}): {paired.challenger_successes}/{paired.trials} vs champion "
        f"{paired.champion_successes}/{paired.trials} on the same trials: improvement {gain:+.3f} "
        f"{_cmp(ok)} {cfg.min_improvement:+.3f}"
    )
    out = [
        Criterion(name="closed_loop/improvement", passed=ok, value=gain, threshold=cfg.min_improvement, detail=detail)
    ]
    if cfg.require_significance:
        out.append(significance(paired, confidence))
    return out


def significance(paired: PairedTrials, confidence: float) -> Criterion:
    """The one-sided exact paired test: passes when the challenger is better at `confidence`."""
    bound, p = paired.lower_bound(confidence), paired.p_value()
    ok = bound is not None and bound > 0.5
    shown = "none (no trial that exactly one model solved)" if bound is None else f"{bound:.3f}"
    detail = (
        f"closed loop paired sign test: challenger-only {paired.challenger_only}, champion-only "
        f"{paired.champion_only}, p = {p:.4f}; {confidence:.0%} lower bound on the challenger's share {shown} "
        f"{'>' if ok else 'not >'} 0.5"
    )
    return Criterion(name="closed_loop/significance", passed=ok, value=p, threshold=1.0 - confidence, detail=detail)


# -- offline --------------------------------------------------------------------------------------------


def offline_criteria(challenger: Evaluation, champion: Evaluation | None, cfg: OfflineGateConfig) -> list[Criterion]:
    out = []
    for key in cfg.metrics:
        value = challenger.offline_value(key)
        if value is None:
            detail = f"offline {key}: the challenger has no value (its variant does not compute it)"
            out.append(Criterion(name=f"offline/{key}", passed=False, value=None, threshold=None, detail=detail))
            continue
        if key in cfg.max_value:
            ceiling = cfg.max_value[key]
            ok = value <= ceiling
            detail = f"offline {key}: {value:.4f} {_cmp(ok, '<=', '>')} max {ceiling:.4f}"
            out.append(
                Criterion(name=f"offline/{key}/max_value", passed=ok, value=value, threshold=ceiling, detail=detail)
            )
        if champion is not None:
            out.append(_regression(key, value, champion.offline_value(key), cfg.max_regression))
    return out


def _regression(key: str, value: float, reference: float | None, tolerance: float) -> Criterion:
    name = f"offline/{key}/regression"
    if reference is None:
        detail = f"offline {key}: the champion has no value to compare with"
        return Criterion(name=name, passed=False, value=value, threshold=None, detail=detail)
    limit = reference * (1.0 + tolerance)
    ok = value <= limit
    change = (value - reference) / reference if reference > 0 else float("inf") if value > 0 else 0.0
    detail = (
        f"offline {key}: {value:.4f} vs champion {reference:.4f} ({change:+.1%}) "
        f"{_cmp(ok, '<=', '>')} {limit:.4f} (tolerance {tolerance:.1%})"
    )
    return Criterion(name=name, passed=ok, value=value, threshold=limit, detail=detail)


def _cmp(ok: bool, good: str = ">=", bad: str = "<") -> str:
    return good if ok else bad


# -- the decision -------------------------------------------------------------------------------------------


def decide(challenger: Evaluation, champion: Evaluation | None, gate: GateConfig) -> GateResult:
    """Apply every criterion; champion None (the first run) leaves only the absolute ones."""
    criteria: list[Criterion] = []
    notes: list[str] = []
    paired = None
    if challenger.closed_loop is None:
        notes.append("closed loop disabled (evaluation.closed_loop.enabled: false): success not gated")
    else:
        criteria.append(absolute_success(challenger.closed_loop, gate.closed_loop))
        if champion is not None:
            if champion.closed_loop is None:
                raise ValueError(f"champion version {champion.version} has no closed-loop result to compare with")
            paired = pair_trials(challenger.closed_loop, champion.closed_loop, gate.closed_loop.population)
            criteria += comparison(paired, gate.closed_loop, gate.confidence)
    criteria += offline_criteria(challenger, champion, gate.offline)
    if champion is None:
        notes.append("no champion yet: only the absolute thresholds apply")
    return GateResult(
        passed=all(c.passed for c in criteria),
        compared_to=None if champion is None else champion.version,
        criteria=tuple(criteria),
        paired=paired,
        notes=tuple(notes),
    )
