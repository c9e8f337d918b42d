"""`ray job submit --working-dir . -- python -m pipelines.pretrain` against a real local Ray head:
the same entry point as `dvc repro` and `lap train pretrain`, run as a Ray job (~2 min on 2 cores)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from lap.config import RayConfig, dump_params
from lap.services import ray_cluster
from lap.services.mlflow_server import free_port
from lap.train import checkpoint
from tests.helpers.train import make_params

pytestmark = [pytest.mark.ray, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[2]
EXCLUDES = ["/.venv", "/data", "/outputs", "/mlflow", "/.git"]  # gitignore syntax: anchored at the root


@pytest.fixture(scope="module")
def head() -> Iterator[ray_cluster.RayHead]:
    temp_dir = Path(tempfile.mkdtemp(prefix="laptrain-", dir="/tmp"))  # Unix socket paths stay short
    cfg = RayConfig(
        num_cpus=2, port=free_port(), dashboard_port=free_port(), client_server_port=free_port(),
        temp_dir=str(temp_dir), auth_mode="disabled", object_store_memory_mb=256, start_timeout_s=180,
    )  # fmt: skip
    base_env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH")}
    agent_port = f"--dashboard-agent-listen-port={free_port()}"  # its default, 52365, may be taken
    started = ray_cluster.start_head(cfg, extra_args=[agent_port], base_env=base_env)
    try:
        yield started
    finally:
        ray_cluster.stop_head(cfg, started)
        shutil.rmtree(temp_dir, ignore_errors=True)


def test_pretrain_entry_point_as_a_ray_job(tmp_path, shards, head):
    pretrain = {"executor": "ray", "ray": {"num_workers": 2, "cpus_per_worker": 0.5}, "num_steps": 2}
    params_file = tmp_path / "params.yaml"
    params_file.write_text(dump_params(make_params(tmp_path, shards, pretrain=pretrain)))
    runtime_env = json.dumps({"working_dir": ".", "excludes": EXCLUDES})
    cmd = [
        ray_cluster.ray_executable(), "job", "submit", "--address", head.dashboard_url, "--entrypoint-num-cpus", "0",
        "--runtime-env-json", runtime_env, "--",
        sys.executable, "-m", "pipelines.pretrain", "--params", str(params_file), "--base-dir", str(tmp_path),
    ]  # fmt: skip
    done = subprocess.run(cmd, cwd=REPO, env=head.env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    manifest = json.loads((tmp_path / "outputs" / "pretrain" / "lap-tiny.json").read_text())
    assert manifest["step"] == 2 and manifest["checkpoint"].startswith(str(tmp_path / "runs"))
    state = checkpoint.TrainerState.read(Path(manifest["checkpoint"]))
    assert (state.world_size, state.strategy) == (2, "ddp")
