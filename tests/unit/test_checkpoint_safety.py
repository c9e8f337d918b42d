"""No code runs from a checkpoint: a crafted pickle in any file a resume, fine-tuning or load_policy reads is
refused with an error naming the file, and the command it carries never runs (docs/checkpoints.md).

The checkpoint is a real one (two steps of the tiny preset on the fixture shards); each test tampers one file of
a copy and resumes (or loads) through the same code paths the pipeline uses."""

from __future__ import annotations

import logging
import pickle
import re
import shutil
import warnings
from pathlib import Path

import pytest
import torch
from torch.distributed import checkpoint as dcp
from torch.distributed.checkpoint.format_utils import dcp_to_torch_save

from lap.train import checkpoint, launcher
from lap.train.checkpoint import TRAIN_STATE
from lap.train.session import checkpoint_name
from tests.helpers.train import make_job

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)


class _Payload:
    """Pickles to a call of builtins.exec that writes `marker`: what an attacker would put in a checkpoint."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('code ran')",))


@pytest.fixture(scope="module")
def trained(tmp_path_factory, shards):
    """A run of 2 steps (checkpoint_000002) and the 4-step job that resumes it."""
    root = tmp_path_factory.mktemp("trained")
    first = make_job(root, shards, num_steps=2)
    launcher.fit(first)
    return first, shards


def _copy(trained, tmp_path: Path):
    """A copy of the trained run under tmp_path, the job that resumes it, and its checkpoint directory."""
    first, shards = trained
    resume = make_job(tmp_path, shards, num_steps=4).model_copy(update={"run_key": first.run_key})
    shutil.copytree(first.run_dir, resume.run_dir)
    return resume, resume.run_dir / checkpoint_name(2)


def _plain_train_state(train_state: Path, tmp_path: Path) -> dict:
    """The DCP state as nested dicts of tensors and values (read from the checkpoint this test wrote itself)."""
    out = tmp_path / "train_state.pt"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        dcp_to_torch_save(str(train_state), str(out))
    return torch.load(out, weights_only=True)


def _resave(state: dict, train_state: Path) -> None:
    shutil.rmtree(train_state)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        dcp.save(state, checkpoint_id=str(train_state))


def test_a_valid_checkpoint_resumes_through_the_safe_reader(trained, tmp_path, caplog):
    job, _ = _copy(trained, tmp_path)
    with caplog.at_level(logging.INFO, logger="lap.train.checkpoint"):
        outcome = launcher.fit(job)
    assert "resumed from" in caplog.text and "at step 2" in caplog.text and outcome.step == 4


@pytest.mark.parametrize("name", [".metadata", "__0.metadata"])
def test_crafted_dcp_metadata_is_refused_before_it_runs(trained, tmp_path, name):
    """`.metadata`, or the per-rank `__0.metadata` DCP falls back to when there is none."""
    job, ckpt = _copy(trained, tmp_path)
    marker = tmp_path / "marker"
    (ckpt / TRAIN_STATE / ".metadata").unlink()
    (ckpt / TRAIN_STATE / name).write_bytes(pickle.dumps(_Payload(marker)))
    with pytest.raises(ValueError, match=rf"train_state/{re.escape(name)}: refusing to unpickle builtins\.exec"):
        launcher.fit(job)
    assert not marker.exists()


@pytest.mark.parametrize("where", ["optimizer", "model"])
def test_crafted_entry_in_the_dcp_data_file_is_refused_before_it_runs(trained, tmp_path, where):
    """DCP torch.saves non-tensor entries into its .distcp data file and torch.loads them back with
    weights_only=False: a pickle there (an optimizer hyper-parameter, or a weight replaced by an object) runs."""
    job, ckpt = _copy(trained, tmp_path)
    marker = tmp_path / "marker"
    state = _plain_train_state(ckpt / TRAIN_STATE, tmp_path)
    if where == "optimizer":
        state["optim"]["param_groups"][0]["lr"] = _Payload(marker)
        key = "optim.param_groups.0.lr"
    else:
        name = sorted(state["model"])[0]
        state["model"][name] = _Payload(marker)
        key = f"model.{name}"
    _resave(state, ckpt / TRAIN_STATE)
    with pytest.raises(ValueError, match=rf"train_state: entry '{key}' is not plain data"):
        launcher.fit(job)
    assert not marker.exists()


@pytest.mark.parametrize("name", [checkpoint.WEIGHTS, checkpoint.RAW_WEIGHTS])
def test_crafted_weights_are_refused_by_load_policy_and_fine_tuning(trained, tmp_path, name):
    _, ckpt = _copy(trained, tmp_path)
    marker = tmp_path / "marker"
    (ckpt / name).write_bytes(pickle.dumps(_Payload(marker)))
    with pytest.raises(ValueError, match=rf"{name}: not a readable safetensors file"):
        checkpoint.load_policy(ckpt, use_ema=name == checkpoint.WEIGHTS)
    if name == checkpoint.WEIGHTS:  # fine-tuning's init
        from lap.model.vla import build_model

        with pytest.raises(ValueError, match=rf"{name}: not a readable safetensors file"):
            checkpoint.load_weights(build_model(checkpoint.read_config(ckpt).model, device="cpu"), ckpt)
    assert not marker.exists()


@pytest.mark.parametrize(
    "name",
    [checkpoint.TRAINER_STATE, checkpoint.CONFIG, checkpoint.NORM_STATS, f"{checkpoint.TOKENIZER}/tokenizer.json"],
)
def test_crafted_json_and_yaml_files_are_refused(trained, tmp_path, name):
    """The other files are JSON, YAML (safe_load) and tokenizer JSON: a pickle there is a parse error."""
    job, ckpt = _copy(trained, tmp_path)
    marker = tmp_path / "marker"
    (ckpt / name).write_bytes(pickle.dumps(_Payload(marker), protocol=0))  # protocol 0: text-like, decodes
    with pytest.raises(ValueError, match=rf"{ckpt / name.split('/')[0]}: "):  # the file (the tokenizer's dir)
        checkpoint.load_policy(ckpt)
    if name == checkpoint.TRAINER_STATE:
        with pytest.raises(ValueError, match=rf"{name}: cannot read the trainer state"):
            checkpoint.TrainerState.read(ckpt)
    assert not marker.exists()
