"""The report's reading (lap.eval.report.significance_sentences, paired_comparisons) on generated outcomes with
known answers: closed-loop pairs corrected by Holm over each population's family, offline differences read only
where their interval over episodes excludes zero."""

from __future__ import annotations

from typing import Any

import pytest

from lap.eval.closed_loop import ClosedLoopResult, TaskSuccess, pooled_estimate
from lap.eval.intervals import estimate_success
from lap.eval.report import MethodResult, ReportData, paired_comparisons, significance_sentences

N = 20
SOLVED = {"x": (12, 20), "y": (6, 20), "z": (0, 20)}  # (seen, unseen) successes of N: trial i solved iff i < k


def _closed(method: str) -> dict[str, Any]:
    tasks = []
    for emb, seen, k in (("panda", True, SOLVED[method][0]), ("ur5e", False, SOLVED[method][1])):
        trials = tuple({"seed": 100_000 + i, "success": i < k} for i in range(N))
        tasks.append(TaskSuccess(embodiment=emb, task="lift", seen=seen, estimate=estimate_success(k, N, u=0.5),
                                 trials=trials, videos=()))  # fmt: skip
    pooled = {w: pooled_estimate([t for t in tasks if t.seen == (w == "seen")], seed=0, method=method, which=w,
                                 confidence=0.95) for w in ("seen", "unseen")}  # fmt: skip
    return ClosedLoopResult(method=method, tasks=tuple(tasks), **pooled).to_dict()


def _interval(estimate: float, low: float, high: float) -> dict[str, Any]:
    return {"estimate": estimate, "low": low, "high": high, "confidence": 0.95, "episodes": 6, "rows": 60,
            "resamples": 1000}  # fmt: skip


def _evaluation(method: str, mse: float, diff: dict[str, Any], decode: dict[str, Any] | None) -> dict[str, Any]:
    unseen = {"action_mse": mse} | ({"decode_direction_accuracy": 0.87} if decode else {})
    differences = {"action_mse": {"mean_chunk": diff}} | ({"decode_direction_accuracy": decode} if decode else {})
    return {"method": method, "action_horizon": 16, "closed_loop": _closed(method),
            "offline": {"seen": {}, "unseen": unseen, "groups": []},
            "offline_intervals": {"confidence": 0.95, "seen": {}, "unseen": {},
                                  "differences": {"seen": {}, "unseen": differences}}}  # fmt: skip


def _data() -> ReportData:
    decode = {"constant_text": _interval(0.16, 0.05, 0.27), "frequent_text": _interval(0.02, -0.04, 0.08)}
    methods = (
        MethodResult(run_id="1", evaluation=_evaluation("x", 0.5, _interval(-0.2, -0.3, -0.1), decode)),
        MethodResult(run_id="2", evaluation=_evaluation("y", 0.68, _interval(-0.02, -0.06, 0.03), None)),
        MethodResult(run_id="3", evaluation=_evaluation("z", 0.9, _interval(0.2, 0.1, 0.3), None)),
    )

    def decoded(score: float, text: str) -> dict[str, Any]:
        return {"offline": {"seen": {}, "unseen": {"decode_direction_accuracy": score}}, "text": text}

    yardsticks = {
        "mean_chunk": {"offline": {"seen": {}, "unseen": {"action_mse": 0.7}}, "action_horizon": 16},
        "constant_text": decoded(0.71, "open gripper"),
        "frequent_text": decoded(0.85, "move up 1 cm"),
    }
    return ReportData(parent_run_id="p", experiment_id="0", tags={}, methods=methods,
                      analyses={"methods": ["x", "y", "z"], "yardsticks": yardsticks})  # fmt: skip


def test_every_pair_of_a_population_is_one_family_corrected_by_holm():
    """Nested outcomes: the discordant pairs are all one way, p = 2 / 2^d. Seen: x-y and y-z have d = 6,
    p = 0.03125 (significant alone), x-z d = 12, p = 0.000488; Holm: 0.00146, then 2 x 0.03125 = 0.0625 for both."""
    pairs = {(p["population"], p["a"], p["b"]): p for p in paired_comparisons(_data())}
    assert len(pairs) == 6 and {p["family_size"] for p in pairs.values()} == {3}
    seen = [pairs["seen", a, b] for a, b in (("x", "y"), ("x", "z"), ("y", "z"))]
    assert [p["p"] for p in seen] == pytest.approx([0.03125, 2 / 2**12, 0.03125])
    assert [p["holm_p"] for p in seen] == pytest.approx([0.0625, 3 * 2 / 2**12, 0.0625])
    unseen = pairs["unseen", "x", "y"]  # every trial solved by both: no discordant pair
    assert (unseen["p"], unseen["holm_p"], unseen["a_only"], unseen["b_only"]) == (1.0, 1.0, 0, 0)


def test_the_reading_names_only_corrected_and_interval_checked_differences():
    seen, unseen, mse, constant, frequent = significance_sentences(_data())
    assert "family: all 3 pairs of policies on these embodiments, Holm-corrected" in seen
    assert "different after correction: x 12/20 vs z 0/20 (Holm p = 0.00146)." in seen
    assert "Not shown different: x 12/20 vs y 6/20 (Holm p = 0.0625); y 6/20 vs z 0/20 (Holm p = 0.0625)." in seen
    assert "different after correction: none." in unseen
    assert "mean-chunk predictor's 0.7" in mse and "read only where it excludes zero" in mse
    assert "x 0.5 (better: difference -0.2 [-0.3, -0.1])" in mse
    assert "y 0.68 (no difference shown: difference -0.02 [-0.06, +0.03])" in mse
    assert "z 0.9 (worse: difference +0.2 [+0.1, +0.3])" in mse
    assert "'open gripper' (constant_text, 0.71 on the same rows" in constant and "x 0.87 (better" in constant
    assert "'move up 1 cm' (frequent_text, 0.85" in frequent and "x 0.87 (no difference shown" in frequent


def test_one_answer_chosen_both_ways_is_read_once():
    """When the train split's most frequent answer is the no-motion answer, the two yardsticks are one: the
    reading names it once, as both."""
    data = _data()
    data.analyses["yardsticks"]["frequent_text"] = data.analyses["yardsticks"]["constant_text"]
    sentences = significance_sentences(data)
    decode = [s for s in sentences if s.startswith("Decode direction accuracy")]
    assert len(decode) == 1
    assert "'open gripper' (constant_text = frequent_text, the train split's most frequent answer, 0.71" in decode[0]
