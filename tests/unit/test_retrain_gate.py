"""The promotion gate on hand-made evaluations: the paired sign test, the improvement, offline regressions, the
absolute thresholds of a first run. Numbers here are chosen by hand so each expectation can be checked on paper."""

from __future__ import annotations

import pytest

from lap.config import ClosedLoopGateConfig, GateConfig, OfflineGateConfig
from lap.eval.closed_loop import ClosedLoopResult, TaskSuccess
from lap.eval.intervals import estimate_success
from lap.eval.paired import PairedTrials, pair_trials, trial_outcomes
from lap.retrain.evaluation import Evaluation
from lap.retrain.gate import decide


def closed_loop(outcomes: dict[tuple[str, bool], list[bool]], seed: int = 100) -> ClosedLoopResult:
    """Trials per (embodiment, seen) on lift, trial i with seed `seed + i` (as lap.eval.closed_loop runs them)."""
    tasks = []
    for (embodiment, seen), wins in outcomes.items():
        trials = tuple({"seed": seed + i, "success": w, "steps": 5, "seconds": 0.5} for i, w in enumerate(wins))
        estimate = estimate_success(sum(wins), len(wins), u=0.5)
        tasks.append(TaskSuccess(embodiment=embodiment, task="lift", seen=seen, estimate=estimate, trials=trials,
                                 videos=()))  # fmt: skip
    return ClosedLoopResult(method="retrain", tasks=tuple(tasks), seen=None, unseen=None)


def offline(mse: float) -> dict:
    return {"seen": {"action_mse": mse, "flow_loss": 0.5}, "unseen": {"action_mse": mse * 1.1}, "groups": []}


def evaluation(version: str, wins: list[bool], mse: float = 1.0, *, unseen_wins: list | None = None) -> Evaluation:
    outcomes = {("panda", True): wins}
    if unseen_wins is not None:
        outcomes[("ur5e", False)] = unseen_wins
    return Evaluation(version=version, method="lap", step=10, offline=offline(mse), closed_loop=closed_loop(outcomes))


def gate(**closed: object) -> GateConfig:
    return GateConfig(closed_loop=ClosedLoopGateConfig(**closed), offline=OfflineGateConfig(max_regression=0.05))


T, F = True, False


def test_pairing_counts_discordant_trials_by_seed() -> None:
    chal = closed_loop({("panda", True): [T, T, F, T, F]})
    champ = closed_loop({("panda", True): [T, F, T, F, F]})
    paired = pair_trials(chal, champ, "all")
    assert (paired.trials, paired.challenger_successes, paired.champion_successes) == (5, 3, 2)
    assert (paired.challenger_only, paired.champion_only) == (2, 1)  # seeds 101, 103 vs 102
    assert paired.improvement == pytest.approx(0.2)
    assert paired.p_value() == pytest.approx(0.5)  # P(Bin(3, 1/2) >= 2) = 4/8


def test_sign_test_by_hand() -> None:
    five = PairedTrials(trials=10, challenger_successes=5, champion_successes=0, challenger_only=5, champion_only=0)
    assert five.p_value() == pytest.approx(1 / 32)
    assert five.lower_bound(0.95) == pytest.approx(0.05 ** (1 / 5))  # 0.549 > 0.5: significant
    four = PairedTrials(trials=10, challenger_successes=4, champion_successes=0, challenger_only=4, champion_only=0)
    assert four.p_value() == pytest.approx(1 / 16)
    assert four.lower_bound(0.95) == pytest.approx(0.05 ** (1 / 4))  # 0.473: not significant
    none = PairedTrials(trials=10, challenger_successes=3, champion_successes=3, challenger_only=0, champion_only=0)
    assert none.p_value() == 1.0 and none.lower_bound(0.95) is None


def test_interval_rule_is_the_exact_test() -> None:
    """The Clopper-Pearson lower bound on b / (b + c) exceeds 1/2 exactly when the one-sided p-value is below alpha."""
    for n in range(1, 25):
        for b in range(n + 1):
            paired = PairedTrials(trials=n, challenger_successes=b, champion_successes=n - b, challenger_only=b,
                                  champion_only=n - b)  # fmt: skip
            assert (paired.lower_bound(0.9) > 0.5) == (paired.p_value() < 0.1), (b, n)


def test_significant_improvement_promotes_and_a_small_one_does_not() -> None:
    champ = evaluation("1", [F] * 10)
    strong = decide(evaluation("2", [T] * 5 + [F] * 5), champ, gate(min_improvement=0.05, require_significance=True))
    assert strong.passed and strong.compared_to == "1"
    assert [c.name for c in strong.criteria][:3] == [
        "closed_loop/min_success_rate", "closed_loop/improvement", "closed_loop/significance",
    ]  # fmt: skip
    weak = decide(evaluation("2", [T] * 4 + [F] * 6), champ, gate(min_improvement=0.05, require_significance=True))
    assert not weak.passed
    assert len(weak.reasons) == 1 and weak.reasons[0].startswith("closed loop paired sign test")
    assert "p = 0.0625" in weak.reasons[0]


def test_improvement_margin_without_significance() -> None:
    champ = evaluation("1", [T, F, F, F])
    tie = decide(evaluation("2", [F, T, F, F]), champ, gate(min_improvement=0.0, require_significance=False))
    assert tie.passed  # 1/4 vs 1/4: no drop allowed, no gain required
    short = decide(evaluation("2", [F, T, F, F]), champ, gate(min_improvement=0.25, require_significance=False))
    assert not short.passed and "improvement +0.000 < +0.250" in short.reasons[0]
    drop = decide(evaluation("2", [F, F, F, F]), champ, gate(min_improvement=-0.25, require_significance=False))
    assert drop.passed  # a tolerated drop of one trial in four


def test_offline_regression_tolerance() -> None:
    champ = evaluation("1", [F, F], mse=1.0)
    cfg = gate(min_improvement=0.0, require_significance=False)
    assert decide(evaluation("2", [F, F], mse=1.04), champ, cfg).passed  # +4% <= 5%
    worse = decide(evaluation("2", [F, F], mse=1.06), champ, cfg)
    assert not worse.passed
    assert [r.split(":")[0] for r in worse.reasons] == ["offline seen/action_mse", "offline unseen/action_mse"]
    assert "+6.0%" in worse.reasons[0]


def test_first_run_uses_only_the_absolute_thresholds() -> None:
    cfg = GateConfig(
        closed_loop=ClosedLoopGateConfig(min_success_rate=0.5),
        offline=OfflineGateConfig(max_value={"seen/action_mse": 2.0}),
    )
    ok = decide(evaluation("1", [T, F], mse=1.5), None, cfg)
    assert ok.passed and ok.compared_to is None and ok.paired is None
    assert {c.name for c in ok.criteria} == {"closed_loop/min_success_rate", "offline/seen/action_mse/max_value"}
    assert "no champion yet" in " ".join(ok.notes)
    low = decide(evaluation("1", [F, F], mse=1.5), None, cfg)
    assert not low.passed and low.reasons == ["closed loop (all): success 0/2 = 0.000 < 0.500"]
    high = decide(evaluation("1", [T, T], mse=2.5), None, cfg)
    assert not high.passed and high.reasons == ["offline seen/action_mse: 2.5000 > max 2.0000"]


def test_population_selects_embodiments() -> None:
    result = closed_loop({("panda", True): [T, F], ("ur5e", False): [F, F, T]})
    assert sorted(trial_outcomes(result, "unseen")) == [("ur5e", "lift", s) for s in (100, 101, 102)]
    assert len(trial_outcomes(result, "seen")) == 2 and len(trial_outcomes(result, "all")) == 5
    champ = evaluation("1", [T, T], unseen_wins=[F, F, F])
    chal = evaluation("2", [F, F], unseen_wins=[T, T, T])
    cfg = gate(population="unseen", min_improvement=0.5, require_significance=False)
    assert decide(chal, champ, cfg).passed  # the seen arm got worse, but only the held-out one is gated


def test_unpaired_trials_and_missing_metrics_are_errors_or_failures() -> None:
    champ = evaluation("1", [F, F, F])
    with pytest.raises(ValueError, match="different closed-loop trials"):
        decide(evaluation("2", [F, F]), champ, gate())
    chal = evaluation("2", [F, F, F])
    chal.offline["unseen"].pop("action_mse")
    result = decide(chal, champ, gate(min_improvement=0.0, require_significance=False))
    assert not result.passed and "the challenger has no value" in result.reasons[0]


def test_closed_loop_disabled_gates_offline_only() -> None:
    chal = Evaluation(version="2", method="lap", step=1, offline=offline(1.0), closed_loop=None)
    champ = Evaluation(version="1", method="lap", step=1, offline=offline(2.0), closed_loop=None)
    result = decide(chal, champ, gate())
    assert result.passed and all(c.name.startswith("offline/") for c in result.criteria)
    assert any("closed loop disabled" in n for n in result.notes)
