"""A real MLflow server (SQLite backend, local artifacts) on a free port, checked through the client and REST."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import urllib.parse
import urllib.request
from pathlib import Path

import pytest
import torch
import yaml

from lap import tracking
from lap.config import TrackingConfig
from lap.services import mlflow_server

TAGS = tracking.run_tags(method="lap", preset="tiny", stage="pretrain", dataset="sim")


@pytest.fixture
def cfg(tracking_server: mlflow_server.MlflowServer, request: pytest.FixtureRequest) -> TrackingConfig:
    return TrackingConfig(
        uri=tracking_server.url,
        experiment_prefix="it-" + request.node.name.replace("_", "-")[:40],
        registered_model="it-policy-" + request.node.name.replace("_", "-")[:40],
        system_metrics_interval_s=0.3,
    )


def _rest(tracking_server: mlflow_server.MlflowServer, endpoint: str, body: dict | None = None, **query: str) -> dict:
    url = f"{tracking_server.url}/api/2.0/mlflow/{endpoint}"
    if query:
        url += "?" + urllib.parse.urlencode(query)
    data = json.dumps(body).encode() if body is not None else None
    req = urllib.request.Request(url, data=data, headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=30) as resp:
        return json.loads(resp.read())


def _tiny_checkpoint(path: Path) -> torch.nn.Module:
    """A checkpoint directory in our own layout: state_dict + config, no mlflow model flavor."""
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.GELU(), torch.nn.Linear(8, 2))
    path.mkdir(parents=True)
    torch.save(model.state_dict(), path / "model.pt")
    (path / "config.json").write_text(json.dumps({"widths": [4, 8, 2]}))
    return model


def _reload(path: Path) -> torch.nn.Module:
    widths = json.loads((path / "config.json").read_text())["widths"]
    model = torch.nn.Sequential(torch.nn.Linear(widths[0], widths[1]), torch.nn.GELU(), torch.nn.Linear(*widths[1:]))
    model.load_state_dict(torch.load(path / "model.pt", weights_only=True))
    return model


def test_run_params_metrics_artifacts_and_registry(tracking_server, cfg: TrackingConfig, tmp_path: Path) -> None:
    run_id = tracking.create_run(cfg, tracking.run_name("lap", "tiny", "it1"), TAGS, repo_dir=tmp_path)
    model = _tiny_checkpoint(tmp_path / "ckpt")
    with tracking.Tracker(cfg, run_id) as t:
        t.log_params({"optim": {"lr": 1e-4, "warmup_steps": 5000}, "lam": 0.8})
        for step in range(5):
            t.log_metrics({"loss": 2.0 - 0.25 * step, "token_acc": 0.1 * step}, step=step)
        t.log_artifact(tmp_path / "ckpt", "checkpoints/final")
        t.log_config({"train": {"lr": 1e-4}, "model": {"preset": "tiny"}}, as_params=False)
    tracking.set_terminated(cfg, run_id, "FINISHED")

    reg = tracking.ModelRegistry(cfg)
    version = reg.register(run_id, "checkpoints/final")
    reg.set_alias(tracking.ALIAS_CHALLENGER, version)
    reg.promote(version)
    reg.set_version_tags(version, {"validation_status": "passed", "compared_to": "none"})

    # Through the MLflow client.
    client = tracking.make_client(cfg)
    run = client.get_run(run_id)
    assert run.info.run_name == "lap-tiny-it1" and run.info.status == "FINISHED"
    assert run.data.params == {"optim.lr": "0.0001", "optim.warmup_steps": "5000", "lam": "0.8"}
    history = client.get_metric_history(run_id, "loss")
    assert [(m.step, m.value) for m in history] == [(s, 2.0 - 0.25 * s) for s in range(5)]
    assert {a.path for a in client.list_artifacts(run_id, "checkpoints/final")} == {
        "checkpoints/final/model.pt",
        "checkpoints/final/config.json",
    }
    assert client.get_registered_model(cfg.registered_model).aliases == {"champion": version, "challenger": version}

    # Through the REST API.
    exp_id = run.info.experiment_id
    found = _rest(tracking_server, "runs/search", {"experiment_ids": [exp_id], "filter": "tags.method = 'lap'"})["runs"]
    assert [r["info"]["run_id"] for r in found] == [run_id]
    rest_params = {p["key"]: p["value"] for p in found[0]["data"]["params"]}
    rest_metrics = {m["key"]: m["value"] for m in found[0]["data"]["metrics"]}
    rest_tags = {t["key"]: t["value"] for t in found[0]["data"]["tags"]}
    assert rest_params["optim.lr"] == "0.0001" and rest_metrics["loss"] == pytest.approx(1.0)
    assert {rest_tags[k] for k in ("method", "preset", "stage", "dataset")} == {"lap", "tiny", "pretrain", "sim"}
    steps = _rest(tracking_server, "metrics/get-history", run_id=run_id, metric_key="token_acc")["metrics"]
    assert sorted(int(m["step"]) for m in steps) == [0, 1, 2, 3, 4]
    listed = _rest(tracking_server, "artifacts/list", run_id=run_id, path="config")["files"]
    assert [f["path"] for f in listed] == ["config/resolved_config.yaml"]
    alias = _rest(tracking_server, "registered-models/alias", name=cfg.registered_model, alias="champion")[
        "model_version"
    ]
    assert alias["version"] == version and alias["run_id"] == run_id
    assert {t["key"]: t["value"] for t in alias["tags"]}["validation_status"] == "passed"

    # The champion reloads as an nn.Module from our own checkpoint files.
    local = reg.download(tracking.ALIAS_CHAMPION, tmp_path / "dl")
    x = torch.randn(3, 4)
    torch.testing.assert_close(_reload(local)(x), model(x))
    config_file = client.download_artifacts(run_id, "config/resolved_config.yaml", str(tmp_path / "cfg"))
    assert yaml.safe_load(Path(config_file).read_text()) == {"train": {"lr": 1e-4}, "model": {"preset": "tiny"}}


ATTEMPT = textwrap.dedent(
    """
    import os, sys
    from lap.config import TrackingConfig
    from lap.tracking import Tracker
    cfg = TrackingConfig.model_validate_json(sys.argv[1])
    run_id, first, last, crash = sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5] == "crash"
    tracker = Tracker(cfg, run_id, rank=0).start()      # every attempt reopens the driver's run
    tracker.log_params({"optim": {"lr": 1e-4}, "seed": 7})
    for step in range(first, last):
        tracker.log_metrics({"loss": 10.0 - step}, step=step)
    if crash:
        os._exit(3)                                      # a killed worker: no clean shutdown
    tracker.close()
    """
)


def _attempt(cfg: TrackingConfig, run_id: str, first: int, last: int, mode: str) -> int:
    args = [sys.executable, "-c", ATTEMPT, cfg.model_dump_json(), run_id, str(first), str(last), mode]
    return subprocess.run(args, timeout=120).returncode


def test_retry_reopens_the_drivers_run(tracking_server, cfg: TrackingConfig, tmp_path: Path) -> None:
    cfg = cfg.model_copy(update={"log_system_metrics": False})
    run_id = tracking.create_run(cfg, tracking.run_name("lap", "tiny", "retry"), TAGS, repo_dir=tmp_path)
    client = tracking.make_client(cfg)

    assert _attempt(cfg, run_id, 0, 5, "crash") == 3
    assert client.get_run(run_id).info.status == "RUNNING"  # the crashed attempt left it open
    assert _attempt(cfg, run_id, 5, 10, "clean") == 0
    tracking.set_terminated(cfg, run_id, "FINISHED")

    exp_id = client.get_run(run_id).info.experiment_id
    runs = _rest(tracking_server, "runs/search", {"experiment_ids": [exp_id]})["runs"]
    assert [r["info"]["run_id"] for r in runs] == [run_id], "a retry must not leave a second run"
    assert runs[0]["info"]["status"] == "FINISHED"
    steps = [m.step for m in client.get_metric_history(run_id, "loss")]
    assert steps == list(range(10))
    assert client.get_run(run_id).data.params == {"optim.lr": "0.0001", "seed": "7"}


@pytest.mark.slow  # a second server start (~10 s); the fixture above already covers the server itself
def test_lap_mlflow_cli_serves_the_local_store(tmp_path: Path) -> None:
    port = mlflow_server.free_port()
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"tracking": {"store_dir": str(tmp_path / "store")}}))
    cmd = [sys.executable, "-m", "lap.cli", "mlflow", "--params", str(params), "--port", str(port)]
    proc = subprocess.Popen(cmd, cwd=tmp_path, start_new_session=True)
    try:
        mlflow_server.wait_healthy(f"http://127.0.0.1:{port}", timeout_s=120, process=proc)
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/version", timeout=10) as resp:
            assert resp.read().decode().strip() == "3.18.0"
        assert (tmp_path / "store" / "mlflow.db").is_file()
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(30)
