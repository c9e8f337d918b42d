"""The report's seed lines: the trial seeds and their role on the closed-loop tables, and the training-seeds
section (lap.eval.report, analyses["seeds"] from lap.eval.seeds.seed_analysis)."""

from __future__ import annotations

import numpy as np

from lap.eval.closed_loop import ClosedLoopResult, TaskSuccess
from lap.eval.intervals import estimate_success
from lap.eval.page import to_markdown
from lap.eval.report import ReportData, _training_seeds, seeds_sentence
from lap.eval.seeds import seed_analysis


def _result(rng, method: str, seen_rate: float, unseen_rate: float) -> ClosedLoopResult:
    tasks = []
    for emb, seen, rate in (("panda", True, seen_rate), ("ur5e", False, unseen_rate)):
        ok = rng.random(30) < rate
        trials = tuple({"seed": 100_000 + i, "success": bool(s)} for i, s in enumerate(ok))
        tasks.append(TaskSuccess(embodiment=emb, task="lift", seen=seen, estimate=estimate_success(int(ok.sum()), 30,
                                 u=0.5), trials=trials, videos=()))  # fmt: skip
    return ClosedLoopResult(method=method, tasks=tuple(tasks), seen=None, unseen=None)


def _data(seeds: dict) -> ReportData:
    trial_seeds = {"trial_seeds": [100_000, 100_029], "role": "test", "recorded_seeds_checked": 215,
                   "seed_ranges": {"tuning": [1000, 99_999], "test": [100_000, 199_999]}}  # fmt: skip
    return ReportData(parent_run_id="p", experiment_id="0", tags={}, methods=(),
                      analyses={"seeds": seeds, "trial_seeds": trial_seeds})  # fmt: skip


def test_every_closed_loop_table_names_its_seeds_and_their_role():
    text = seeds_sentence(_data({}).analyses)
    assert "Trial seeds 100000-100029" in text and "test seeds: nothing was chosen on them" in text
    assert "tuning 1000-99999, test 100000-199999" in text and "215 recorded demonstrations' seeds" in text
    tuning = {"trial_seeds": {"trial_seeds": [1000, 1019], "role": "tuning"}}
    assert "tuning seeds: not a result" in seeds_sentence(tuning)


def test_one_seed_per_method_is_said_plainly():
    rng = np.random.default_rng(0)
    doc = seed_analysis({"lap": [(0, _result(rng, "lap", 0.5, 0.3))], "pi0": [(0, _result(rng, "pi0", 0.3, 0.3))]},
                        resamples=200)  # fmt: skip
    md = to_markdown("r", _training_seeds(_data(doc)))
    assert "One training seed per method" in md and "counts the variance of the trials only" in md


def test_several_seeds_give_per_seed_rows_spread_and_corrected_pairs():
    rng = np.random.default_rng(1)
    runs = {
        "lap": [(s, _result(rng, "lap", 0.9, 0.4)) for s in range(3)],
        "pi05_fast": [(s, _result(rng, "pi05_fast", 0.1, 0.4)) for s in range(3)],
        "pi0": [(0, _result(rng, "pi0", 0.5, 0.4))],
    }
    doc = seed_analysis(runs, resamples=500)
    md = to_markdown("r", _training_seeds(_data(doc)))
    lap = doc["seen"]["methods"]["lap"]
    assert f"{lap['per_seed'][2]['successes']}/30 (seed 2)" in md and f"{lap['sd_rate']:.3f}" in md
    assert "Holm" in md and "every pair of methods, per population" in md
    assert "lap above pi05_fast (seen, Holm p" in md  # 0.9 against 0.1 on 30 trials x 3 seeds
    assert "pi05_fast above" not in md and "(unseen, Holm p" not in md  # the same rate held out: nothing read
