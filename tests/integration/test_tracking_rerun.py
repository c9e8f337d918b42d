"""Reruns are idempotent in MLflow (a real SQLite store): a rerun of a sweep, or of an evaluation with the same run
key, reuses its runs and logs no metric twice."""

from __future__ import annotations

import json
from collections import Counter

import pytest
from mlflow import MlflowClient

from lap.config import TrackingConfig, dump_params
from lap.eval.mlflow_log import EvalRuns
from lap.eval.runs import CheckpointRef
from lap.tracking import PARENT_TAG
from pipelines import sweep
from tests.helpers.train import make_params

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)

GRID = {"method": "lap", "axes": {"pretrain.optim.lr": [1.0e-3, 5.0e-4]}}


def _history_counts(client: MlflowClient, run_id: str) -> Counter:
    """(metric key, step) -> how many values the run holds there."""
    counts: Counter = Counter()
    for key in client.get_run(run_id).data.metrics:
        counts.update((key, m.step) for m in client.get_metric_history(run_id, key))
    return counts


def _all_runs(client: MlflowClient, parent: str) -> list[str]:
    exp = client.get_run(parent).info.experiment_id
    children = client.search_runs([exp], filter_string=f"tags.`{PARENT_TAG}` = '{parent}'")
    return [parent, *(c.info.run_id for c in children)]


def test_a_rerun_of_a_sweep_logs_no_metric_twice(tmp_path, shards):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    section = {"num_steps": 2, "metric": "val/flow_loss", "executor": "local", "grid": "two", "grids": {"two": GRID}}
    params = make_params(tmp_path, shards, tracking_uri=uri, pretrain={"val_every": 2}, sweep=section)
    params_file = tmp_path / "params.yaml"
    params_file.write_text(dump_params(params))
    args = ["--params", str(params_file), "--base-dir", str(tmp_path)]
    client = MlflowClient(uri)

    assert sweep.main(args) == 0
    first = json.loads((tmp_path / "outputs" / "sweep" / "two.json").read_text())
    runs = _all_runs(client, first["mlflow_parent_run_id"])
    before = {run_id: _history_counts(client, run_id) for run_id in runs}
    assert len(runs) == 3 and all(before.values())
    assert all(n == 1 for counts in before.values() for n in counts.values())

    assert sweep.main(args) == 0  # the rerun: same runs, same metrics, each once
    second = json.loads((tmp_path / "outputs" / "sweep" / "two.json").read_text())
    assert second["mlflow_parent_run_id"] == first["mlflow_parent_run_id"]
    assert _all_runs(client, first["mlflow_parent_run_id"]) == runs
    assert {run_id: _history_counts(client, run_id) for run_id in runs} == before


def test_a_rerun_of_an_evaluation_logs_its_metrics_once(tmp_path):
    cfg = TrackingConfig(enabled=True, uri=f"sqlite:///{tmp_path / 'mlflow.db'}", log_system_metrics=False)
    ref = CheckpointRef(
        method="lap", preset="tiny", path=tmp_path / "ckpt", step=4, run_id=None, experiment_id=None,
        manifest=tmp_path / "lap.json",
    )  # fmt: skip
    metrics = {"offline/seen/l1": 0.25, "closed_loop/success": 0.5}

    def evaluate() -> tuple[str, str]:
        ml = EvalRuns(cfg, key="k" * 20, dataset="sim")
        parent = ml.start("tiny")
        with ml.child_run("lap", ref, "method") as child:
            ml.log(child, metrics)
        ml.log(parent, {f"lap/{k}": v for k, v in metrics.items()})
        ml.end(parent)
        return parent, child

    first = evaluate()
    assert evaluate() == first  # the rerun reuses both runs
    client = MlflowClient(cfg.uri)
    for run_id in first:
        counts = _history_counts(client, run_id)
        assert len(counts) == len(metrics) and set(counts.values()) == {1}, counts
