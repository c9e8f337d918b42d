"""`lap plan` against independent figures: the profiler's allocation events of the same step run for real
on CPU (one rank; two gloo ranks for DDP and FSDP2), and lap-3b's sharded bytes computed by hand. The
two-rank, lap-3b and every-CPU-preset tests are slow (`make test-all`)."""

from __future__ import annotations

import dataclasses
import json
import os
import socket

import pytest
import torch
import torch.multiprocessing as mp
from click.testing import CliRunner

from lap.config import LoraConfig
from lap.model import build_model
from lap.train.plan import StepSpec, measure_step, plan_step

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)

TOLERANCE = 0.10  # the acceptance line; the figures agree to 0.2% (docs/scaling.md)
SMALL = dict(world_size=1, strategy="none", micro_batch=4, dtype="float32", text_tokens=48, answer_tokens=12)


def _check(spec: StepSpec, measured: int) -> None:
    plan = plan_step(spec)
    assert plan.peak_bytes == sum(plan.parts.values())
    assert abs(plan.peak_bytes - measured) <= TOLERANCE * measured, (plan.parts, measured)


@pytest.mark.parametrize(("preset", "recompute"), [("tiny", False), ("tiny", True), ("small", False)])
def test_plan_matches_the_profiled_real_step(preset, recompute):
    spec = StepSpec(preset=preset, activation_checkpointing=recompute, **SMALL)
    _check(spec, measure_step(spec).peak_bytes)


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["tiny", "small", "scale-s", "scale-m", "scale-l"])
@pytest.mark.parametrize("recompute", [False, True])
def test_plan_matches_the_profiled_real_step_for_every_cpu_preset(preset, recompute):
    spec = StepSpec(preset=preset, activation_checkpointing=recompute, micro_batches=2, **SMALL)
    _check(spec, measure_step(spec).peak_bytes)


@pytest.mark.parametrize("recompute", [False, True])
def test_lora_plan_matches_the_profiled_real_step(recompute):
    """A LoRA fine-tune: the base frozen (no gradients, no optimizer state), adapters of rank 4 and their state."""
    spec = StepSpec(preset="tiny", activation_checkpointing=recompute, lora=LoraConfig(rank=4), **SMALL)
    _check(spec, measure_step(spec).peak_bytes)
    plan, full = plan_step(spec), plan_step(dataclasses.replace(spec, lora=None))
    assert plan.num_trainable_parameters == sum(
        4 * (m.in_features + m.out_features)
        for name, m in build_model("tiny", device="meta").named_modules()
        if isinstance(m, torch.nn.Linear) and name.rsplit(".", 1)[-1] in LoraConfig().target_modules
    )  # rank * (in + out) per targeted Linear
    assert plan.parts["optimizer"] == pytest.approx(2 * 4 * plan.num_trainable_parameters, rel=0.01)  # two moments
    assert plan.peak_bytes < full.peak_bytes


def test_lora_plan_keeps_the_frozen_base_in_bfloat16():
    """The plan reads finetune.lora.base_dtype, the setting training reads (lap.train.lora.cast_frozen)."""
    spec = StepSpec(preset="tiny", lora=LoraConfig(rank=4), **(SMALL | {"dtype": "bfloat16"}))
    half = plan_step(dataclasses.replace(spec, lora=LoraConfig(rank=4, base_dtype="bfloat16")))
    assert half.spec.frozen_dtype == "bfloat16" and half.to_dict()["spec"]["lora"]["base_dtype"] == "bfloat16"
    assert half.parts["parameters"] < 0.6 * plan_step(spec).parts["parameters"]
    with pytest.raises(ValueError, match="lora.base_dtype bfloat16: only with .* dtype bfloat16"):
        dataclasses.replace(spec, lora=LoraConfig(rank=4, base_dtype="bfloat16"), dtype="float32")


def _rank(rank: int, port: int, spec: StepSpec, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    torch.distributed.init_process_group("gloo", rank=rank, world_size=2)
    peak = measure_step(spec).peak_bytes
    if rank == 0:
        with open(out, "w") as f:
            f.write(str(peak))
    torch.distributed.destroy_process_group()


def _measured_on_two_ranks(spec: StepSpec, tmp_path) -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / f"{spec.strategy}.txt"
    mp.start_processes(_rank, args=(port, spec, str(out)), nprocs=2, start_method="spawn")
    return int(out.read_text())


@pytest.mark.slow  # two spawned ranks: ~1 min
@pytest.mark.parametrize(("strategy", "micro_batches"), [("fsdp2", 2), ("ddp", 1)])
def test_two_rank_plans_match_two_real_gloo_ranks(strategy, micro_batches, tmp_path):
    spec = StepSpec(**(SMALL | {"world_size": 2, "strategy": strategy, "micro_batches": micro_batches}), preset="tiny")
    _check(spec, _measured_on_two_ranks(spec, tmp_path))


@pytest.mark.slow  # the fake lap-3b step: ~1-3 min
def test_lap_3b_sharded_bytes_match_the_hand_count():
    """FSDP2 over 8 ranks: float32 shards of every parameter (padded to a multiple of 8 rows), AdamW's two
    moments and the EMA the same size; the step's FLOPs are the model formula's."""
    spec = StepSpec(preset="lap-3b", world_size=8, micro_batch=1, text_tokens=24, answer_tokens=6)
    plan = plan_step(spec)
    model = build_model("lap-3b", device="meta")
    shard = sum(-(-p.shape[0] // 8) * p[0].numel() * 4 for p in model.parameters())
    assert plan.num_parameters == model.num_parameters() == pytest.approx(3.353e9, rel=1e-3)
    assert shard == pytest.approx(plan.num_parameters * 4 / 8, rel=1e-3)
    assert plan.parts["optimizer"] == pytest.approx(2 * shard, rel=1e-4)  # + AdamW's per-tensor step counters
    assert plan.parts["ema"] == pytest.approx(shard, rel=1e-4)
    assert plan.parts["parameters"] >= shard  # plus the unsharded bfloat16 units being computed
    assert plan.flops_per_step == model.flops_per_sample(24, num_answer_tokens=6)
    assert plan.attention_kernels == ("_scaled_dot_product_flash_attention_for_cpu",)


def test_math_attention_saves_the_probabilities():
    fused = plan_step(StepSpec(preset="tiny", **SMALL))
    math = plan_step(StepSpec(preset="tiny", attention="math", **SMALL))
    assert math.attention_kernels == ("_safe_softmax",)  # the math kernel is composite: its softmax shows
    assert math.parts["activations"] > fused.parts["activations"]
    assert math.parts["optimizer"] == fused.parts["optimizer"]


def test_unsharded_accumulation_costs_more():
    spec = StepSpec(preset="tiny", **(SMALL | {"world_size": 2, "strategy": "fsdp2", "micro_batches": 2}))
    every = plan_step(spec)
    once = plan_step(dataclasses.replace(spec, fsdp_reduce_every_micro_batch=False))
    assert once.peak_bytes > every.peak_bytes  # the unsharded gradients computed so far are held (lap-3b: docs)


def test_plan_cli_prints_the_table_and_json(tmp_path):
    from lap.cli import main

    out = tmp_path / "plan.json"
    args = ["plan", "tiny", "--strategy", "none", "--world-size", "1", "--micro-batch", "2", "--dtype", "float32",
            "--text-tokens", "24", "--answer-tokens", "6", "--json", str(out)]  # fmt: skip
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "tiny" in result.output and "peak GiB" in result.output
    assert '"peak_bytes"' in out.read_text()


def test_plan_cli_plans_a_lora_fine_tune(tmp_path):
    from lap.cli import main

    args = ["plan", "tiny", "--strategy", "none", "--world-size", "1", "--micro-batch", "2", "--dtype", "float32",
            "--text-tokens", "24", "--answer-tokens", "6", "--lora-rank", "4"]  # fmt: skip
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "tiny+lora4" in result.output and "planned, not verified" in result.output
    result = CliRunner().invoke(main, args + ["--lora-targets", "q_proj,qkv"])
    assert result.exit_code == 2 and "target_modules: ['qkv'] name no nn.Linear" in result.output
    result = CliRunner().invoke(main, args + ["--frozen-dtype", "bfloat16"])  # a bfloat16 base computes in bfloat16
    assert result.exit_code == 2 and "lora.base_dtype bfloat16: only with" in result.output
    out = tmp_path / "plan.json"
    bf16 = [a if a != "float32" else "bfloat16" for a in args] + ["--frozen-dtype", "bfloat16", "--json", str(out)]
    result = CliRunner().invoke(main, bf16)
    assert result.exit_code == 0, result.output
    assert json.loads(out.read_text())[0]["spec"]["lora"]["base_dtype"] == "bfloat16"


def test_bad_specs_are_refused():
    with pytest.raises(ValueError, match="strategy none is one rank"):
        StepSpec(preset="tiny", strategy="none", world_size=2)
    with pytest.raises(ValueError, match="answer_tokens"):
        StepSpec(preset="tiny", text_tokens=8, answer_tokens=8)
