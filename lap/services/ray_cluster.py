"""A local Ray head for `ray job submit`: start, stop and inspect it (`lap ray start|stop|status`).

The head runs as `ray start --head --block` in its own process group, and a small state file in the
Ray temp dir records its pid and addresses. Stopping it signals that process group only, unlike
`ray stop`, which kills every Ray process on the machine (another user's cluster included).

Token auth: Ray 2.60 turns token auth on for a local head when a token exists (~/.ray/auth_token,
which any local `ray.init()` creates), and the CLI then needs RAY_AUTH_MODE=token. `auth_env` builds
the environment for both the head and its clients from `ray.auth_mode`; see docs/operations.md.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Mapping, Sequence
from pathlib import Path

from lap.config import RayConfig

log = logging.getLogger(__name__)

STATE_FILE = "lap-head.json"
_DEFAULT_TOKEN_PATH = Path("~/.ray/auth_token")


def ray_executable() -> str:
    """The `ray` CLI of this interpreter's environment (so head and jobs share one install)."""
    beside = Path(sys.executable).with_name("ray")
    return str(beside) if beside.is_file() else (shutil.which("ray") or "ray")


def token_path(cfg: RayConfig, env: Mapping[str, str] | None = None) -> Path:
    """Where the auth token is read from: ray.auth_token_path, else $RAY_AUTH_TOKEN_PATH, else ~/.ray/auth_token."""
    env = os.environ if env is None else env
    return Path(cfg.auth_token_path or env.get("RAY_AUTH_TOKEN_PATH") or _DEFAULT_TOKEN_PATH).expanduser()


def auth_env(cfg: RayConfig, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """Environment for the head and its CLI clients, with RAY_AUTH_MODE / RAY_AUTH_TOKEN_PATH resolved."""
    env = dict(os.environ if base is None else base)
    if cfg.auth_token_path:
        env["RAY_AUTH_TOKEN_PATH"] = str(token_path(cfg, env))
    if cfg.auth_mode != "auto":
        env["RAY_AUTH_MODE"] = cfg.auth_mode
    elif "RAY_AUTH_MODE" not in env and (env.get("RAY_AUTH_TOKEN") or token_path(cfg, env).is_file()):
        env["RAY_AUTH_MODE"] = "token"  # what the head will do by itself; the CLI must match it
    return env


def ensure_token(cfg: RayConfig, env: Mapping[str, str]) -> Path | None:
    """With token auth on and no token yet, write a new one (0600); returns the token file in use."""
    if env.get("RAY_AUTH_MODE") != "token" or env.get("RAY_AUTH_TOKEN"):
        return None
    path = token_path(cfg, env)
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_hex(32))
        log.info("generated a Ray auth token at %s", path)
    return path


def head_command(cfg: RayConfig, extra_args: Sequence[str] = ()) -> list[str]:
    num_cpus = cfg.num_cpus or os.cpu_count() or 1
    cmd = [
        *(ray_executable(), "start", "--head", "--block", "--disable-usage-stats"),
        f"--port={cfg.port}",
        f"--dashboard-host={cfg.dashboard_host}",
        f"--dashboard-port={cfg.dashboard_port}",
        f"--ray-client-server-port={cfg.client_server_port}",
        f"--num-cpus={num_cpus}",
        f"--temp-dir={Path(cfg.temp_dir).expanduser().resolve()}",
    ]
    if cfg.num_gpus is not None:
        cmd.append(f"--num-gpus={cfg.num_gpus}")
    if cfg.object_store_memory_mb is not None:
        cmd.append(f"--object-store-memory={cfg.object_store_memory_mb * 1024 * 1024}")
    return [*cmd, *extra_args]


@dataclasses.dataclass(frozen=True)
class RayHead:
    """A running head this project started; `env` is what CLI clients of it need."""

    pid: int
    gcs_address: str
    dashboard_url: str
    temp_dir: Path
    log_path: Path
    env: dict[str, str] = dataclasses.field(repr=False)

    def exports(self) -> str:
        """Shell lines that point `ray job submit` / `ray status` at this head."""
        lines = [f"export RAY_ADDRESS={self.dashboard_url}"]
        for key in ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN_PATH"):
            if key in self.env:
                lines.append(f"export {key}={self.env[key]}")
        return "\n".join(lines)


def _state_path(cfg: RayConfig) -> Path:
    return Path(cfg.temp_dir).expanduser().resolve() / STATE_FILE


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def auth_headers(cfg: RayConfig, env: Mapping[str, str]) -> dict[str, str]:
    """The bearer token header for the dashboard's HTTP API when token auth is on."""
    if env.get("RAY_AUTH_MODE") != "token":
        return {}
    token = env.get("RAY_AUTH_TOKEN") or token_path(cfg, env).read_text().strip()
    return {"Authorization": f"Bearer {token}"}


def _dashboard_up(url: str, headers: Mapping[str, str]) -> bool:
    request = urllib.request.Request(f"{url}/api/version", headers=dict(headers))
    try:
        with urllib.request.urlopen(request, timeout=2) as resp:
            return resp.status == 200
    except (urllib.error.URLError, ConnectionError, TimeoutError):
        return False


def _gcs_address(temp_dir: Path, port: int) -> str:
    # GCS listens on the node's own IP (Ray resolves 127.0.0.1 to it) and `ray start` records it here.
    recorded = temp_dir / "ray_current_cluster"
    return recorded.read_text().strip() if recorded.is_file() else f"127.0.0.1:{port}"


def start_head(cfg: RayConfig, *, extra_args: Sequence[str] = (), base_env: Mapping[str, str] | None = None) -> RayHead:
    """Start a head in the background and return once its dashboard (and Jobs API) answers."""
    if (running := read_head(cfg)) is not None:
        raise RuntimeError(f"a lap Ray head is already running (pid {running.pid}, {running.dashboard_url})")
    temp_dir = Path(cfg.temp_dir).expanduser().resolve()
    temp_dir.mkdir(parents=True, exist_ok=True)
    env = auth_env(cfg, base_env)
    # Job entrypoints (`python -m pipelines.pretrain`) run in the head's environment: put this interpreter's
    # bin directory first, so `python` there is the project's environment even when it is not activated.
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    ensure_token(cfg, env)
    log_path = temp_dir / "lap-head.log"
    with log_path.open("wb") as log_file:
        proc = subprocess.Popen(
            head_command(cfg, extra_args), env=env, stdout=log_file, stderr=subprocess.STDOUT, start_new_session=True
        )
    dashboard = f"http://{cfg.dashboard_host}:{cfg.dashboard_port}"
    headers = auth_headers(cfg, env)
    deadline = time.monotonic() + cfg.start_timeout_s
    address_file = temp_dir / "ray_current_cluster"  # written last by `ray start`
    address_file.unlink(missing_ok=True)
    while not (_dashboard_up(dashboard, headers) and address_file.is_file()):
        if proc.poll() is not None or time.monotonic() > deadline:
            _stop_group(proc.pid, timeout_s=10)
            tail = "\n".join(log_path.read_text(errors="replace").splitlines()[-30:])
            raise RuntimeError(f"ray head did not come up (exit code {proc.poll()}); log {log_path}:\n{tail}")
        time.sleep(0.5)
    head = RayHead(proc.pid, _gcs_address(temp_dir, cfg.port), dashboard, temp_dir, log_path, env)
    state = {"pid": proc.pid, "gcs_address": head.gcs_address, "dashboard_url": dashboard, "log": str(log_path)}
    _state_path(cfg).write_text(json.dumps(state, indent=2))
    log.info("ray head up: GCS %s, dashboard %s (pid %d)", head.gcs_address, dashboard, proc.pid)
    return head


def read_head(cfg: RayConfig) -> RayHead | None:
    """The head recorded in ray.temp_dir, if its process is still alive."""
    path = _state_path(cfg)
    if not path.is_file():
        return None
    state = json.loads(path.read_text())
    if not _alive(state["pid"]):
        path.unlink()
        return None
    return RayHead(
        state["pid"], state["gcs_address"], state["dashboard_url"], path.parent, Path(state["log"]), auth_env(cfg)
    )


def _reap(pid: int) -> None:
    """Collect the exit status when the head is our own child, so a zombie does not look alive."""
    with contextlib.suppress(ChildProcessError):
        os.waitpid(pid, os.WNOHANG)


def _stop_group(pid: int, *, timeout_s: float) -> None:
    # SIGTERM to `ray start --block` alone: it drains and stops its children (as `ray stop` would);
    # signalling the whole group at once races Ray's own shutdown. SIGKILL the group only if it hangs.
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        _reap(pid)
        try:
            os.killpg(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.3)
    log.warning("ray head group %d still alive after %.0f s; sending SIGKILL", pid, timeout_s)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(pid, signal.SIGKILL)
    _reap(pid)


def stop_head(cfg: RayConfig, head: RayHead | None = None, *, timeout_s: float = 45.0) -> bool:
    """Stop the head this project started; False when none was running."""
    head = head or read_head(cfg)
    if head is None:
        return False
    _stop_group(head.pid, timeout_s=timeout_s)
    _state_path(cfg).unlink(missing_ok=True)
    log.info("ray head (pid %d) stopped", head.pid)
    return True


def cluster_status(cfg: RayConfig) -> tuple[int, str]:
    """`ray status` against the recorded head (else the configured GCS port): (exit code, its output)."""
    head = read_head(cfg)
    address = head.gcs_address if head else _gcs_address(Path(cfg.temp_dir).expanduser().resolve(), cfg.port)
    done = subprocess.run(
        [ray_executable(), "status", f"--address={address}"],
        env=auth_env(cfg),
        capture_output=True,
        text=True,
        timeout=60,
    )
    return done.returncode, (done.stdout + done.stderr).strip()


def stop_all(cfg: RayConfig) -> int:
    """`ray stop`: ends every Ray process on this machine, whoever started it (`lap ray stop --all`)."""
    return subprocess.call([ray_executable(), "stop"], env=auth_env(cfg))
