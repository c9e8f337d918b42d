"""DDP and FSDP2 over gloo with 2 local ranks (the torchrun path of the loop, no Ray): the same run trained
both ways ends with the same validation metrics, with gradient accumulation and activation checkpointing."""

from __future__ import annotations

import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

from lap.train import checkpoint, driver, launcher
from lap.train.job import TrainJob
from tests.helpers.train import make_params

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)


def _rank(rank: int, port: int, config: dict) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE="2", MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))  # fmt: skip
    torch.set_num_threads(1)
    launcher.fit_local(TrainJob.model_validate(config))
    torch.distributed.destroy_process_group()


def _train(root, shards, strategy: str, recompute: bool) -> checkpoint.TrainerState:
    pretrain = {"num_steps": 2, "val_every": 2, "global_batch_size": 16,
                "parallel": {"strategy": strategy, "activation_checkpointing": recompute}}  # fmt: skip
    job = driver.pretrain_job(make_params(root, shards, pretrain=pretrain), "lap", base_dir=root)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.start_processes(_rank, args=(port, job.to_config()), nprocs=2, start_method="spawn")
    return checkpoint.TrainerState.read(job.run_dir / "checkpoint_000002")


def test_ddp_and_fsdp2_train_the_same_model(tmp_path, shards):
    ddp = _train(tmp_path / "ddp", shards, "ddp", recompute=False)
    fsdp = _train(tmp_path / "fsdp2", shards, "fsdp2", recompute=True)
    assert (ddp.world_size, ddp.strategy, fsdp.world_size, fsdp.strategy) == (2, "ddp", 2, "fsdp2")
    assert ddp.data_position == fsdp.data_position == {"epoch": 0, "index": 2 * 2 * 4}  # 2 steps x 2 micro x 4
    val = sorted(k for k in ddp.metrics if k.startswith(("val/", "eval/")))
    assert val and val == sorted(k for k in fsdp.metrics if k.startswith(("val/", "eval/")))
    for key in val:
        assert fsdp.metrics[key] == pytest.approx(ddp.metrics[key], rel=1e-4, abs=1e-5), key
