"""Closed-loop evaluation of a tiny checkpoint in real robosuite physics: seeds, intervals, videos."""

from __future__ import annotations

import dataclasses
from typing import Any

import av
import pytest
import torch

from lap.config import ClosedLoopConfig, ClosedLoopEvalConfig, LanguageActionConfig
from lap.eval.closed_loop import ClosedLoopResult, run_closed_loop
from lap.eval.intervals import clopper_pearson, randomization, umau_interval
from lap.language_action import NormStats
from lap.model import build_model, load_tokenizer
from tests.helpers import shards as shard_fixtures

pytestmark = [pytest.mark.sim, pytest.mark.usefixtures("one_thread")]

CFG = ClosedLoopEvalConfig(
    seen_embodiments=("panda",),
    unseen_embodiments=("ur5e",),
    tasks=("lift",),
    trials=ClosedLoopConfig(num_trials=2, time_limit_s=0.8, num_videos=1, seed=77),
    flow_steps=2,
)


@dataclasses.dataclass
class Bundle:
    model: Any
    tokenizer: Any
    norm_stats: NormStats
    fast_tokenizer: Any = None


@pytest.fixture(scope="module")
def bundles(tmp_path_factory) -> dict[str, Bundle]:
    _, out, _ = shard_fixtures.cached_build(tmp_path_factory)
    shards = out / "shards"
    tok = load_tokenizer(shards / "tokenizers" / "text")
    norm = NormStats.load(shards / "stats" / "global.json")
    torch.manual_seed(0)
    return {v: Bundle(build_model("tiny", "cpu", variant=v, tokenizer=tok), tok, norm) for v in ("lap", "pi0")}


def test_every_method_meets_the_same_trials_and_gets_intervals(bundles, tmp_path) -> None:
    lang = LanguageActionConfig()
    results = {
        method: run_closed_loop(b, CFG, lang, method=method, video_dir=tmp_path / method)
        for method, b in bundles.items()
    }
    for result in results.values():
        expected = [("panda", "lift", True), ("ur5e", "lift", False)]
        assert [(t.embodiment, t.task, t.seen) for t in result.tasks] == expected
        for t in result.tasks:
            assert [trial["seed"] for trial in t.trials] == [77, 78]  # the same initial states for every method
            assert all(trial["steps"] <= 8 for trial in t.trials)  # 0.8 s at 10 fps
            est = t.estimate
            assert est.trials == 2 and est.successes == sum(trial["success"] for trial in t.trials)
            assert (est.cp_low, est.cp_high) == clopper_pearson(est.successes, 2)
            assert (est.umau_low, est.umau_high) == umau_interval(est.successes, 2, est.u)
            assert len(t.videos) == 1
            with av.open(t.videos[0]) as container:
                assert container.streams.video[0].frames > 0 or sum(1 for _ in container.decode(video=0)) > 0
        assert result.seen.trials == 2 and result.unseen.trials == 2
        assert ClosedLoopResult.from_dict(result.to_dict()) == result
    # The randomization is a hash of (seed, method, embodiment, task, trials), drawn before any trial: never redrawn.
    for method, result in results.items():
        for t in result.tasks:
            assert t.estimate.u == randomization(77, method, t.embodiment, t.task, "2")


def test_unknown_embodiment_is_named(bundles) -> None:
    with pytest.raises(ValueError, match="unknown embodiment 'r2d2'"):
        run_closed_loop(bundles["lap"], CFG, LanguageActionConfig(), method="lap", embodiments=[("r2d2", False)])
