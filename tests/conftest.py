"""Shared fixtures. Fixtures are generated, never downloaded."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]

# Headless rendering and quiet, offline libraries for every test process.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a module's tests (`pytestmark = pytest.mark.usefixtures("one_thread")`): tiny models gain
    nothing from a second thread, and OpenMP spin-waits on a shared 2-core machine make them several times slower.
    The previous setting comes back after the module."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def tracking_server(tmp_path_factory: pytest.TempPathFactory):
    """A real MLflow tracking server (SQLite backend, local artifacts) on a free port, one per test module."""
    from lap.services import mlflow_server

    with mlflow_server.start_server(tmp_path_factory.mktemp("mlflow"), timeout_s=180) as srv:
        yield srv


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The fixture shards directory: generated sim-like sources built into shards once per session
    (tests/helpers/shards.py)."""
    from tests.helpers.train import built_shards

    return built_shards(tmp_path_factory)
