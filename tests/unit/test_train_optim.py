"""Optimizer, schedule, EMA, one train step and the training config, checked against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch
from pydantic import ValidationError
from torch import nn

from lap.config import (
    ConfigError,
    EmaConfig,
    FinetuneConfig,
    OptimConfig,
    Params,
    PretrainConfig,
    SweepConfig,
    TrainConfig,
    apply_overrides,
    load_params,
)
from lap.model import build_model
from lap.model.synthetic import synthetic_batch
from lap.train import parallel, step
from lap.train.optim import Ema, build_optimizer, build_scheduler, ema_decay, lr_at
from lap.train.sweep import expand

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)

CFG = OptimConfig(lr=1e-3, warmup_steps=4)


def test_warmup_starts_at_lr_over_warmup_plus_one_then_stays_constant():
    assert lr_at(0, CFG, 100) == pytest.approx(1e-3 / 5)
    assert lr_at(2, CFG, 100) == pytest.approx(1e-3 / 5 + (1e-3 - 1e-3 / 5) / 2)
    assert [lr_at(s, CFG, 100) for s in (4, 5, 50, 10_000)] == pytest.approx([1e-3] * 4)


def test_cosine_decays_to_end_lr_at_decay_steps():
    cfg = OptimConfig(lr=1e-3, warmup_steps=0, schedule="cosine", decay_steps=10, end_lr=1e-4)
    assert lr_at(0, cfg, 99) == pytest.approx(1e-3)
    assert lr_at(5, cfg, 99) == pytest.approx(1e-4 + 0.9e-3 * 0.5)
    assert lr_at(10, cfg, 99) == pytest.approx(1e-4)
    assert lr_at(20, cfg, 99) == pytest.approx(1e-4)


def test_scheduler_sets_the_optimizer_learning_rate_of_each_step():
    model = nn.Linear(3, 2)
    opt = build_optimizer(model, CFG)
    sched = build_scheduler(opt, CFG, 100)
    seen = []
    for _ in range(6):
        seen.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert seen == pytest.approx([lr_at(s, CFG, 100) for s in range(6)])
    group = opt.param_groups[0]
    assert (group["betas"], group["eps"], group["weight_decay"]) == ((0.9, 0.95), 1e-8, 1e-4)


def _ema_case(cfg: EmaConfig) -> tuple[nn.Parameter, Ema]:
    weight = nn.Parameter(torch.zeros(2))
    return weight, Ema([("w", weight)], cfg, num_steps=12)


def test_constant_ema_follows_the_weights_before_start_then_decays():
    weight, ema = _ema_case(EmaConfig(decay=0.5, start_step=2))
    with torch.no_grad():
        weight.fill_(4.0)
    assert ema.update(1) == 0.0 and ema.shadow[0].tolist() == [4.0, 4.0]
    with torch.no_grad():
        weight.fill_(8.0)
    assert ema.update(2) == 0.5 and ema.shadow[0].tolist() == [6.0, 6.0]  # 0.5 * 4 + 0.5 * 8


def test_cosine_delayed_ema_is_frozen_before_start_and_restarts_from_the_weights():
    cfg = EmaConfig(decay=0.999, start_step=2, schedule="cosine_delayed")
    weight, ema = _ema_case(cfg)
    with torch.no_grad():
        weight.fill_(3.0)
    assert ema.update(1) is None and ema.shadow[0].tolist() == [0.0, 0.0]  # the initial weights
    assert ema.update(2) == 0.0 and ema.shadow[0].tolist() == [3.0, 3.0]
    assert ema_decay(7, cfg, 12) == pytest.approx(0.999 * (1 - math.cos(math.pi * 0.5)) / 2)
    assert ema_decay(12, cfg, 12) == pytest.approx(0.999)


@pytest.mark.parametrize("num_steps", [60, 200, 1500, 40_000])
def test_derived_ema_comes_mostly_from_the_last_part_of_the_run(num_steps):
    """Unset decay and start: the weights at start_step keep < 1% of the final EMA, the last 30% of the run > 80%."""
    ema = EmaConfig().resolve(num_steps)
    assert ema.start_step == num_steps // 4
    assert ema.decay == pytest.approx(min(0.999, 1 - 5 / (num_steps - ema.start_step)))
    assert ema.decay ** (num_steps - ema.start_step) < 0.01
    assert 1 - ema.decay ** round(0.3 * num_steps) > 0.8 or ema.decay == 0.999
    assert EmaConfig().horizon_error(num_steps) is None


def test_an_ema_longer_than_the_run_is_refused_with_the_fields_named():
    """The old CPU default: decay 0.999 from step 50 of 200 made ~86% of the evaluated weights the step-49 ones."""
    error = EmaConfig(decay=0.999, start_step=50).horizon_error(200)
    assert "ema.decay 0.999" in error and "150 steps left after ema.start_step 50" in error
    late = EmaConfig(decay=0.9, start_step=200, schedule="cosine_delayed")
    assert late.horizon_error(200).startswith("ema.start_step 200 leaves no step")
    assert EmaConfig(decay=0.9, start_step=200).horizon_error(200) is None  # constant: the EMA is the final weights
    assert EmaConfig(enabled=False, decay=0.999, start_step=50).horizon_error(200) is None
    with pytest.raises(ValidationError, match="ema.decay 0.999 averages over"):
        PretrainConfig.model_validate({"num_steps": 200, "ema": {"decay": 0.999, "start_step": 50}})
    with pytest.raises(ValidationError, match="ema.decay 0.999 averages over"):
        FinetuneConfig.model_validate({"num_steps": 60, "ema": {"decay": 0.999}})
    PretrainConfig.model_validate({"num_steps": 40_000, "ema": {"decay": 0.999, "start_step": 5000}})  # the paper's


def test_the_ema_update_uses_the_derived_decay():
    weight, ema = _ema_case(EmaConfig())  # 12 steps: start 3, decay 1 - 5/9
    assert ema.cfg.start_step == 3 and ema.update(3) == pytest.approx(1 - 5 / 9)


def test_clip_gradients_reports_the_norm_before_clipping():
    model = nn.Linear(2, 1, bias=False)
    model.weight.grad = torch.tensor([[3.0, 4.0]])
    assert step.clip_gradients(model, 1.0) == pytest.approx(5.0)
    assert model.weight.grad[0].tolist() == pytest.approx([0.6, 0.8], rel=1e-5)


def test_train_step_accumulates_scaled_micro_batches_with_per_step_seeds():
    """Two micro-batches: each loss / 2 is backpropagated with its own seed, then one clipped AdamW update."""
    batches = [synthetic_batch(build_model("tiny").config, batch_size=2, seed=s) for s in (1, 2)]
    models = []
    for _ in range(2):
        torch.manual_seed(0)
        models.append(parallel.PolicyModule(build_model("tiny", "cpu")))
    opts = [build_optimizer(m, CFG) for m in models]
    scheds = [build_scheduler(o, CFG, 10) for o in opts]
    result = step.train_step(
        models[0], batches, opts[0], scheds[0], None, CFG, step=3, seed=7, runtime=parallel.Runtime()
    )
    for i, batch in enumerate(batches):  # the same update written out by hand
        torch.manual_seed(step.step_seed(7, 3, 0, i))
        (models[1](batch)[0] / 2).backward()
    torch.nn.utils.clip_grad_norm_(models[1].parameters(), CFG.clip_grad_norm)
    opts[1].step()
    for a, b in zip(models[0].parameters(), models[1].parameters(), strict=True):
        torch.testing.assert_close(a, b)
    assert result.num_samples == 4 and result.lr == pytest.approx(lr_at(0, CFG, 10))
    assert math.isfinite(result.loss) and result.grad_norm > 0


def test_train_config_validation_names_the_problem():
    with pytest.raises(ValueError, match="micro_batch_size .* must divide global_batch_size"):
        TrainConfig(global_batch_size=10, micro_batch_size=4)
    with pytest.raises(ValueError, match="grid 'nope' is not one of the grids"):
        SweepConfig(grid="nope")
    with pytest.raises(ValueError, match="betas"):
        OptimConfig(betas=(0.9, 1.5))


def test_params_yaml_sections_validate_and_grids_expand(repo_root):
    params = load_params(repo_root / "params.yaml")
    assert params.finetune.language_loss_weight == 0.4 and params.model.language_loss_weight == 0.8
    paper = params.sweep.grids["paper-baseline"]
    trials = expand(paper)
    assert [t.overrides for t in trials] == [
        {"pretrain.optim.lr": lr, "pretrain.global_batch_size": b} for lr in (1e-4, 5e-5) for b in (1024, 2048)
    ]
    assert len(expand(params.sweep.grids["paper-pi05_fast"])) == 8
    assert Params().pretrain.methods == ("lap", "pi05_fast", "pi0", "vla0")
    with pytest.raises(ConfigError, match="pretrain.ray.num_workers: must be >= 1"):
        apply_overrides(params, ["pretrain.ray.num_workers=0"])
