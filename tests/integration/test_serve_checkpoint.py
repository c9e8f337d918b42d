"""`lap serve CHECKPOINT` end to end: a tiny checkpoint written by lap.train.checkpoint.save is loaded
(EMA weights, stats, tokenizer, config), served on loopback, and the client's chunks equal the policy's
in-process ones; the `lap serve` and `lap serve ping` commands run as real subprocesses."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from lap.config import EmaConfig, LanguageActionConfig, LoaderConfig, TrackingConfig, TrainConfig
from lap.serve.client import PolicyClient, healthz
from lap.serve.policy import LapPolicy
from lap.serve.request import example_request
from lap.serve.untrained import example_norm_stats, example_texts
from tests.helpers.serve import running, serve_config

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)


def write_tiny_checkpoint(directory: Path) -> dict[str, torch.Tensor]:
    """A real checkpoint of the tiny preset; returns the EMA weights (which differ from the raw ones)."""
    from lap.model import build_model, get_preset, train_tokenizer
    from lap.train import checkpoint, parallel
    from lap.train.job import TrainJob
    from lap.train.optim import Ema

    lang = LanguageActionConfig(rotation_step_deg=5.0)  # not the default: the server must use the checkpoint's
    tokenizer = train_tokenizer(example_texts(lang=lang), 2048, num_reserved=640)
    torch.manual_seed(0)
    model = build_model(get_preset("tiny"), "cpu", tokenizer=tokenizer)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, 0.2)
    ema = Ema(model.named_parameters(), EmaConfig(), num_steps=10)
    with torch.no_grad():
        for p in model.parameters():  # the raw weights move on; the EMA keeps the earlier ones
            p.add_(torch.randn_like(p) * 0.1)
    job = TrainJob(
        stage="pretrain",
        method="lap",
        run_key="serve-test",
        model=model.config,
        train=TrainConfig(executor="local"),
        loader=LoaderConfig(),
        language_action=lang,
        tracking=TrackingConfig(enabled=False),
        base_dir=str(directory.parent),
    )
    stats = example_norm_stats().save(directory.parent / "norm_stats.json")
    directory.mkdir(parents=True)
    checkpoint.save(
        directory,
        module=model,
        optimizer=torch.optim.AdamW(model.parameters(), lr=1e-4),
        ema=ema,
        state=checkpoint.TrainerState(step=10),
        job=job,
        tokenizer=tokenizer,
        fast_tokenizer=None,
        norm_stats_path=stats,
        runtime=parallel.Runtime(),
    )
    return {k: v.clone() for k, v in ema.state_dict().items()}


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> tuple[Path, dict[str, torch.Tensor]]:
    directory = tmp_path_factory.mktemp("run") / "checkpoint_000010"
    with warnings.catch_warnings():  # dcp.save in one process says so
        warnings.filterwarnings("ignore", message="torch.distributed is disabled")
        return directory, write_tiny_checkpoint(directory)


def test_a_served_checkpoint_gives_the_in_process_chunks(ckpt):
    directory, ema = ckpt
    cfg = serve_config()
    policy = LapPolicy.from_checkpoint(directory, cfg)
    for name, p in policy.model.named_parameters():  # EMA weights are what is served
        torch.testing.assert_close(p, ema[name], rtol=0, atol=0)
    assert policy.lang.rotation_step_deg == 5.0
    assert policy.metadata["checkpoint"] == str(directory) and policy.metadata["ema"] is True
    with running(policy, cfg) as server, PolicyClient(server.url) as client:
        for seed in (0, 1, 2):
            req = example_request(client.metadata, seed=seed)
            np.testing.assert_array_equal(client.infer(req)["actions"], policy.infer(req)["actions"])


def test_serving_refuses_a_params_file_with_another_rotation_step_than_the_checkpoint(ckpt):
    directory, _ = ckpt
    with pytest.raises(ValueError, match=r"serving .*rotation_step_deg 5\.0 against 10\.0 in the params file"):
        LapPolicy.from_checkpoint(directory, serve_config(), params_lang=LanguageActionConfig(rotation_step_deg=10.0))
    five = LanguageActionConfig(rotation_step_deg=5)
    agreeing = LapPolicy.from_checkpoint(directory, serve_config(), params_lang=five)
    silent = LapPolicy.from_checkpoint(directory, serve_config(), params_lang=LanguageActionConfig())  # keys left out
    assert agreeing.lang.rotation_step_deg == silent.lang.rotation_step_deg == 5.0


def test_raw_weights_are_served_when_ema_is_off(ckpt):
    directory, ema = ckpt
    policy = LapPolicy.from_checkpoint(directory, serve_config(use_ema=False))
    name, p = next(iter(policy.model.named_parameters()))
    assert not torch.equal(p, ema[name])


def _wait_healthy(url: str, proc: subprocess.Popen, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not healthz(url, timeout_s=1.0):
        if proc.poll() is not None:
            raise AssertionError(f"lap serve exited with {proc.returncode}: {proc.stderr.read()}")
        if time.monotonic() > deadline:
            raise AssertionError("lap serve did not become healthy")
        time.sleep(0.3)


@pytest.mark.slow  # four Python start-ups with torch: ~30 s on this machine
def test_the_lap_serve_command_serves_a_checkpoint_and_ping_reaches_it(ckpt, tmp_path):
    directory, _ = ckpt
    port = _free_port()
    env = {**os.environ, "LAP_SERVE_TOKEN": "tok-0123456789abcdef", "OMP_NUM_THREADS": "1"}
    lap = [sys.executable, "-m", "lap.cli"]
    cmd = [
        *lap,
        "serve",
        str(directory),
        "--port",
        str(port),
        "--set",
        "num_steps=2",
        "--params",
        str(tmp_path / "none.yaml"),
    ]
    bad = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "none.yaml: no such params file" in bad.stderr
    cmd = [*lap, "serve", str(directory), "--port", str(port), "--set", "num_steps=2"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = f"ws://127.0.0.1:{port}"
        _wait_healthy(url, proc)
        ping = subprocess.run(
            [*lap, "serve", "ping", url, "-n", "2"], env=env, capture_output=True, text=True, timeout=60
        )
        assert ping.returncode == 0, ping.stderr
        assert "healthz OK" in ping.stdout and "preset tiny variant lap" in ping.stdout and "auth on" in ping.stdout
        no_token = {k: v for k, v in env.items() if k != "LAP_SERVE_TOKEN"}
        refused = subprocess.run([*lap, "serve", "ping", url], env=no_token, capture_output=True, text=True, timeout=60)
        assert refused.returncode == 1 and "HTTP 401" in refused.stderr
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    assert proc.returncode == 0, proc.stderr.read()  # SIGTERM stops it cleanly
    assert "stopped after" in proc.stderr.read()


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
