"""The stats and shards stages as the processes DVC runs: killed with SIGKILL midway, rerun to identical
shards; and the Ray path writes the same bytes as the in-process one."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lap.data.shard_files import load_manifest
from tests.helpers.shards import write_params, write_sources

REPO = Path(__file__).resolve().parents[2]


def _stage(name: str, params: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", f"pipelines.{name}", "--params", str(params), *extra]


def _run(cmd: list[str], timeout: float = 300) -> None:
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, res.stderr[-3000:]


def _kill_when(cmd: list[str], ready, what: str, timeout: float = 120) -> None:
    """Start the stage in its own process group and SIGKILL the whole group once `ready()` holds."""
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.monotonic() + timeout
    try:
        while not ready():
            assert proc.poll() is None, f"stage ended before {what}: {proc.stderr.read().decode()[-2000:]}"
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            time.sleep(0.005)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL


def _digest(shards: Path) -> dict[str, object]:
    """What must not depend on how the stage got there: file checksums, counts, tokenizers."""
    manifest = load_manifest(shards)
    files = {r["path"]: r["sha256"] for split in manifest["splits"].values() for r in split["files"]}
    return {
        "files": files,
        "sources": manifest["sources"],
        "mixture": manifest["mixture"],
        "tokenizers": manifest["tokenizers"],
    }


@pytest.fixture(scope="module")
def sources(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("stage_sources")
    write_sources(root, scale=2)
    return root


def test_killed_stage_resumes_to_identical_shards(sources, tmp_path):
    small = {"rows_per_shard": 64, "rows_per_group": 32}
    ref = write_params(tmp_path / "ref.yaml", sources, tmp_path / "ref", **small)
    _run(_stage("stats", ref))
    _run(_stage("shards", ref))
    expected = _digest(tmp_path / "ref" / "shards")

    params = write_params(tmp_path / "kill.yaml", sources, tmp_path / "kill", **small)
    _run(_stage("stats", params))
    work, out = tmp_path / "kill" / "shards.work", tmp_path / "kill" / "shards"
    cmd = _stage("shards", params)
    _kill_when(cmd, lambda: len(list((work / "blocks").glob("*.json"))) >= 3, "pass 1 finished three blocks")
    assert not (out / "manifest.json").exists()
    _kill_when(cmd, lambda: any((work / "shards").rglob("*.json")), "pass 2 finished a shard")
    assert not (out / "manifest.json").exists()
    _run(cmd)
    assert _digest(out) == expected
    assert not work.exists() and not list(out.rglob(".*"))  # no resume state or temporary files left


@pytest.mark.ray
@pytest.mark.slow
def test_ray_tasks_write_the_same_shards(sources, tmp_path):
    local = write_params(tmp_path / "local.yaml", sources, tmp_path / "local")
    _run(_stage("stats", local))
    _run(_stage("shards", local))
    on_ray = write_params(tmp_path / "ray.yaml", sources, tmp_path / "ray")
    env_cmd = ("--executor", "ray", "--num-cpus", "2")
    _run(_stage("stats", on_ray, *env_cmd))
    _run(_stage("shards", on_ray, *env_cmd))
    assert _digest(tmp_path / "ray" / "shards") == _digest(tmp_path / "local" / "shards")
    stats = json.loads((tmp_path / "ray" / "stats" / "manifest.json").read_text())
    assert (
        stats["global"]["sha256"]
        == json.loads((tmp_path / "local" / "stats" / "manifest.json").read_text())["global"]["sha256"]
    )
