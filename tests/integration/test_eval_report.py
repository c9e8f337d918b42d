"""The report from MLflow alone (real SQLite store), rendered in headless Chromium.

Chromium is the Debian package: `apt-get update && apt-get install -y --no-install-recommends chromium`.
Without it the browser checks are skipped locally, and fail when CI=true or LAP_REQUIRE_CHROMIUM=1.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lap.config import Params, ReportConfig, TrackingConfig, TsneConfig
from lap.eval import analyses as an
from lap.eval import browser
from lap.eval.closed_loop import ClosedLoopResult, TaskSuccess, pooled_estimate
from lap.eval.intervals import clopper_pearson, estimate_success, randomization
from lap.eval.mlflow_log import EvalRuns
from lap.eval.offline import GroupResult, OfflineResult, RowValues, offline_intervals
from lap.eval.report import ANALYSES_FILE, EVALUATION_FILE, METHOD_ROLE
from lap.eval.runs import CheckpointRef, evaluation_record
from pipelines import report as report_stage

METHODS = ("lap", "pi05_fast", "pi0")
SUCCESSES = {"lap": (4, 3), "pi05_fast": (3, 1), "pi0": (2, 0), "blind_expert": (1, 0)}  # (seen, unseen) of 5


@pytest.fixture(scope="module")
def chromium() -> str:
    path = browser.find_chromium()
    if path is None:
        message = f"headless Chromium not installed; install it with: {browser.INSTALL_HINT}"
        if os.environ.get("CI") == "true" or os.environ.get("LAP_REQUIRE_CHROMIUM") == "1":
            pytest.fail(message)
        pytest.skip(message)
    return path


def _offline(rng: np.random.Generator) -> OfflineResult:
    def metrics() -> dict[str, float | None]:
        ranges = {
            "flow_loss": (0.5, 1),
            "ce_loss": (1, 3),
            "action_l2": (0.1, 0.3),
            "translation_error_m": (0.01, 0.05),
        }
        return {name: float(rng.uniform(*r)) for name, r in ranges.items()}

    groups = (
        GroupResult(split="val", dataset="sim", embodiment="panda", seen=True, num_samples=12, metrics=metrics()),
        GroupResult(split="eval/ur5e", dataset="sim", embodiment="ur5e", seen=False, num_samples=9, metrics=metrics()),
    )
    rows = {}  # per-row values behind the intervals: 3 episodes per split, the same rows for every method
    for which, g in zip(("seen", "unseen"), groups, strict=True):
        values = {"action_mse": rng.uniform(0.1, 0.3, g.num_samples), "action_l2": rng.uniform(0.1, 0.3, g.num_samples)}
        rows[which] = RowValues(
            rows=tuple(f"{g.split}/{i}" for i in range(g.num_samples)),
            episodes=tuple(f"ep{i % 3}" for i in range(g.num_samples)),
            values={"decode_direction_accuracy": np.full(g.num_samples, np.nan), **values},
        )
        g.metrics.update({k: float(v.mean()) for k, v in values.items()})
    return OfflineResult(groups=groups, seen=groups[0].metrics, unseen=groups[1].metrics, skipped_vqa_rows={},
                         embeddings=None, row_values=rows)  # fmt: skip


def _closed(method: str) -> ClosedLoopResult:
    tasks = []
    for emb, seen, k in (("panda", True, SUCCESSES[method][0]), ("ur5e", False, SUCCESSES[method][1])):
        est = estimate_success(k, 5, u=randomization(1000, method, emb, "lift"))
        trials = tuple(
            {"seed": 1000 + i, "success": i < k, "steps": 40, "seconds": 4.0, "wall_seconds": 2.5} for i in range(5)
        )
        tasks.append(TaskSuccess(embodiment=emb, task="lift", seen=seen, estimate=est, trials=trials, videos=()))
    pooled = {w: pooled_estimate([t for t in tasks if t.seen == (w == "seen")], seed=1000, method=method, which=w,
                                 confidence=0.95) for w in ("seen", "unseen")}  # fmt: skip
    return ClosedLoopResult(method=method, tasks=tuple(tasks), **pooled)


def _training_run(tracking: TrackingConfig, method: str) -> str:
    """A training run with a validation history (what the report draws as learning curves)."""
    from lap.tracking import create_run, make_client, run_tags

    tags = run_tags(method=method, preset="tiny", stage="pretrain", dataset="sim")
    run_id = create_run(tracking, f"{method}-tiny-train", tags, run_key=f"train-{method}")
    client = make_client(tracking)
    for step, loss in ((100, 0.5), (200, 0.3), (300, 0.2)):
        client.log_metric(run_id, "val/flow_loss", loss, step=step)
        client.log_metric(run_id, "val/token_accuracy", 1 - loss, step=step)
    client.set_terminated(run_id)
    return run_id


def _log_evaluation(tracking: TrackingConfig, root: Path) -> str:
    """An evaluation in the evaluate stage's MLflow layout, made of the real result records."""
    rng = np.random.default_rng(0)
    runs = EvalRuns(tracking, "report-test", "sim")
    runs.start("tiny")
    mean_chunk = _offline(rng)
    for method in METHODS:
        ref = CheckpointRef(method=method, preset="tiny", path=root, step=10, run_id=_training_run(tracking, method),
                            experiment_id=None, manifest=root / f"{method}.json")  # fmt: skip
        vectors = rng.normal(size=(24, 8))
        tsne = None
        if method != "pi0":
            labels = np.array(["panda"] * 12 + ["ur5e"] * 12)
            tsne = an.tsne_analysis(vectors, labels, labels == "panda", TsneConfig(perplexity=5.0, max_iter=250))
        weights = {"weights": "ema", "step": 10, "num_steps": 10,
                   "ema": {"decay": 0.5, "start_step": 2, "schedule": "constant"}}  # fmt: skip
        offline = _offline(rng)
        record = evaluation_record(ref, num_parameters=1000, offline=offline, closed_loop=_closed(method),
                                   tsne=tsne, weights=weights)  # fmt: skip
        against = {m: {"mean_chunk": mean_chunk} for m in ("action_l2", "action_mse")}
        record["offline_intervals"] = offline_intervals(offline, against, resamples=200, seed=0, confidence=0.95)
        path = root / method / EVALUATION_FILE
        path.parent.mkdir(parents=True)
        path.write_text(json.dumps(record))
        with runs.child_run(method, ref, METHOD_ROLE) as run_id:
            runs.log(run_id, {"closed_loop/unseen/success_rate": record["closed_loop"]["unseen"]["rate"]}, [path])
    ref = CheckpointRef(method="lap", preset="tiny", path=root, step=5, run_id=None, experiment_id=None,
                        manifest=root / "ft.json")  # fmt: skip
    curve = [an.CurvePoint(method="lap", x=n, estimate=estimate_success(k, 4, u=0.5)) for n, k in ((2, 1), (4, 3))]
    scaling = [an.ScalingPoint(method="lap", preset=p, num_parameters=s, token_val_loss=v, flow_val_loss=v / 2)
               for p, s, v in (("scale-s", 10**5, 2.0), ("scale-m", 10**6, 1.5))]  # fmt: skip
    yardsticks = {
        "blind_expert": {"closed_loop": _closed("blind_expert").to_dict()},
        "mean_chunk": {"offline": mean_chunk.to_dict(), "action_horizon": 16},
        "zero_chunk": {"offline": _offline(rng).to_dict()},
        "constant_text": {"offline": {"seen": {"decode_direction_accuracy": 0.7}, "groups": [],
                                      "unseen": {"decode_direction_accuracy": 0.71}}, "text": "open gripper"},
        "frequent_text": {"offline": {"seen": {"decode_direction_accuracy": 0.8}, "groups": [],
                                      "unseen": {"decode_direction_accuracy": 0.75}}, "text": "move up 1 cm"},
    }  # fmt: skip
    analyses = {"methods": list(METHODS), "yardsticks": yardsticks, "data_efficiency": an.curve_rows(curve),
                "compute_efficiency": an.curve_rows(curve), "scaling": an.scaling_rows(scaling),
                "stage_seconds": {"sim": 120.0, "pretrain@lap-tiny": 300.0, "evaluate": 200.0},
                "config": {"preset": ref.preset}}  # fmt: skip
    (root / ANALYSES_FILE).write_text(json.dumps(analyses))
    runs.log(runs.parent, {}, [root / ANALYSES_FILE])
    runs.end(runs.parent)
    return runs.parent


@pytest.fixture(scope="module")
def reported(tmp_path_factory) -> tuple[Params, str, dict]:
    root = tmp_path_factory.mktemp("report")
    store = root / "mlflow"
    tracking = TrackingConfig(uri=f"sqlite:///{store}/mlflow.db", store_dir=str(store), experiment_prefix="rt",
                              log_system_metrics=False)  # fmt: skip
    store.mkdir()
    evaluation = root / "evaluation"
    parent = _log_evaluation(tracking, evaluation)
    shutil.rmtree(evaluation)  # the report must need nothing but MLflow
    params = Params(tracking=tracking, report=ReportConfig(out_dir=str(root / "out"), ui_url="http://mlflow.test"))
    return params, parent, report_stage.run(params, run_id=parent)


def test_report_lists_every_method_with_the_runs_numbers(reported) -> None:
    params, parent, paths = reported
    md = Path(paths["markdown"]).read_text()
    comparison = md.split("## Comparison of methods")[1].split("## ")[0]
    for method in METHODS:
        seen, unseen = SUCCESSES[method]
        row = next(line for line in comparison.splitlines() if line.startswith(f"| {method} |"))
        assert f"{seen}/5 ({100 * seen // 5}%)" in row and f"{unseen}/5 ({100 * unseen // 5}%)" in row
        low, high = clopper_pearson(seen, 5)
        assert f"[{low:.2f}, {high:.2f}]" in row  # the seen pool is one task here, so its interval is that task's
    assert "http://mlflow.test/#/experiments/" in md and parent in md
    assert "## Data efficiency" in md and "## Scaling with model size" in md and "25" in md  # 25% drop 2.0 -> 1.5
    # The yardsticks have rows of their own, and the weights evaluated are named.
    assert "| blind_expert |" in comparison and "1/5 (20%)" in comparison
    assert "| mean_chunk |" in comparison and "| zero_chunk |" in comparison
    assert "EMA 0.5 from step 2" in comparison


def test_report_reads_the_numbers_learning_curves_and_stage_times(reported) -> None:
    _, _, paths = reported
    md = Path(paths["markdown"]).read_text()
    reading = md.split("## What the numbers say")[1].split("## ")[0]
    # 4/5 vs 2/5 on the same seeds: 2 discordant trials, two-sided exact p = 0.5; Holm over the 6 seen pairs of the
    # 4 policies (the smallest p, 0.25 of lap vs blind_expert, x 6 > 1): every adjusted p is 1.
    assert "family: all 6 pairs of policies on these embodiments, Holm-corrected" in reading
    assert "Not shown different: " in reading and "lap 4/5 vs pi0 2/5 (Holm p = 1)" in reading
    assert "| seen | lap | pi0 | 4/5 | 2/5 | 2 | 0 | 0.5 | 1 | no |" in md  # raw and Holm p side by side
    assert "action_mse against the mean-chunk predictor's" in reading and "interval over episodes" in reading
    intervals = md.split("### Offline intervals over episodes")[1].split("## ")[0]
    assert "| lap | unseen | action_mse |" in intervals and "mean_chunk: " in intervals
    offline = md.split("## Offline metrics")[1].split("### ")[0]
    assert "| constant_text | unseen |" in offline and "| frequent_text | seen |" in offline
    learning = md.split("## Learning curves")[1].split("## ")[0]
    assert "| lap | 300 | 0.5 | 0.2 | 0.8 |" in learning
    assert Path(paths["figure_learning"]).is_file()
    times = md.split("## Where the time went")[1]
    assert "| pretrain@lap-tiny | 300 | 5.0 |" in times and "| total | 620 | 10.3 |" in times
    assert "| lap | 10 | 25 | 2.5 |" in times  # closed loop: 2 arms x 5 trials of 2.5 s each


def test_report_is_logged_to_mlflow(reported) -> None:
    from mlflow import MlflowClient

    params, parent, paths = reported
    client = MlflowClient(params.tracking.uri)
    assert client.get_run(parent).data.tags["report_run_id"] == paths["report_run_id"]
    names = {a.path for a in client.list_artifacts(paths["report_run_id"], "report")}
    assert {"report/report.html", "report/report.md", "report/figures"} <= names


def _non_white_fraction(png: Path) -> float:
    pixels = np.asarray(Image.open(png).convert("RGB"), dtype=np.int16)
    return float((np.abs(pixels - 255).sum(axis=-1) > 30).mean())


def test_html_renders_in_headless_chromium(reported, chromium, tmp_path) -> None:
    _, _, paths = reported
    html_path = Path(paths["html"])
    dom = browser.dump_dom(html_path)
    table = re.search(r'<table id="comparison">(.*?)</table>', dom, re.S)
    assert table, "the comparison table is missing from the rendered page"
    rows = re.findall(r"<tr>(.*?)</tr>", table.group(1), re.S)
    names = [re.search(r"<td>(.*?)</td>", r).group(1) for r in rows[1:]]
    assert names == [*METHODS, "blind_expert", "mean_chunk", "zero_chunk", "constant_text", "frequent_text"]
    images = re.findall(r'<img src="([^"]+)"', dom)
    assert len(images) == 7  # success, offline, learning curves, data and compute efficiency, scaling, t-SNE
    for src in images:
        png = html_path.parent / src
        assert png.is_file(), src
        assert _non_white_fraction(png) > 0.02, f"{src} is blank"
    shot = browser.screenshot(html_path, tmp_path / "page.png", width=1280, height=2400)
    assert Image.open(shot).size == (1280, 2400)
    assert _non_white_fraction(shot) > 0.02
