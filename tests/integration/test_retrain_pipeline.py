"""`lap retrain` end to end on a scratch DVC project: a real git + DVC repo in tmp_path whose stages are the
real fetch, stats, shards and pretrain entry points on small generated LeRobot sources, a real MLflow
server (SQLite) holding the registry, real tiny checkpoints and the real offline and closed-loop
evaluation. Four runs, one after another:

1. first run, no champion: the model is trained, registered and promoted on the absolute thresholds;
2. no new data: nothing is trained or registered, exit 0, the decision says "no new data";
3. new source data, a better challenger (trained 40 steps against the champion's 2): promoted;
4. new source data, a worse challenger (2 steps against 40): rejected, the champion stays, its tags say failed.

"Better" and "worse" are what the evaluation measures on the real checkpoints; the test only chooses how
long each challenger trains. Slow suite (`make test-all`): about 2.5 minutes on 2 cores (more when they are busy).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml
from mlflow import MlflowClient

from lap.config import dump_params, validate_params
from lap.data.writers.synthetic import write_sim_like_dataset
from lap.services import mlflow_server

pytestmark = [pytest.mark.slow, pytest.mark.sim]

REPO_ROOT = Path(__file__).resolve().parents[2]
MODEL = "scratch-policy"

DVC_YAML = """
stages:
  fetch:
    cmd: python -m pipelines.fetch --params params.yaml
    params: [fetch]
    outs:
      - outputs/fetch/manifest.json:
          cache: false
  stats:
    cmd: python -m pipelines.stats --params params.yaml
    deps: [data/raw]
    params: [data, stats]
    outs: [outputs/stats]
  shards:
    cmd: python -m pipelines.shards --params params.yaml
    deps: [data/raw, outputs/stats]
    params: [data, shards, language_action]
    outs: [outputs/shards]
  pretrain:
    cmd: python -m pipelines.pretrain --params params.yaml --method lap
    deps: [outputs/shards]
    params: [pretrain, model, loader]
    metrics:
      - outputs/pretrain/lap-tiny.json:
          cache: false
"""


def params(remote: Path, num_steps: int) -> dict[str, Any]:
    """The scratch project's params.yaml: small data stages, a tiny model, a short fixed evaluation."""
    return {
        "tracking": {"enabled": True, "uri": None, "registered_model": MODEL, "log_system_metrics": False},
        "fetch": {"sources": [{"name": "src", "url": str(remote), "entry": "sim"}], "progress": False},
        "data": {
            "mixture": "scratch",
            "mixtures": {"scratch": [{"name": "src", "path": "data/raw/src", "entry": "sim"}]},
            "balance_weights": False,
            "block_episodes": 3,
            "val_fraction": 0.15,
            "val_episodes": 0,  # val_fraction alone (the default also holds 5 episodes per dataset out)
        },
        "stats": {"executor": "local", "progress": False},
        "shards": {
            "executor": "local",
            "progress": False,
            "rows_per_shard": 256,
            "rows_per_group": 32,
            "rows_per_bucket": 128,
            "fast_fit_rows": 2000,
            "text_fit_rows": 2000,
        },  # fmt: skip
        "pretrain": {
            "executor": "local",
            "num_steps": num_steps,
            "log_every": 1,
            "val_every": None,
            "checkpoint_every": 100,
            "micro_batch_size": 4,
            "global_batch_size": 8,
            "num_threads": 1,
            "log_checkpoint": True,
            "optim": {"lr": 1.0e-3, "warmup_steps": 2},
            "ema": {"enabled": False},
        },  # fmt: skip
        "retrain": {
            "data_stages": ["fetch", "stats", "shards"],
            "targets": ["pretrain"],
            "model_manifest": "outputs/pretrain/lap-tiny.json",
            "evaluation": {
                "num_threads": 1,
                "device": "cpu",
                "progress": False,
                "offline": {
                    "max_samples_per_split": 32,
                    "batch_size": 16,
                    "flow_steps": 4,
                    "decode_samples": 0,
                    "tsne_samples": 0,
                },  # fmt: skip
                "closed_loop": {
                    "seen_embodiments": ["panda"],
                    "unseen_embodiments": [],
                    "tasks": ["lift"],
                    "flow_steps": 2,
                    "trials": {"num_trials": 2, "time_limit_s": 0.8, "num_videos": 0, "seed": 7},
                },  # fmt: skip
            },
            "gate": {
                "closed_loop": {"population": "all", "min_improvement": 0.0, "require_significance": False},
                "offline": {"metrics": ["seen/action_mse", "unseen/action_mse"], "max_regression": 0.05},
            },
        },
    }


def add_source(remote: Path, embodiment: str, seed: int, *, held_out: bool = False) -> None:
    write_sim_like_dataset(remote / f"{embodiment}__lift", embodiment=embodiment, num_episodes=5, seed=seed,
                           held_out=held_out)  # fmt: skip


def run(cmd: list[str], cwd: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=1200)


@pytest.fixture()
def project(tmp_path: Path) -> tuple[Path, Path]:
    """(project, remote): a git + DVC repo and the directory its fetch stage mirrors."""
    remote, project = tmp_path / "remote", tmp_path / "project"
    add_source(remote, "panda", 1)
    add_source(remote, "sawyer", 2)
    add_source(remote, "ur5e", 3, held_out=True)
    project.mkdir()
    (project / "dvc.yaml").write_text(DVC_YAML)
    set_steps(project, remote, 2)
    assert run(["git", "init", "-q"], project).returncode == 0
    assert run([sys.executable, "-m", "dvc", "init", "-q"], project).returncode == 0
    git = ["git", "-c", "user.name=lap", "-c", "user.email=lap@example.com"]
    assert run(["git", "add", "-A"], project).returncode == 0
    assert run([*git, "commit", "-qm", "scratch project"], project).returncode == 0
    return project, remote


def retrain(
    project: Path, tracking_server: mlflow_server.MlflowServer, *, cli: bool = False
) -> tuple[int, dict[str, Any]]:
    env = os.environ | {
        "PYTHONPATH": str(REPO_ROOT),
        "MLFLOW_TRACKING_URI": tracking_server.url,
        "PATH": os.pathsep.join([str(Path(sys.executable).parent), os.environ["PATH"]]),
        "DVC_NO_ANALYTICS": "true",
    }
    entry = ["-m", "lap.cli", "retrain"] if cli else ["-m", "pipelines.retrain"]
    done = run([sys.executable, *entry, "--params", "params.yaml"], project, env)
    assert done.returncode in (0, 3), f"exit {done.returncode}\n{done.stdout[-3000:]}\n{done.stderr[-6000:]}"
    return done.returncode, json.loads((project / "outputs" / "retrain" / "decision.json").read_text())


def set_steps(project: Path, remote: Path, num_steps: int) -> None:
    """Every section written out (DVC reads its stages' sections from the file itself)."""
    (project / "params.yaml").write_text(dump_params(validate_params(params(remote, num_steps=num_steps))))


def seen_mse(decision: dict[str, Any], role: str) -> float:
    return decision["metrics"][role]["offline"]["seen"]["action_mse"]


def test_retrain_twice_no_data_then_better_and_worse(project, tracking_server) -> None:
    project, remote = project
    client = MlflowClient(tracking_server.url)

    # 1. No champion yet: train, register, promote on the absolute thresholds.
    code, first = retrain(project, tracking_server, cli=True)
    assert code == 0 and first["status"] == "promoted" and first["validation_status"] == "passed"
    assert first["compared_to"] is None and first["champion_after"] == "1"
    assert any("no retrain recorded yet" in r for r in first["changes"])
    v1 = client.get_model_version(MODEL, "1")
    assert v1.tags["validation_status"] == "passed" and v1.tags["compared_to"] == "none"
    assert v1.tags["data_checksum"] == first["data_checksum"] and v1.tags["git_sha"] == first["git_sha"]
    manifest = json.loads((project / "outputs" / "pretrain" / "lap-tiny.json").read_text())
    assert v1.run_id == manifest["mlflow_run_id"] and manifest["step"] == 2

    # 2. Nothing new: no training, no new version, exit 0, and the decision says so.
    lock_before = (project / "dvc.lock").read_text()
    code, idle = retrain(project, tracking_server)
    assert code == 0 and idle["status"] == "no_new_data" and idle["changes"] == []
    assert "no new or changed data" in idle["reasons"][0]
    assert idle["data_checksum"] == first["data_checksum"]
    assert len(client.search_model_versions(f"name='{MODEL}'")) == 1
    assert json.loads((project / "outputs" / "pretrain" / "lap-tiny.json").read_text()) == manifest
    after = yaml.safe_load((project / "dvc.lock").read_text())["stages"]
    assert after["pretrain"] == yaml.safe_load(lock_before)["stages"]["pretrain"]

    # 3. New source data and a challenger trained longer: measured better, promoted.
    add_source(remote, "iiwa", 4)
    set_steps(project, remote, 40)
    code, better = retrain(project, tracking_server)
    assert any(r.startswith("source checksum") for r in better["changes"]), better["changes"]
    assert any("dvc status stats" in r for r in better["changes"]), better["changes"]
    assert better["data_checksum"] != first["data_checksum"]
    assert better["status"] == "promoted", better["reasons"]
    assert (better["challenger"]["version"], better["compared_to"]) == ("2", "1")
    assert seen_mse(better, "challenger") < seen_mse(better, "champion")
    aliases = client.get_registered_model(MODEL).aliases
    assert (aliases["champion"], aliases["previous-champion"], aliases["challenger"]) == ("2", "1", "2")
    v2 = client.get_model_version(MODEL, "2").tags
    assert (v2["validation_status"], v2["compared_to"]) == ("passed", "1")
    assert v2["gate.offline/seen/action_mse/regression"].endswith(": passed")
    retrain_run = client.get_run(better["mlflow_run_id"])
    assert retrain_run.data.metrics["gate/passed"] == 1.0
    logged = retrain_run.data.metrics["challenger/offline/seen/action_mse"]
    assert logged == pytest.approx(seen_mse(better, "challenger"))

    # 4. New source data and a challenger trained briefly: measured worse, rejected; the champion stays.
    add_source(remote, "jaco", 5)
    set_steps(project, remote, 2)
    code, worse = retrain(project, tracking_server)
    assert code == 0 and worse["status"] == "rejected" and worse["validation_status"] == "failed"
    assert (worse["challenger"]["version"], worse["compared_to"]) == ("3", "2")
    assert seen_mse(worse, "challenger") > seen_mse(worse, "champion")
    assert any("offline seen/action_mse" in r for r in worse["reasons"]), worse["reasons"]
    aliases = client.get_registered_model(MODEL).aliases
    assert (aliases["champion"], aliases["previous-champion"], aliases["challenger"]) == ("2", "1", "3")
    v3 = client.get_model_version(MODEL, "3").tags
    assert (v3["validation_status"], v3["compared_to"]) == ("failed", "2")
    assert "seen/action_mse" in v3["reasons"] and v3["gate.offline/seen/action_mse/regression"].endswith(": failed")
    history = sorted((project / "outputs" / "retrain" / "decisions").glob("*.json"))
    assert [json.loads(p.read_text())["status"] for p in history] == ["promoted", "no_new_data", "promoted", "rejected"]
