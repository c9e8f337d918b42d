"""A real local Ray head (`ray start --head`, free ports, token auth) and jobs through `ray job submit`."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import tempfile
import textwrap
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from click.testing import CliRunner

from lap import cli
from lap.config import RayConfig
from lap.services import ray_cluster
from lap.services.mlflow_server import free_port

pytestmark = [pytest.mark.ray, pytest.mark.slow]  # ~80 s: `make test-all`

REPO = Path(__file__).resolve().parents[2]
JOB_CODE = textwrap.dedent(
    """
    import os
    from lap.config import load_params
    params = load_params("params.yaml")          # shipped by working_dir, validated on the cluster
    print("cwd-is-copy", "working_dir_files" in os.getcwd())
    print("probe=" + os.environ["LAP_JOB_PROBE"], "mlflow=" + os.environ["MLFLOW_TRACKING_URI"])
    print("ray.dashboard_port", params.ray.dashboard_port)
    """
)


@pytest.fixture(scope="module")
def head_cfg() -> Iterator[RayConfig]:
    # A short temp dir: Ray's Unix socket paths must stay under 107 characters.
    temp_dir = Path(tempfile.mkdtemp(prefix="lapray-", dir="/tmp"))
    yield RayConfig(
        num_cpus=1,
        port=free_port(),
        dashboard_port=free_port(),
        client_server_port=free_port(),
        temp_dir=str(temp_dir),
        auth_mode="token",
        auth_token_path=str(temp_dir / "auth_token"),
        object_store_memory_mb=256,
        start_timeout_s=120,
    )
    shutil.rmtree(temp_dir, ignore_errors=True)


@pytest.fixture(scope="module")
def head(head_cfg: RayConfig) -> Iterator[ray_cluster.RayHead]:
    # Ignore the caller's Ray auth settings: this cluster uses its own token file.
    base_env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH")} | {"RAY_USAGE_STATS_ENABLED": "0"}
    agent_port = f"--dashboard-agent-listen-port={free_port()}"  # its default, 52365, may be taken
    started = ray_cluster.start_head(head_cfg, extra_args=[agent_port], base_env=base_env)
    try:
        yield started
    finally:
        ray_cluster.stop_head(head_cfg, started)


def _ray(head: ray_cluster.RayHead, *args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    env = head.env | {"RAY_ADDRESS": head.dashboard_url}
    return subprocess.run(
        [ray_cluster.ray_executable(), *args], env=env, cwd=REPO, capture_output=True, text=True, timeout=timeout
    )


def _get_jobs(head: ray_cluster.RayHead, token: str | None) -> tuple[int, list]:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    req = urllib.request.Request(f"{head.dashboard_url}/api/jobs/", headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=30) as resp:
            return resp.status, json.loads(resp.read())
    except urllib.error.HTTPError as exc:
        return exc.code, []


def test_token_auth_is_on(head: ray_cluster.RayHead, head_cfg: RayConfig) -> None:
    token_file = Path(head_cfg.auth_token_path)
    assert token_file.stat().st_mode & 0o777 == 0o600
    assert head.env["RAY_AUTH_MODE"] == "token"
    assert _get_jobs(head, None)[0] == 401
    assert _get_jobs(head, secrets.token_hex(32))[0] in (401, 403)
    assert _get_jobs(head, token_file.read_text().strip())[0] == 200


def test_job_submit_with_the_project_runtime_env(head: ray_cluster.RayHead, head_cfg, tmp_path: Path) -> None:
    runtime_env = yaml.safe_load((REPO / "infra/ray/runtime_env.yaml").read_text())
    probe = secrets.token_hex(8)
    runtime_env["env_vars"]["LAP_JOB_PROBE"] = probe
    env_file = tmp_path / "runtime_env.yaml"
    env_file.write_text(yaml.safe_dump(runtime_env))
    sub_id = f"lap-test-{probe}"

    done = _ray(
        head,
        *("job", "submit", "--submission-id", sub_id, "--runtime-env", str(env_file), "--entrypoint-num-cpus", "0"),
        *("--", "python", "-c", JOB_CODE),
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"probe={probe} mlflow=http://127.0.0.1:5000" in done.stdout
    assert "cwd-is-copy True" in done.stdout and "ray.dashboard_port 8265" in done.stdout

    status = _ray(head, "job", "status", sub_id, timeout=60)
    assert f"Job '{sub_id}' succeeded" in status.stdout + status.stderr
    logs = _ray(head, "job", "logs", sub_id, timeout=60)
    assert f"probe={probe}" in logs.stdout
    code, jobs = _get_jobs(head, Path(head_cfg.auth_token_path).read_text().strip())
    assert code == 200 and {j["submission_id"]: j["status"] for j in jobs}[sub_id] == "SUCCEEDED"


def test_failed_job_fails_the_submit(head: ray_cluster.RayHead) -> None:
    done = _ray(head, "job", "submit", "--entrypoint-num-cpus", "0", "--", "python", "-c", "import sys; sys.exit(7)")
    assert done.returncode != 0
    assert "failed" in (done.stdout + done.stderr).lower()


def test_lap_ray_status_then_stop(head: ray_cluster.RayHead, head_cfg: RayConfig, tmp_path: Path) -> None:
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"ray": head_cfg.model_dump(mode="json")}))
    runner = CliRunner()
    status = runner.invoke(cli.main, ["ray", "status", "--params", str(params)])
    assert status.exit_code == 0, status.output
    assert f"pid {head.pid}" in status.output and "CPU" in status.output

    stopped = runner.invoke(cli.main, ["ray", "stop", "--params", str(params)])
    assert stopped.exit_code == 0, stopped.output
    assert ray_cluster.read_head(head_cfg) is None
    with pytest.raises(ProcessLookupError):
        os.killpg(head.pid, 0)  # the whole process group is gone
