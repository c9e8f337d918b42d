"""LoRA fine-tuning (lap/train/lora.py): merged and unmerged models compute the same, only adapters train, the
loop writes the adapters with its checkpoint and `lap lora merge` makes a plain one that load_policy reads."""

from __future__ import annotations

import logging

import pyarrow.parquet as pq
import pytest
import torch
from click.testing import CliRunner
from safetensors.torch import load_file

from lap.config import LoraConfig, Params
from lap.data.shard_files import load_manifest
from lap.model import build_model
from lap.train import checkpoint, launcher, lora, parallel
from lap.train.inputs import load_assets, make_collator
from lap.train.optim import build_optimizer
from lap.train.plan import StepSpec, make_batch
from lap.train.session import checkpoint_name
from tests.helpers.train import make_job, make_params

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)

LORA = LoraConfig(rank=4, alpha=8.0)


def _lora_model(seed: int = 0):
    torch.manual_seed(seed)
    model = lora.apply_lora(build_model("tiny", device="cpu"), LORA)
    with torch.no_grad():  # B starts at zero (the wrapped model is the base); give the adapters something to add
        for name, param in model.named_parameters():
            if "lora_B" in name:
                param.normal_(std=0.05)
    return model.eval()


def _batch():
    return make_batch(StepSpec(preset="tiny", strategy="none", world_size=1, micro_batch=2, dtype="float32",
                               text_tokens=24, answer_tokens=6))  # fmt: skip


def _train(module, optimizer, *, steps: int) -> list[float]:
    """`steps` optimizer steps on one batch; the losses."""
    batch, losses = _batch(), []
    for step in range(steps):
        torch.manual_seed(step % 2)  # the same flow times and noise every other step: a fair comparison
        loss, _ = module(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        losses.append(loss.item())
    return losses


def _outputs(model, batch):
    shape = (2, model.config.action_horizon, model.config.action_dim)
    noise = torch.randn(shape, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        return model.sample_actions(batch, num_steps=3, noise=noise), model.logits(model.vlm_hidden(batch))


def test_merged_model_computes_what_the_adapted_one_does():
    model, batch = _lora_model(), _batch()
    actions, logits = _outputs(model, batch)
    merged = lora.merge_lora(model)
    assert not any(lora.is_adapter(n) for n, _ in merged.named_parameters())
    assert set(merged.state_dict()) == set(build_model("tiny", device="meta").state_dict())  # a plain LapModel's
    merged_actions, merged_logits = _outputs(merged, batch)
    torch.testing.assert_close(merged_actions, actions, rtol=0, atol=1e-5)
    torch.testing.assert_close(merged_logits, logits, rtol=0, atol=1e-5)
    plain_actions, _ = _outputs(build_model("tiny", device="cpu").eval(), batch)
    assert not torch.allclose(plain_actions, actions, atol=1e-3)  # the adapters do change the outputs


def test_only_the_adapters_train_and_the_loss_falls():
    torch.manual_seed(0)
    model = lora.apply_lora(build_model("tiny", device="cpu"), LORA)
    module = parallel.PolicyModule(model)
    optimizer = build_optimizer(module, Params().finetune.optim.model_copy(update={"lr": 1e-2, "warmup_steps": 0}))
    trained = {id(p) for group in optimizer.param_groups for p in group["params"]}
    assert trained == {id(p) for n, p in model.named_parameters() if lora.is_adapter(n)}
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    losses = _train(module, optimizer, steps=8)
    for name, param in model.named_parameters():
        changed = not torch.equal(param, before[name])
        assert changed == ("lora_B" in name or "lora_A" in name), name  # the base is bit-identical
    assert losses[-2] < losses[0] and losses[-1] < losses[1], losses


def test_targets_must_name_linear_layers():
    model = build_model("tiny", device="meta")
    with pytest.raises(ValueError, match=r"finetune\.lora\.target_modules: \['qkv'\] name no nn\.Linear.*q_proj"):
        lora.check_targets(model, LoraConfig(target_modules=("q_proj", "qkv")))
    with pytest.raises(ValueError, match="rank"):
        LoraConfig(rank=0)
    with pytest.raises(ValueError, match="target_modules"):
        LoraConfig(target_modules=())
    assert Params().finetune.lora is None  # the default: a full fine-tune


def test_a_lora_run_checkpoints_adapters_and_merges_to_a_plain_checkpoint(tmp_path, shards):
    from lap.cli import main

    job = make_job(tmp_path, shards, num_steps=3, checkpoint_every=3, ema={"start_step": 1, "decay": 0.5})
    job = job.model_copy(update={"lora": LORA, "run_key": job.run_key + "-lora"})
    launcher.fit(job)
    ckpt = tmp_path / "runs" / job.run_key / checkpoint_name(3)
    adapters = load_file(str(ckpt / checkpoint.ADAPTER))
    assert adapters and all(lora.is_adapter(k) for k in adapters)
    assert (ckpt / checkpoint.ADAPTER_CONFIG).is_file()
    with pytest.raises(ValueError, match="lap lora merge"):
        checkpoint.load_policy(ckpt)
    out = tmp_path / "merged"
    result = CliRunner().invoke(main, ["lora", "merge", str(ckpt), str(out)])
    assert result.exit_code == 0, result.output
    policy = checkpoint.load_policy(out)
    assert policy.config.lora is None and policy.uses_ema and "lora_merged_from" in policy.config.tags
    unmerged = lora.apply_lora(build_model(job.model, device="cpu"), LORA)
    unmerged.load_state_dict(checkpoint.read_weights(ckpt / checkpoint.WEIGHTS))
    unmerged.eval().attach_tokenizer(policy.tokenizer)
    rows = pq.read_table(shards / load_manifest(shards)["splits"]["val"]["files"][0]["path"]).slice(0, 2)
    batch = make_collator(policy.config, load_assets(job))(rows.to_pylist())
    torch.testing.assert_close(_outputs(policy.model, batch), _outputs(unmerged, batch), rtol=0, atol=1e-5)


def test_a_lora_run_resumes_like_an_uninterrupted_one(tmp_path, shards, caplog):
    every = {"checkpoint_every": 1, "ray": {"num_to_keep": 10}}
    straight = make_job(tmp_path / "a", shards, num_steps=4, **every).model_copy(update={"lora": LORA})
    launcher.fit(straight)
    first = make_job(tmp_path / "b", shards, num_steps=2, **every).model_copy(update={"lora": LORA})
    launcher.fit(first)
    resumed = make_job(tmp_path / "b", shards, num_steps=4, **every)
    with caplog.at_level(logging.INFO, logger="lap.train.checkpoint"):
        launcher.fit(resumed.model_copy(update={"lora": LORA, "run_key": first.run_key}))
    assert "resumed from" in caplog.text and "at step 2" in caplog.text  # the adapters and their AdamW state
    final_a = load_file(str(straight.run_dir / checkpoint_name(4) / checkpoint.RAW_WEIGHTS))
    final_b = load_file(str(first.run_dir / checkpoint_name(4) / checkpoint.RAW_WEIGHTS))
    assert any(lora.is_adapter(k) for k in final_a)
    assert final_a.keys() == final_b.keys() and all(torch.equal(final_a[k], final_b[k]) for k in final_a)


def test_the_finetune_stage_carries_lora_into_its_job_and_checks_the_targets(tmp_path, shards):
    from pipelines.finetune import finetune_job

    job = make_job(tmp_path, shards, num_steps=1, checkpoint_every=1)
    launcher.fit(job)
    ckpt = tmp_path / "runs" / job.run_key / checkpoint_name(1)
    full = finetune_job(make_params(tmp_path, shards), ckpt, "ur5e", 2, shards, tmp_path)
    lora_params = make_params(tmp_path, shards, finetune={"lora": {"rank": 4, "alpha": 8.0}})
    adapted = finetune_job(lora_params, ckpt, "ur5e", 2, shards, tmp_path)
    assert full.lora is None and adapted.lora == LORA and adapted.run_key != full.run_key
    bad = make_params(tmp_path, shards, finetune={"lora": {"rank": 4, "target_modules": ["qkv_proj"]}})
    with pytest.raises(ValueError, match=r"finetune\.lora\.target_modules: \['qkv_proj'\]"):
        finetune_job(bad, ckpt, "ur5e", 2, shards, tmp_path)


BF16_BASE = LORA.model_copy(update={"base_dtype": "bfloat16"})


def test_a_bfloat16_base_stores_its_matrices_in_bfloat16_and_only_the_adapters_train():
    from lap.model.config import derive, get_preset

    with pytest.raises(ValueError, match="base_dtype bfloat16 needs the model's compute_dtype bfloat16"):
        lora.apply_lora(build_model("tiny", device="cpu"), BF16_BASE)
    torch.manual_seed(0)
    model = lora.apply_lora(build_model(derive(get_preset("tiny"), compute_dtype="bfloat16"), device="cpu"), BF16_BASE)
    for name, param in model.named_parameters():
        frozen_matrix = not lora.is_adapter(name) and param.ndim >= 2
        assert param.dtype == (torch.bfloat16 if frozen_matrix else torch.float32), name  # 1-D: norms, biases
        assert param.requires_grad == lora.is_adapter(name), name
    module = parallel.PolicyModule(model)
    optimizer = build_optimizer(module, Params().finetune.optim.model_copy(update={"lr": 1e-2, "warmup_steps": 0}))
    assert {id(p) for g in optimizer.param_groups for p in g["params"]} == {
        id(p) for n, p in model.named_parameters() if lora.is_adapter(n)
    }
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    losses = _train(module, optimizer, steps=8)
    for name, param in model.named_parameters():
        assert torch.equal(param, before[name]) != lora.is_adapter(name), name
        if lora.is_adapter(name):
            assert optimizer.state[param]["exp_avg"].dtype == torch.float32  # AdamW's state stays float32
    assert losses[-2] < losses[0] and losses[-1] < losses[1], losses


def test_a_bfloat16_base_run_merges_to_a_float32_checkpoint_that_loads(tmp_path, shards):
    from lap.model.config import derive

    job = make_job(tmp_path, shards, num_steps=3, checkpoint_every=3, ema={"start_step": 1, "decay": 0.5})
    job = job.model_copy(update={"lora": BF16_BASE, "run_key": job.run_key + "-bf16",
                                 "model": derive(job.model, compute_dtype="bfloat16")})  # fmt: skip
    launcher.fit(job)
    ckpt = tmp_path / "runs" / job.run_key / checkpoint_name(3)
    stored = checkpoint.read_weights(ckpt / checkpoint.RAW_WEIGHTS)
    assert stored["embed.weight"].dtype == torch.bfloat16  # the base as it trained (a resume reads it back)
    assert all(v.dtype == torch.float32 for k, v in stored.items() if lora.is_adapter(k))
    out = lora.merge_checkpoint(ckpt, tmp_path / "merged")
    for name in (checkpoint.WEIGHTS, checkpoint.RAW_WEIGHTS):
        assert all(v.dtype == torch.float32 for v in load_file(str(out / name)).values()), name
    policy = checkpoint.load_policy(out)
    assert policy.config.lora is None and policy.config.model.compute_dtype == "bfloat16"  # as it trained
    rows = pq.read_table(shards / load_manifest(shards)["splits"]["val"]["files"][0]["path"]).slice(0, 2)
    batch = make_collator(policy.config, load_assets(job))(rows.to_pylist())
    unmerged = lora.apply_lora(build_model(job.model, device="cpu"), BF16_BASE)
    unmerged.load_state_dict(checkpoint.read_weights(ckpt / checkpoint.WEIGHTS))
    unmerged.eval().attach_tokenizer(policy.tokenizer)
    actions, unmerged_actions = _outputs(policy.model, batch)[0], _outputs(unmerged, batch)[0]
    torch.testing.assert_close(actions.float(), unmerged_actions.float(), rtol=0, atol=0.05)  # bf16 matmuls both


def test_the_finetune_stage_computes_a_bfloat16_base_in_bfloat16(tmp_path, shards):
    from pipelines.finetune import finetune_job

    job = make_job(tmp_path, shards, num_steps=1, checkpoint_every=1)
    launcher.fit(job)
    ckpt = tmp_path / "runs" / job.run_key / checkpoint_name(1)
    params = make_params(tmp_path, shards, finetune={"lora": {"rank": 4, "alpha": 8.0, "base_dtype": "bfloat16"}})
    adapted = finetune_job(params, ckpt, "ur5e", 2, shards, tmp_path)
    assert adapted.lora == BF16_BASE and adapted.model.compute_dtype == "bfloat16"
    assert finetune_job(make_params(tmp_path, shards), ckpt, "ur5e", 2, shards, tmp_path).model.compute_dtype == (
        "float32"
    )
