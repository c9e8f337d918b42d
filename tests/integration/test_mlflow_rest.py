"""The pipeline's runs as the MLflow UI sees them, read through the tracking server's REST API (no client
library): one experiment per stage family holding LAP and the baselines, run names <method>-<preset>-<id>,
the same parameter keys on every run (so the compare view lines them up), the metrics each stage logs,
and fine-tuning runs that point at the pre-training run they started from."""

from __future__ import annotations

import json
import urllib.parse
import urllib.request
from typing import Any

import pytest

from lap.config import dump_params
from pipelines import finetune, pretrain
from tests.helpers.train import built_shards, make_params

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)

METHODS = ("lap", "pi05_fast", "pi0")


def _get(url: str, path: str, **query: str) -> dict[str, Any]:
    with urllib.request.urlopen(f"{url}/api/2.0/mlflow/{path}?{urllib.parse.urlencode(query)}", timeout=30) as r:
        return json.loads(r.read())


def _post(url: str, path: str, body: dict[str, Any]) -> dict[str, Any]:
    req = urllib.request.Request(
        f"{url}/api/2.0/mlflow/{path}", data=json.dumps(body).encode(), headers={"Content-Type": "application/json"}
    )
    with urllib.request.urlopen(req, timeout=30) as r:
        return json.loads(r.read())


def _runs(url: str, experiment: str) -> list[dict[str, Any]]:
    exp = _get(url, "experiments/get-by-name", experiment_name=experiment)["experiment"]
    found = _post(url, "runs/search", {"experiment_ids": [exp["experiment_id"]], "max_results": 100})
    return found.get("runs", [])


def _flat(run: dict[str, Any], part: str) -> dict[str, str]:
    return {item["key"]: item["value"] for item in run["data"].get(part, [])}


def test_pipeline_runs_are_in_mlflow_with_their_params_and_metrics(tmp_path_factory, tracking_server):
    root = tmp_path_factory.mktemp("rest")
    shards = built_shards(tmp_path_factory)
    params = make_params(root, shards, tracking_uri=tracking_server.url, pretrain={"val_every": 4})
    params_file = root / "params.yaml"
    params_file.write_text(dump_params(params))
    base = ["--params", str(params_file), "--base-dir", str(root)]
    for method in METHODS:
        assert pretrain.main([*base, "--method", method]) == 0
    assert finetune.main([*base, "--method", "lap", "--episodes", "2"]) == 0
    manifests = {m: json.loads((root / "outputs" / "pretrain" / f"{m}-tiny.json").read_text()) for m in METHODS}

    runs = {_flat(r, "tags")["method"]: r for r in _runs(tracking_server.url, "lap-pretrain")}
    assert set(runs) == set(METHODS)
    keys = None
    for method, run in runs.items():
        info, p, m, tags = run["info"], _flat(run, "params"), _flat(run, "metrics"), _flat(run, "tags")
        assert info["status"] == "FINISHED" and info["run_id"] == manifests[method]["mlflow_run_id"]
        assert info["run_name"].startswith(f"{method}-tiny-")
        assert (p["method"], p["stage"], p["model.preset"], p["train.num_steps"]) == (method, "pretrain", "tiny", "4")
        assert (tags["stage"], tags["preset"], tags["dataset"]) == ("pretrain", "tiny", "test")
        for key in ("train/loss", "train/flow_loss", "train/lr", "perf/samples_per_s", "val/flow_loss"):
            assert key in m, f"{method}: {key} missing"
        assert float(m["train/loss"]) > 0
        numbers = json.loads((root / "outputs" / "pretrain" / "metrics" / f"{method}-tiny.json").read_text())
        assert numbers["step"] == 4 and numbers["train/loss"] == pytest.approx(float(m["train/loss"]))
        assert all(isinstance(v, int | float) for v in numbers.values())  # what `dvc exp show` lines up
        keys = keys or set(p)
        assert set(p) == keys, f"{method}: parameter keys differ from the other methods'"
    ce = {method: float(_flat(run, "metrics")["train/ce_loss"]) for method, run in runs.items()}
    assert ce["lap"] > 0 and ce["pi05_fast"] > 0 and ce["pi0"] == 0  # pi0 has no language loss
    history = _get(
        tracking_server.url, "metrics/get-history", run_id=manifests["lap"]["mlflow_run_id"], metric_key="train/loss"
    )
    assert [h["step"] for h in history["metrics"]] == [1, 2, 3, 4]

    (ft,) = _runs(tracking_server.url, "lap-finetune")
    p, tags = _flat(ft, "params"), _flat(ft, "tags")
    assert ft["info"]["status"] == "FINISHED" and p["method"] == "lap" and p["stage"] == "finetune"
    assert tags["pretrained_run_key"] == manifests["lap"]["run_key"] and tags["num_episodes"] == "2"
    assert "train/loss" in _flat(ft, "metrics") and tags["stage"] == "finetune"
