"""A CPU sweep lands as one MLflow parent run with one child per trial, each with its own metrics."""

from __future__ import annotations

import json

import pytest
from mlflow import MlflowClient

from lap.config import dump_params
from lap.tracking import PARENT_TAG, RUN_KEY_TAG
from pipelines import sweep
from tests.helpers.train import make_params

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)

SWEEP = {"num_steps": 2, "metric": "val/flow_loss"}


def _run(tmp_path, shards, executor: str, grid: str, pretrain=None, **sweep_section) -> tuple[dict, MlflowClient]:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    params = make_params(tmp_path, shards, tracking_uri=uri, pretrain={"val_every": 2} | (pretrain or {}),
                         sweep=SWEEP | {"executor": executor, "grid": grid} | sweep_section)  # fmt: skip
    params_file = tmp_path / "params.yaml"
    params_file.write_text(dump_params(params))
    assert sweep.main(["--params", str(params_file), "--base-dir", str(tmp_path)]) == 0
    return json.loads((tmp_path / "outputs" / "sweep" / f"{grid}.json").read_text()), MlflowClient(uri)


def _check(summary: dict, client: MlflowClient, num_trials: int) -> None:
    parent = client.get_run(summary["mlflow_parent_run_id"])
    assert parent.info.status == "FINISHED" and parent.data.tags[RUN_KEY_TAG] == summary["sweep_key"]
    children = client.search_runs(
        [parent.info.experiment_id], filter_string=f"tags.`{PARENT_TAG}` = '{parent.info.run_id}'"
    )
    assert len(children) == num_trials == len(summary["trials"])
    assert len(client.search_runs([parent.info.experiment_id])) == num_trials + 1  # nothing else, no duplicates
    by_id = {c.info.run_id: c for c in children}
    for trial in summary["trials"]:
        child = by_id[trial["mlflow_run_id"]]
        assert child.info.status == "FINISHED"
        assert {"train/loss", "val/flow_loss", "perf/samples_per_s"} <= set(child.data.metrics)
        for key, value in trial["overrides"].items():
            assert child.data.params[key.replace("pretrain.", "train.", 1)] == str(value)  # the job's train section
    history = client.get_metric_history(parent.info.run_id, "trials/val/flow_loss")
    assert sorted(m.step for m in history) == list(range(num_trials))
    best = min(summary["trials"], key=lambda t: t["metric"])
    assert summary["best"]["index"] == best["index"] == int(parent.data.tags["best_trial"])


def test_cpu_sweep_of_four_trials_is_one_parent_run_with_four_children(tmp_path, shards):
    summary, client = _run(tmp_path, shards, "local", "baseline")
    assert [t["overrides"] for t in summary["trials"]] == [
        {"pretrain.optim.lr": lr, "pretrain.global_batch_size": b} for lr in (1e-3, 5e-4) for b in (8, 16)
    ]
    _check(summary, client, 4)


@pytest.mark.ray
@pytest.mark.slow
def test_ray_tune_sweep_runs_each_trial_as_a_torch_trainer(tmp_path, shards):
    import ray

    ray.init(address="local", num_cpus=2, include_dashboard=False, configure_logging=False)
    try:
        grids = {"two": {"method": "lap", "axes": {"pretrain.optim.lr": [1e-3, 5e-4]}}}
        one_worker = {"executor": "ray", "ray": {"num_workers": 1, "cpus_per_worker": 0.5}}
        summary, client = _run(tmp_path, shards, "tune", "two", pretrain=one_worker, grids=grids)
    finally:
        ray.shutdown()
    _check(summary, client, 2)
    assert all("/runs/" in t["checkpoint"] for t in summary["trials"])
