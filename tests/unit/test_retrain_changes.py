"""Detecting new data on a real DVC repo (git + dvc init in tmp_path) whose first stage is the real fetch stage
mirroring a local source directory, and the retrain runs that stop early: no new data (nothing trained,
exit 0) and a failing stage (exit 1, the state left for the next run to retry)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from lap.config import dump_params, validate_params
from lap.retrain import changes
from lap.retrain.runner import EXIT_FAILED, EXIT_OK

REPO_ROOT = Path(__file__).resolve().parents[2]

DVC_YAML = """
stages:
  fetch:
    cmd: python -m pipelines.fetch --params params.yaml
    params: [fetch]
    outs:
      - outputs/fetch/manifest.json:
          cache: false
  copy:
    cmd: cp -r data/raw/src copied
    deps: [data/raw]
    outs: [copied]
  train:
    cmd: ls copied > trained.txt
    deps: [copied]
    outs: [trained.txt]
  broken:
    cmd: echo "no such trainer" >&2 && exit 3
    deps: [copied]
    outs: [never.txt]
"""


@pytest.fixture()
def project(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[Path, Path]:
    """(project, source dir): a DVC repo whose fetch stage mirrors the source dir into data/raw/src."""
    monkeypatch.setenv("PYTHONPATH", str(REPO_ROOT))  # the stage commands import pipelines.fetch
    monkeypatch.setenv("DVC_NO_ANALYTICS", "true")
    source, project = tmp_path / "source", tmp_path / "project"
    source.mkdir()
    (source / "episode_0.bin").write_bytes(b"first episode")
    project.mkdir()
    (project / "dvc.yaml").write_text(DVC_YAML)
    write_params(project, source, targets=["train"])
    subprocess.run(["git", "init", "-q"], cwd=project, check=True)
    subprocess.run([sys.executable, "-m", "dvc", "init", "-q"], cwd=project, check=True)
    return project, source


def write_params(project: Path, source: Path, **retrain: object) -> None:
    raw = {
        "fetch": {"sources": [{"name": "src", "url": str(source)}], "progress": False},
        "retrain": {"data_stages": ["fetch", "copy"], "model_manifest": "model.json", **retrain},
    }
    (project / "params.yaml").write_text(dump_params(validate_params(raw)))


def state_now(project: Path) -> changes.DataState:
    manifest = project / "outputs" / "fetch" / "manifest.json"
    return changes.current_state(project, manifest, ["fetch", "copy"], exclude=["fetch"], retrain_id="r1")


def test_source_checksum_ignores_timings_and_sees_file_checksums(tmp_path: Path) -> None:
    def manifest(sha: str, seconds: float, status: str) -> Path:
        files = [{"path": "f", "sha256": sha, "status": status}]
        doc = {"seconds": seconds, "sources": [{"name": "a", "url": "/x", "bytes_transferred": 9, "files": files}]}
        path = tmp_path / f"{sha}-{seconds}.json"
        path.write_text(json.dumps(doc))
        return path

    same = changes.source_checksum(manifest("aa", 1.0, "transferred"))
    assert changes.source_checksum(manifest("aa", 7.5, "unchanged")) == same
    assert changes.source_checksum(manifest("bb", 1.0, "unchanged")) != same
    with pytest.raises(ValueError, match="no source manifest"):
        changes.source_checksum(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text(json.dumps({"sources": [{"name": "a"}]}))
    with pytest.raises(ValueError, match=r"bad.json: not a fetch manifest"):
        changes.source_checksum(tmp_path / "bad.json")


def test_detection_follows_sources_status_and_lock(project) -> None:
    project, source = project
    status = changes.stage_status(project, ["fetch", "copy"])
    assert set(status) == {"fetch", "copy"}  # never run: outputs missing
    changes.run_dvc(project, ["repro", "fetch", "copy"])
    assert changes.stage_status(project, ["fetch", "copy"]) == {}
    first = state_now(project)
    assert set(first.outputs) == {"copy:copied"}  # the refresh stage's own manifest is fingerprinted, not hashed
    fresh = changes.detect(first, None, {})
    assert fresh.changed and fresh.reasons == ("no retrain recorded yet (no state.json)",)
    assert not changes.detect(first, first, {}).changed

    # A forced fetch that finds nothing new changes neither the checksum nor the status.
    changes.run_dvc(project, ["repro", "--force", "--single-item", "fetch"])
    assert state_now(project).source_checksum == first.source_checksum
    assert changes.stage_status(project, ["fetch", "copy"]) == {}

    # New upstream data: the refreshed manifest and the data stage's status both say so.
    (source / "episode_1.bin").write_bytes(b"second episode")
    changes.run_dvc(project, ["repro", "--force", "--single-item", "fetch"])
    status = changes.stage_status(project, ["fetch", "copy"])
    assert status == {"copy": ["changed deps: data/raw (modified)"]}
    change = changes.detect(state_now(project), first, status)
    assert change.changed and change.reasons[0].startswith("source checksum")
    assert change.reasons[-1] == "dvc status copy: changed deps: data/raw (modified)"

    # Someone else's `dvc repro` since the last retrain: the status is clean, the outputs differ.
    changes.run_dvc(project, ["repro", "copy"])
    rebuilt = state_now(project)
    change = changes.detect(rebuilt, first, changes.stage_status(project, ["fetch", "copy"]))
    assert any(r.startswith("copy:copied: ") for r in change.reasons)
    assert rebuilt.data_checksum != first.data_checksum

    with pytest.raises(changes.StageFailed, match="dvc status --json nosuch"):
        changes.stage_status(project, ["nosuch"])


def test_state_round_trip_and_bad_files(tmp_path: Path) -> None:
    state = changes.DataState(source_checksum="ab" * 32, outputs={"copy:copied": "1.dir"}, retrain_id="r1")
    state.write(tmp_path / "state.json")
    assert changes.DataState.read(tmp_path / "state.json") == state
    assert changes.DataState.read(tmp_path / "none.json") is None
    (tmp_path / "state.json").write_text("{")
    with pytest.raises(ValueError, match="state.json: not valid JSON"):
        changes.DataState.read(tmp_path / "state.json")


def retrain(project: Path) -> tuple[subprocess.CompletedProcess, dict]:
    env = os.environ | {"PATH": os.pathsep.join([str(Path(sys.executable).parent), os.environ["PATH"]])}
    cmd = [sys.executable, "-m", "pipelines.retrain", "--params", "params.yaml"]
    done = subprocess.run(cmd, cwd=project, env=env, capture_output=True, text=True, timeout=300)
    return done, json.loads((project / "outputs" / "retrain" / "decision.json").read_text())


def test_runs_that_stop_early(project) -> None:
    """No new data: nothing trains and the exit is 0. New data but a failing stage: exit 1, state kept."""
    project, source = project
    changes.run_dvc(project, ["repro", "fetch", "copy"])
    state = project / "outputs" / "retrain" / "state.json"
    state_now(project).write(state)
    before = state.read_text()
    done, decision = retrain(project)
    assert done.returncode == EXIT_OK, done.stderr[-3000:]
    assert decision["status"] == "no_new_data" and decision["changes"] == []
    assert decision["reasons"] == ["no new or changed data since retrain r1"]
    assert not (project / "trained.txt").exists()  # the target stage never ran
    assert "train" not in yaml.safe_load((project / "dvc.lock").read_text())["stages"]

    write_params(project, source, targets=["broken"])
    (source / "episode_1.bin").write_bytes(b"second episode")
    done, decision = retrain(project)
    assert done.returncode == EXIT_FAILED
    assert decision["status"] == "failed" and decision["phase"] == "dvc repro"
    assert decision["reasons"][0].startswith("dvc repro failed: StageFailed: `dvc repro broken`")
    assert "no such trainer" in done.stderr
    assert state.read_text() == before  # the next run sees the new data again and retries
