"""The loop at world size 1 on real shards: exact resume, the checkpoint layout, load_policy, fine-tuning data."""

from __future__ import annotations

import json
import logging

import pyarrow.parquet as pq
import pytest
import torch
from safetensors.torch import load_file

from lap.data.loader import ShardLoader
from lap.data.shard_files import load_manifest
from lap.data.shards.finetune import make_finetune_shards
from lap.model import build_model
from lap.train import checkpoint, driver, launcher, parallel
from lap.train.inputs import load_assets, loader_config, make_collator
from lap.train.session import LocalSession, checkpoint_name, complete_checkpoints
from tests.helpers.train import make_job, make_params

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)


def _history(run_dir) -> dict[int, dict]:
    """Step -> (train loss, data position) from every kept checkpoint of a run."""
    out = {}
    for ckpt in complete_checkpoints(run_dir):
        state = checkpoint.TrainerState.read(ckpt)
        out[state.step] = {"loss": state.metrics["train/loss"], "position": state.data_position}
    return out


def test_stop_and_resume_continues_like_an_uninterrupted_run(tmp_path, shards, caplog):
    every = {"checkpoint_every": 1, "ray": {"num_to_keep": 10}}
    straight = make_job(tmp_path / "a", shards, num_steps=4, **every)
    launcher.fit(straight)
    first = make_job(tmp_path / "b", shards, num_steps=2, **every)
    launcher.fit(first)  # stops after two steps
    resumed = make_job(tmp_path / "b", shards, num_steps=4, **every).model_copy(update={"run_key": first.run_key})
    with caplog.at_level(logging.INFO, logger="lap.train.checkpoint"):
        outcome = launcher.fit(resumed)
    assert "resumed from" in caplog.text and "at step 2" in caplog.text
    expected, got = _history(straight.run_dir), _history(resumed.run_dir)
    assert sorted(got) == sorted(expected) == [1, 2, 3, 4] and outcome.step == 4
    for s in (3, 4):  # the steps trained after the resume
        assert got[s]["position"] == expected[s]["position"]
        assert got[s]["loss"] == expected[s]["loss"]  # bit-identical: same weights, optimizer, data, noise
    final_a = load_file(str(straight.run_dir / checkpoint_name(4) / checkpoint.RAW_WEIGHTS))
    final_b = load_file(str(resumed.run_dir / checkpoint_name(4) / checkpoint.RAW_WEIGHTS))
    assert final_a.keys() == final_b.keys() and all(torch.equal(final_a[k], final_b[k]) for k in final_a)


def test_training_reads_the_shards_language_action_and_refuses_a_params_file_that_differs(tmp_path, shards):
    recorded = load_manifest(shards)["params"]["language_action"]
    assert make_job(tmp_path, shards).language_action.model_dump(mode="json") == recorded
    other = recorded["rotation_step_deg"] * 2
    params = make_params(tmp_path, shards, language_action={"rotation_step_deg": other})
    wrong = rf"rotation_step_deg {recorded['rotation_step_deg']!r} against {other!r} in the params file"
    with pytest.raises(ValueError, match=rf"manifest\.json: the shards were written with language_action {wrong}"):
        driver.pretrain_job(params, "lap", base_dir=tmp_path)


def test_checkpoint_layout_and_load_policy(tmp_path, shards):
    job = make_job(tmp_path, shards, method="pi05_fast", num_steps=3, checkpoint_every=3,
                   ema={"start_step": 1, "decay": 0.5})  # fmt: skip
    outcome = launcher.fit(job)
    ckpt = tmp_path / "runs" / job.run_key / checkpoint_name(3)
    assert outcome.checkpoint == str(ckpt) and outcome.step == 3
    names = {p.name for p in ckpt.iterdir()}
    assert names == {*checkpoint.POLICY_FILES, checkpoint.TRAIN_STATE}
    state = json.loads((ckpt / checkpoint.TRAINER_STATE).read_text())
    assert state["step"] == 3 and state["ema"] and set(state["data_position"]) == {"epoch", "index"}
    ema, raw = load_file(str(ckpt / checkpoint.WEIGHTS)), load_file(str(ckpt / checkpoint.RAW_WEIGHTS))
    assert any(not torch.equal(ema[k], raw[k]) for k in ema)  # EMA from step 2 on: it lags the weights
    policy = checkpoint.load_policy(ckpt)
    assert policy.uses_ema and policy.step == 3 and policy.config.method == "pi05_fast"
    assert policy.fast_tokenizer is not None and policy.tokenizer.vocab_size == policy.model.config.vocab_size
    assert all(torch.equal(v, ema[k]) for k, v in policy.model.state_dict().items())
    raw_policy = checkpoint.load_policy(ckpt, use_ema=False)
    assert all(torch.equal(v, raw[k]) for k, v in raw_policy.model.state_dict().items())
    rows = pq.read_table(shards / load_manifest(shards)["splits"]["val"]["files"][0]["path"]).slice(0, 2)
    batch = make_collator(policy.config, _assets(job))(rows.to_pylist())
    actions = policy.model.sample_actions(batch, num_steps=2)
    assert actions.shape == (2, policy.model.config.action_horizon, 7) and torch.isfinite(actions).all()


def _assets(job):
    return load_assets(job)


def test_local_session_ignores_incomplete_checkpoints_and_keeps_the_newest(tmp_path):
    session = LocalSession(tmp_path, num_to_keep=2, runtime=parallel.Runtime())
    for step in (1, 2, 3):
        with session.staging_dir(step) as d:
            (d / checkpoint.TRAINER_STATE).write_text("{}")
            session.publish(d, step, {})
    (tmp_path / checkpoint_name(4)).mkdir()  # a crash before trainer_state.json: not a checkpoint
    assert [p.name for p in complete_checkpoints(tmp_path)] == [checkpoint_name(2), checkpoint_name(3)]
    with session.restore_dir() as found:
        assert found == tmp_path / checkpoint_name(3)
    assert not list(tmp_path.glob(".staging-*"))


def test_activation_checkpointing_gives_the_same_gradients(tmp_path, shards):
    job = make_job(tmp_path, shards)
    rows = pq.read_table(shards / load_manifest(shards)["splits"]["train"]["files"][0]["path"]).slice(0, 4)
    batch = make_collator(job, _assets(job))(rows.to_pylist())
    grads = []
    for recompute in (False, True):
        torch.manual_seed(0)
        model = build_model(job.model, "cpu")
        cfg = job.train.parallel.model_copy(update={"activation_checkpointing": recompute})
        module = parallel.wrap(model, cfg, parallel.Runtime())
        torch.manual_seed(1)
        module(batch)[0].backward()
        grads.append({n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() and len(grads[0]) > 0
    for name in grads[0]:
        torch.testing.assert_close(grads[0][name], grads[1][name], msg=name)


def test_finetune_shards_take_n_episodes_and_keep_the_rest_for_validation(tmp_path, shards):
    manifest = make_finetune_shards(shards, "ur5e", 2, seed=0, out_dir=tmp_path / "ft", rows_per_group=8)
    info = manifest["finetune"]
    assert len(info["train_episodes"]) == 2 and not set(info["train_episodes"]) & set(info["val_episodes"])
    source_rows = load_manifest(shards)["splits"]["eval/ur5e"]["rows"]
    assert manifest["splits"]["train"]["rows"] + manifest["splits"]["val"]["rows"] == source_rows
    train = pq.read_table(tmp_path / "ft" / manifest["splits"]["train"]["files"][0]["path"])
    pairs = zip(train["dataset"].to_pylist(), train["episode_id"].to_pylist(), strict=True)
    assert {f"{d}/{e}" for d, e in pairs} == set(info["train_episodes"])
    assert train["key"].to_pylist() == sorted(train["key"].to_pylist())  # key order: a uniform shuffle
    again = make_finetune_shards(shards, "ur5e", 2, seed=0, out_dir=tmp_path / "ft", rows_per_group=8)
    assert again == load_manifest(tmp_path / "ft")
    with pytest.raises(ValueError, match="leaves none to validate on"):
        make_finetune_shards(shards, "ur5e", 99, seed=0, out_dir=tmp_path / "ft2", rows_per_group=8)
    job = make_job(tmp_path, tmp_path / "ft")
    loader = ShardLoader(tmp_path / "ft", make_collator(job, _assets(job)), loader_config(job), split="train")
    assert next(iter(loader)).batch_size == job.train.micro_batch_size


def test_lap_train_cli_runs_the_pretrain_entry_point(tmp_path, shards):
    from click.testing import CliRunner

    from lap.cli import main
    from lap.config import dump_params
    from tests.helpers.train import make_params

    params_file = tmp_path / "params.yaml"
    params_file.write_text(dump_params(make_params(tmp_path, shards, pretrain={"num_steps": 2, "val_every": 2})))
    help_text = CliRunner().invoke(main, ["train", "pretrain", "--help"])
    assert help_text.exit_code == 0 and "--method" in help_text.output and "--base-dir" in help_text.output
    args = ["train", "pretrain", "--params", str(params_file), "--base-dir", str(tmp_path), "--method", "pi0"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    manifest = json.loads((tmp_path / "outputs" / "pretrain" / "pi0-tiny.json").read_text())
    assert manifest["step"] == 2 and manifest["mlflow_run_id"] is None
    assert "val/flow_loss" in manifest["metrics"] and "val/ce_loss" not in manifest["metrics"]  # pi0 has no CE
    bad = CliRunner().invoke(main, ["train", "pretrain", "--params", str(params_file), "--set", "pretrain.nope=1"])
    assert bad.exit_code == 2


def test_vlm_weights_initialize_the_vlm_and_bad_ones_fail(tmp_path, shards):
    from safetensors.torch import save_file

    from lap.model.weights import vlm_key_map
    from lap.train.loop import build_run

    job = make_job(tmp_path, shards)
    assets = _assets(job)
    torch.manual_seed(123)  # a different draw than build_run's seed: the loaded VLM must win
    source = build_model(job.model, "cpu", tokenizer=assets.tokenizer)
    params = dict(source.named_parameters())
    key_map = vlm_key_map(source.config)
    tensors = {key: (params[name].T if t else params[name]).detach().contiguous() for key, (name, t) in key_map.items()}
    (tmp_path / "hf").mkdir()
    save_file(tensors, str(tmp_path / "hf" / "model.safetensors"))
    loaded = job.model_copy(update={"train": job.train.model_copy(update={"vlm_weights": str(tmp_path / "hf")})})
    run = build_run(loaded, assets, parallel.Runtime())
    got = dict(run.model.named_parameters())
    assert all(torch.equal(got[name], params[name]) for name, _ in key_map.values())
    fresh = dict(build_run(job, assets, parallel.Runtime()).model.named_parameters())
    assert not all(torch.equal(fresh[name], params[name]) for name, _ in key_map.values())
    del tensors[next(iter(tensors))]
    save_file(tensors, str(tmp_path / "hf" / "model.safetensors"))
    with pytest.raises(ValueError, match="missing"):
        build_run(loaded, assets, parallel.Runtime())
