"""The MLflow tracking server on a local SQLite store with a local artifact root.

`lap mlflow` / `make mlflow` run it in the foreground for the UI; `start_server` runs one in the
background on a free port and waits for `/health` (the integration tests use it). Production settings
(Postgres + object storage) are in infra/mlflow/.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

from lap.config import TrackingConfig
from lap.tracking import store_path

log = logging.getLogger(__name__)

# 3.18 otherwise starts a job runner and ~8 huey consumers: ~3.2 GB RSS instead of ~0.6 GB.
SERVER_ENV = {"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


def server_command(store_dir: Path, *, host: str, port: int, workers: int = 1) -> list[str]:
    """`mlflow server` on <store_dir>/mlflow.db with artifacts proxied from <store_dir>/artifacts."""
    store_dir = store_dir.resolve()
    return [
        *(sys.executable, "-m", "mlflow", "server"),
        *("--backend-store-uri", f"sqlite:///{store_dir / 'mlflow.db'}"),
        *("--artifacts-destination", str(store_dir / "artifacts")),
        *("--host", host, "--port", str(port), "--workers", str(workers)),
    ]


def server_env(base: dict[str, str] | None = None) -> dict[str, str]:
    return dict(os.environ if base is None else base) | SERVER_ENV


def _log_tail(path: Path | None, num_lines: int = 30) -> str:
    if path is None or not path.is_file():
        return ""
    return "\n".join(path.read_text(errors="replace").splitlines()[-num_lines:])


def wait_healthy(
    url: str, *, timeout_s: float, process: subprocess.Popen | None = None, log_path: Path | None = None
) -> None:
    """Poll `<url>/health` until it answers OK; fail early when the server process exits."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process is not None and process.poll() is not None:
            raise RuntimeError(f"mlflow server exited with code {process.returncode}:\n{_log_tail(log_path)}")
        with contextlib.suppress(urllib.error.URLError, ConnectionError, TimeoutError):
            with urllib.request.urlopen(f"{url}/health", timeout=2) as resp:
                if resp.status == 200:
                    return
        time.sleep(0.3)
    raise TimeoutError(f"mlflow server at {url} not healthy after {timeout_s:.0f} s:\n{_log_tail(log_path)}")


@dataclasses.dataclass
class MlflowServer:
    """A background `mlflow server` this process started (in its own process group)."""

    url: str
    store_dir: Path
    process: subprocess.Popen
    log_path: Path

    def stop(self, timeout_s: float = 20.0) -> None:
        """SIGTERM the server's process group (uvicorn and its workers), SIGKILL after `timeout_s`."""
        if self.process.poll() is not None:
            return
        os.killpg(self.process.pid, signal.SIGTERM)
        try:
            self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait(timeout_s)

    def __enter__(self) -> MlflowServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def start_server(
    store_dir: Path, *, host: str = "127.0.0.1", port: int | None = None, workers: int = 1, timeout_s: float = 90.0
) -> MlflowServer:
    """Start a server in the background (a free port unless given) and return once /health answers."""
    store_dir.mkdir(parents=True, exist_ok=True)
    port = port or free_port(host)
    log_path = store_dir / f"server-{port}.log"
    cmd = server_command(store_dir, host=host, port=port, workers=workers)
    with log_path.open("wb") as log_file:
        process = subprocess.Popen(
            cmd, env=server_env(), stdout=log_file, stderr=subprocess.STDOUT, start_new_session=True
        )
    server = MlflowServer(url=f"http://{host}:{port}", store_dir=store_dir, process=process, log_path=log_path)
    try:
        wait_healthy(server.url, timeout_s=timeout_s, process=process, log_path=log_path)
    except BaseException:
        server.stop()
        raise
    log.info("mlflow server at %s (store %s, log %s)", server.url, store_dir, log_path)
    return server


def serve(cfg: TrackingConfig, *, host: str | None = None, port: int | None = None) -> int:
    """Run the server in the foreground until interrupted (`lap mlflow`); returns its exit code."""
    store_dir = store_path(cfg)
    store_dir.mkdir(parents=True, exist_ok=True)
    host, port = host or cfg.server_host, port or cfg.server_port
    cmd = server_command(store_dir, host=host, port=port, workers=cfg.server_workers)
    log.info("MLflow UI at http://%s:%d (store %s); point clients at it with", host, port, store_dir)
    log.info("  export MLFLOW_TRACKING_URI=http://%s:%d", host, port)
    process = subprocess.Popen(cmd, env=server_env())
    try:
        return process.wait()
    except KeyboardInterrupt:
        process.send_signal(signal.SIGINT)
        return process.wait()
