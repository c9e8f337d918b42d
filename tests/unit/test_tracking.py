"""lap.tracking against a real local SQLite store (no server): runs, params, lineage, registry."""

from __future__ import annotations

import hashlib
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from lap import tracking
from lap.config import TrackingConfig

LOCK = {
    "schema": "2.0",
    "stages": {
        "shards": {"cmd": "python -m pipelines.shards", "outs": [{"path": "data/shards", "md5": "abc123.dir"}]},
        "pretrain@lap-tiny": {"cmd": "x", "outs": [{"path": "outputs/pretrain/lap-tiny.json", "md5": "def456"}]},
    },
}


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("mlflow-store")


@pytest.fixture
def cfg(store: Path, request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> TrackingConfig:
    """One SQLite store for the module (creating it costs seconds); one experiment prefix per test."""
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.delenv("DVC_EXP_NAME", raising=False)
    prefix = "t-" + request.node.name.replace("_", "-")[:60]
    return TrackingConfig(store_dir=str(store), experiment_prefix=prefix, system_metrics_interval_s=0.2)


def _new_run(cfg: TrackingConfig, tmp_path: Path, **kw) -> str:
    tags = tracking.run_tags(method="lap", preset="tiny", stage="pretrain", dataset="sim")
    return tracking.create_run(cfg, tracking.run_name("lap", "tiny", "r0"), tags, repo_dir=tmp_path, **kw)


def test_import_has_no_side_effects(tmp_path: Path) -> None:
    code = "import sys, lap.tracking; assert 'mlflow' not in sys.modules, 'mlflow imported at import time'"
    subprocess.run([sys.executable, "-c", code], cwd=tmp_path, check=True, timeout=60)
    assert list(tmp_path.iterdir()) == []


def test_uri_precedence(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    default = tracking.resolve_tracking_uri(TrackingConfig(), base_dir=tmp_path)
    assert default == f"sqlite:///{tmp_path.resolve()}/mlflow/mlflow.db"
    assert (tmp_path / "mlflow").is_dir()
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5999")
    assert tracking.resolve_tracking_uri(TrackingConfig(), base_dir=tmp_path) == "http://127.0.0.1:5999"
    explicit = TrackingConfig(uri="sqlite:////srv/mlflow.db")
    assert tracking.resolve_tracking_uri(explicit, base_dir=tmp_path) == "sqlite:////srv/mlflow.db"


def test_naming() -> None:
    cfg = TrackingConfig()
    assert tracking.experiment_name(cfg, "pretrain") == "lap-pretrain"
    assert tracking.run_name("pi05_fast", "tiny", "20260101T000000Z") == "pi05_fast-tiny-20260101T000000Z"
    tags = tracking.run_tags(method="lap", preset="tiny", stage="finetune", dataset="sim", num_demos=10)
    assert tags == {"method": "lap", "preset": "tiny", "stage": "finetune", "dataset": "sim", "num_demos": "10"}
    with pytest.raises(ValueError, match="stage"):
        tracking.experiment_name(cfg, "")


def test_noop_off_rank_zero_and_when_disabled(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    cfg = TrackingConfig(store_dir=str(tmp_path / "never"))
    for tracker in (
        tracking.Tracker(cfg, None, rank=1),
        tracking.Tracker(cfg.model_copy(update={"enabled": False}), None),
    ):
        with tracker as t:
            assert not t.enabled
            assert t.log_params({"a": 1}) == {}
            t.log_metrics({"loss": 1.0}, step=0)
            assert t.log_artifact(tmp_path / "missing") is None
            t.log_config({"a": 1})
            t.set_tags({"k": "v"})
    assert not (tmp_path / "never").exists()
    with pytest.raises(ValueError, match="driver creates the run"):
        tracking.Tracker(cfg, None, rank=0)


def test_params_once_metrics_artifacts_config(cfg: TrackingConfig, tmp_path: Path) -> None:
    run_id = _new_run(cfg, tmp_path)
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "model.safetensors").write_bytes(b"weights")
    (tmp_path / "note.txt").write_text("hello")
    with tracking.Tracker(cfg, run_id) as t:
        assert t.log_params({"optim": {"lr": 1e-4, "betas": [0.9, 0.95]}, "seed": 0}) == {
            "optim.lr": "0.0001",
            "optim.betas": "[0.9, 0.95]",
            "seed": "0",
        }
        assert t.log_params({"optim": {"lr": 1e-4}, "steps": 10}) == {"steps": "10"}
        with pytest.raises(tracking.ParamConflictError, match=r"optim.lr: logged '0.0001', now '5e-05'"):
            t.log_params({"optim": {"lr": 5e-5}})
        for step in range(4):
            t.log_metrics({"loss/flow": 1.0 / (step + 1), "lr": 1e-4}, step=step)
        assert t.log_artifact(ckpt, "checkpoints/final") == "checkpoints/final"
        assert t.log_artifact(tmp_path / "note.txt", "notes") == "notes/note.txt"
        with pytest.raises(FileNotFoundError, match="missing.bin"):
            t.log_artifact(tmp_path / "missing.bin")
        t.log_config(cfg, as_params=False)
        time.sleep(0.8)  # a few system-metric samples at 0.2 s
    client = tracking.make_client(cfg)
    run = client.get_run(run_id)
    assert run.data.params["optim.lr"] == "0.0001" and run.data.params["steps"] == "10"
    assert [m.step for m in client.get_metric_history(run_id, "loss/flow")] == [0, 1, 2, 3]
    assert any(k.startswith("system/cpu_utilization") for k in run.data.metrics)
    assert {a.path for a in client.list_artifacts(run_id, "checkpoints/final")} == {
        "checkpoints/final/model.safetensors"
    }
    local = Path(client.download_artifacts(run_id, "config/resolved_config.yaml", str(tmp_path / "dl")))
    assert yaml.safe_load(local.read_text())["experiment_prefix"] == cfg.experiment_prefix
    assert run.info.status == "FINISHED"


def test_lineage_tags_from_git_and_dvc_lock(cfg: TrackingConfig, tmp_path: Path, monkeypatch) -> None:
    git = ["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@example.com"]
    subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
    (tmp_path / "dvc.lock").write_text(yaml.safe_dump(LOCK))
    subprocess.run([*git, "add", "dvc.lock"], check=True)
    subprocess.run([*git, "commit", "-q", "-m", "lock"], check=True)
    sha = subprocess.run([*git, "rev-parse", "HEAD"], check=True, capture_output=True, text=True).stdout.strip()
    monkeypatch.setenv("DVC_EXP_NAME", "exp-lr3e-4")

    run_id = _new_run(cfg, tmp_path)
    client = tracking.make_client(cfg)
    tags = client.get_run(run_id).data.tags
    assert tags["git_sha"] == sha and tags["git_dirty"] == "false"
    assert tags["dvc_lock_md5"] == hashlib.md5((tmp_path / "dvc.lock").read_bytes()).hexdigest()
    assert tags["dvc.out.data/shards"] == "abc123.dir"
    assert tags["dvc.out.outputs/pretrain/lap-tiny.json"] == "def456"
    assert tags["dvc_exp"] == "exp-lr3e-4"
    assert tags["method"] == "lap" and tags["stage"] == "pretrain"
    assert [a.path for a in client.list_artifacts(run_id, "lineage")] == ["lineage/dvc.lock"]

    # The pipeline's own records (dvc.lock, its outputs) are not edits; a tracked source file is.
    (tmp_path / "outputs" / "pretrain").mkdir(parents=True)
    (tmp_path / "outputs/pretrain/lap-tiny.json").write_text("{}")
    (tmp_path / "train.py").write_text("x = 1\n")
    subprocess.run([*git, "add", "outputs/pretrain/lap-tiny.json", "train.py"], check=True)
    subprocess.run([*git, "commit", "-q", "-m", "records"], check=True)
    (tmp_path / "outputs/pretrain/lap-tiny.json").write_text('{"step": 2}')
    (tmp_path / "dvc.lock").write_text(yaml.safe_dump({**LOCK, "stages": {**LOCK["stages"], "report": {"cmd": "y"}}}))
    assert tracking.lineage_tags(tmp_path)["git_dirty"] == "false"
    (tmp_path / "train.py").write_text("x = 2\n")
    tags = tracking.lineage_tags(tmp_path)
    assert tags["git_dirty"] == "true" and tags["git_dirty_paths"] == "train.py"

    (tmp_path / "dvc.lock").write_text("stages: [unclosed")
    with pytest.raises(ValueError, match=r"dvc.lock: not valid YAML"):
        tracking.lineage_tags(tmp_path)


def test_run_key_reuses_the_run(cfg: TrackingConfig, tmp_path: Path) -> None:
    first = _new_run(cfg, tmp_path, run_key="pretrain-lap-tiny-001")
    again = _new_run(cfg, tmp_path, run_key="pretrain-lap-tiny-001")
    other = _new_run(cfg, tmp_path, run_key="pretrain-lap-tiny-002")
    assert first == again != other
    with pytest.raises(ValueError, match="run_key must match"):
        _new_run(cfg, tmp_path, run_key="x' OR '1'='1")
    client = tracking.make_client(cfg)
    exp = client.get_experiment_by_name(tracking.experiment_name(cfg, "pretrain"))
    assert len(client.search_runs([exp.experiment_id])) == 2


def test_parent_and_child_runs(cfg: TrackingConfig, tmp_path: Path) -> None:
    parent = tracking.create_run(cfg, "sweep-baselines", {"stage": "pretrain", "sweep": "baselines"}, repo_dir=tmp_path)
    kids = [
        tracking.create_run(cfg, f"pi0-tiny-lr{lr}", {"method": "pi0", "lr": str(lr)}, parent, repo_dir=tmp_path)
        for lr in (1e-4, 5e-5)
    ]
    client = tracking.make_client(cfg)
    exp_id = client.get_run(parent).info.experiment_id
    found = client.search_runs([exp_id], filter_string=f"tags.mlflow.parentRunId = '{parent}'")
    assert sorted(r.info.run_id for r in found) == sorted(kids)
    assert all(client.get_run(k).info.experiment_id == exp_id for k in kids)


def test_create_run_needs_stage_and_valid_status(cfg: TrackingConfig, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="'stage' tag"):
        tracking.create_run(cfg, "x", {"method": "lap"}, repo_dir=tmp_path)
    run_id = tracking.create_run(cfg, "x", {"method": "lap"}, experiment="lap-adhoc-" + cfg.experiment_prefix)
    with pytest.raises(ValueError, match="status must be one of"):
        tracking.set_terminated(cfg, run_id, "DONE")
    tracking.set_terminated(cfg, run_id, "FAILED")
    assert tracking.make_client(cfg).get_run(run_id).info.status == "FAILED"


def test_registry_aliases_tags_and_download(cfg: TrackingConfig, tmp_path: Path) -> None:
    run_id = _new_run(cfg, tmp_path)
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "model.safetensors").write_bytes(b"weights-v1")
    with tracking.Tracker(cfg.model_copy(update={"log_system_metrics": False}), run_id) as t:
        t.log_artifact(ckpt, "checkpoints/final")
        t.set_tags({"git_sha": "0123abc"})
    reg = tracking.ModelRegistry(cfg, name=f"{cfg.experiment_prefix}-policy")
    assert reg.version_for(tracking.ALIAS_CHAMPION) is None
    with pytest.raises(ValueError, match="no artifacts under 'checkpoints/missing'"):
        reg.register(run_id, "checkpoints/missing")

    v1 = reg.register(run_id, "checkpoints/final")
    assert reg.version_tags(v1) == {"validation_status": "pending", "git_sha": "0123abc"}
    assert reg.promote(v1) is None
    v2 = reg.register(run_id, "checkpoints/final", tags={"note": "second"})
    reg.set_alias(tracking.ALIAS_CHALLENGER, v2)
    reg.set_version_tags(v2, {"validation_status": "passed", "compared_to": v1})
    with pytest.raises(ValueError, match="validation_status must be one of"):
        reg.set_version_tags(v2, {"validation_status": "great"})
    assert reg.promote(v2) == v1
    assert reg.aliases() == {"champion": v2, "challenger": v2, "previous-champion": v1}
    assert reg.version_tags(v2)["compared_to"] == v1 and reg.run_id(v2) == run_id

    local = reg.download(tracking.ALIAS_CHAMPION, tmp_path / "dl")
    assert (local / "model.safetensors").read_bytes() == b"weights-v1"
    with pytest.raises(ValueError, match="no alias 'staging'"):
        reg.download("staging", tmp_path / "dl2")


def test_flatten_params_of_a_config() -> None:
    flat = tracking.flatten_params(TrackingConfig())
    assert flat["experiment_prefix"] == "lap" and flat["uri"] == "None" and flat["server_port"] == "5000"
    assert tracking.flatten_params({"a": {"b": {"c": 1}}, "d": (1, 2)}) == {"a.b.c": "1", "d": "(1, 2)"}


def test_a_restarted_attempt_logs_no_step_twice(cfg: TrackingConfig, tmp_path: Path) -> None:
    # Attempt 1 logs steps 1-6 and dies; its last checkpoint was step 4, so attempt 2 repeats 5 and 6.
    run_id = _new_run(cfg, tmp_path)
    with tracking.Tracker(cfg, run_id) as first:
        for step in range(1, 7):
            first.log_metrics({"train/loss": 1.0 / step}, step)
        first.log_metrics({"val/loss": 0.5}, 4)
    with tracking.Tracker(cfg, run_id) as second:
        for step in range(5, 9):
            second.log_metrics({"train/loss": 1.0 / step, "train/new": float(step)}, step)
        second.log_metrics({"val/loss": 0.25}, 8)
        second.log_metrics({"train/loss": 9.0}, 8)  # the same step again within one attempt: dropped too
    client = tracking.make_client(cfg)
    history = {
        k: sorted((m.step, m.value) for m in client.get_metric_history(run_id, k)) for k in ("train/loss", "val/loss")
    }
    assert history["train/loss"] == [(s, 1.0 / s) for s in range(1, 9)]
    assert history["val/loss"] == [(4, 0.5), (8, 0.25)]
    assert sorted(m.step for m in client.get_metric_history(run_id, "train/new")) == [5, 6, 7, 8]
