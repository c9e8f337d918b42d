"""The pretrain entry point against a real MLflow tracking server (SQLite backend, local artifacts):
params, metric series, system metrics, artifacts, and a checkpoint that reloads as our nn.Module."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import yaml
from mlflow import MlflowClient
from mlflow.artifacts import download_artifacts
from safetensors.torch import load_file

from lap.config import dump_params
from lap.model.vla import LapModel
from lap.tracking import ModelRegistry
from lap.train import checkpoint
from pipelines import pretrain
from tests.helpers.train import make_params

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)


def test_pretrain_run_is_complete_in_mlflow_and_its_checkpoint_reloads(tmp_path, shards, tracking_server):
    params = make_params(
        tmp_path, shards, tracking_uri=tracking_server.url,
        tracking={"log_system_metrics": True, "system_metrics_interval_s": 0.5}, pretrain={"val_every": 2},
    )  # fmt: skip
    params_file = tmp_path / "params.yaml"
    params_file.write_text(dump_params(params))
    assert pretrain.main(["--params", str(params_file), "--base-dir", str(tmp_path), "--method", "lap"]) == 0
    manifest = json.loads((tmp_path / "outputs" / "pretrain" / "lap-tiny.json").read_text())
    client = MlflowClient(tracking_server.url)
    run = client.get_run(manifest["mlflow_run_id"])
    assert run.info.status == "FINISHED" and run.info.run_name.startswith("lap-tiny-")
    assert client.get_experiment(run.info.experiment_id).name == "lap-pretrain"

    p = run.data.params
    assert (p["method"], p["stage"], p["model.preset"], p["train.optim.lr"]) == ("lap", "pretrain", "tiny", "0.001")
    assert p["train.global_batch_size"] == "8" and p["model.language_loss_weight"] == "0.8"
    tags = run.data.tags
    assert (tags["method"], tags["preset"], tags["stage"], tags["dataset"]) == ("lap", "tiny", "pretrain", "test")
    assert (tags["world_size"], tags["strategy"], tags["accumulation"]) == ("1", "none", "2")

    def steps(key: str) -> list[int]:
        return [m.step for m in client.get_metric_history(run.info.run_id, key)]

    assert steps("train/loss") == [1, 2, 3, 4]
    for key in ("train/flow_loss", "train/ce_loss", "train/token_accuracy", "train/number_token_accuracy",
                "train/lr", "train/grad_norm", "perf/samples_per_s", "perf/tokens_per_s", "perf/flops_per_s",
                "perf/data_wait_fraction"):  # fmt: skip
        assert steps(key) == [1, 2, 3, 4], key
    for key in ("val/flow_loss", "val/ce_loss", "val/token_accuracy", "val/action_error", "eval/ur5e/action_error"):
        assert steps(key) == [2, 4], key
    assert any(k.startswith("system/") for k in run.data.metrics)

    listed = {a.path for a in client.list_artifacts(run.info.run_id, "checkpoint")}
    assert {f"checkpoint/{n}" for n in ("model.safetensors", "config.yaml", "norm_stats.json", "tokenizer")} <= listed
    assert "checkpoint/train_state" not in listed  # resume state stays in the run storage
    config_file = client.download_artifacts(run.info.run_id, "config/resolved_config.yaml", str(tmp_path))
    config = yaml.safe_load(Path(config_file).read_text())
    assert config["run_key"] == manifest["run_key"]

    local = load_file(f"{manifest['checkpoint']}/{checkpoint.WEIGHTS}")
    got = download_artifacts(run_id=run.info.run_id, artifact_path="checkpoint", dst_path=str(tmp_path / "dl"),
                             tracking_uri=tracking_server.url)  # fmt: skip
    policy = checkpoint.load_policy(got)
    assert isinstance(policy.model, LapModel) and policy.step == 4
    assert all(torch.equal(v, local[k]) for k, v in policy.model.state_dict().items())

    registry = ModelRegistry(params.tracking.model_copy(update={"uri": tracking_server.url}), "it-train-policy")
    version = registry.register(run.info.run_id, "checkpoint")
    assert checkpoint.load_policy(registry.download(version, tmp_path / "registry")).step == 4
