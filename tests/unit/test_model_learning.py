"""Learning: every variant overfits a fixed small batch on CPU within a bounded number of steps."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from lap.model import build_model
from lap.model.config import tiny
from lap.model.synthetic import synthetic_batch
from lap.types import Batch

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)

MAX_STEPS = 200
VOCAB = tiny().vocab_size


def _batch(variant: str) -> Batch:
    cfg = tiny()
    if variant == "pi05_fast":  # FAST ids 0..255 live in the reserved top ids: vocab - 1 - 128 - id
        return synthetic_batch(cfg, answer_ids=(VOCAB - 129 - 255, VOCAB - 128))
    if variant == "vla0":  # ten digit tokens
        return synthetic_batch(cfg, answer_ids=(3, 13), answer_len=12)
    if variant == "lap_cotrain":  # one robot sample, one idle sample (no CE), two VQA samples (no flow target)
        batch = synthetic_batch(cfg, batch_size=4)
        return dataclasses.replace(
            batch, ce_weight=torch.tensor([1.0, 0.0, 1.0, 1.0]), flow_weight=torch.tensor([1.0, 1.0, 0.0, 0.0])
        )
    return synthetic_batch(cfg)


def _train(model, batch: Batch, steps: int, *, stop_below: float | None = None) -> tuple[float, float, int]:
    torch.manual_seed(0)
    noise = torch.randn(batch.batch_size, 16, 7)
    time = torch.rand(batch.batch_size) * 0.9 + 0.1
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.0)
    first = last = None
    for step in range(steps):
        loss, metrics = model.compute_loss(batch, noise=noise, time=time)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = loss.item() if first is None else first
        last = loss.item()
        if stop_below is not None and last <= stop_below * first:
            return first, last, step + 1
    return first, last, steps


@pytest.mark.parametrize("variant", ["lap", "pi05_fast", "pi0", "vla0", "lap_cotrain"])
def test_each_variant_overfits_a_fixed_batch(variant):
    torch.manual_seed(0)
    model = build_model("tiny", "cpu", variant=variant)
    first, last, steps = _train(model, _batch(variant), MAX_STEPS, stop_below=0.1)
    assert last <= 0.1 * first, f"{variant}: loss {first:.3f} -> {last:.3f} after {steps} steps"


@pytest.mark.parametrize("variant", ["lap", "vla0"])
def test_an_overfit_model_decodes_its_targets(variant):
    torch.manual_seed(0)
    model = build_model("tiny", "cpu", variant=variant)
    batch = _batch(variant)
    _train(model, batch, 100)
    generated = model.generate(batch, max_new_tokens=20)
    for i in range(batch.batch_size):
        want = batch.tokens[i][batch.target_mask[i]].tolist()  # answer tokens, ending in EOS
        assert generated[i, : len(want)].tolist() == want
