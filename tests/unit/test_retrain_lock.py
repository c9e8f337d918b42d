"""The retrain lock with real processes: a second `lap retrain` exits 75 with a clear message while one runs, and
a killed holder leaves no stale lock."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from lap.config import dump_params, validate_params
from lap.retrain.lock import RetrainLocked, hold_lock
from lap.retrain.runner import EXIT_LOCKED

REPO_ROOT = Path(__file__).resolve().parents[2]
HOLDER = "import sys, time; from lap.retrain.lock import hold_lock\nwith hold_lock(sys.argv[1]):\n    print('held', flush=True); time.sleep(120)\n"  # noqa: E501


def test_second_run_exits_with_the_lock_code(tmp_path: Path) -> None:
    lock = tmp_path / "outputs" / "retrain" / "retrain.lock"
    (tmp_path / "params.yaml").write_text(dump_params(validate_params({"retrain": {"out_dir": "outputs/retrain"}})))
    env = os.environ | {"PYTHONPATH": str(REPO_ROOT)}
    with hold_lock(lock):
        done = subprocess.run(
            [sys.executable, "-m", "lap.cli", "retrain", "--params", "params.yaml"],
            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
    assert done.returncode == EXIT_LOCKED == 75
    assert f"another retrain (pid {os.getpid()}) holds the lock; not starting" in done.stderr
    assert str(lock) in done.stderr
    assert not (tmp_path / "outputs" / "retrain" / "decision.json").exists()  # the running retrain owns the record


def test_a_killed_holder_releases_the_lock(tmp_path: Path) -> None:
    lock = tmp_path / "retrain.lock"
    env = os.environ | {"PYTHONPATH": str(REPO_ROOT)}
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(lock)], env=env, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(RetrainLocked, match=f"pid {holder.pid}"):
            with hold_lock(lock):
                pass
    finally:
        holder.kill()
        holder.wait(30)
    with hold_lock(lock) as held:  # the lock file is still there; the lock is not
        assert held == lock and lock.read_text().strip() == str(os.getpid())
