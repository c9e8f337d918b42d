"""The GPU options: torch.compile (also on CPU, slow), FlexAttention block masks and bf16 on CUDA."""

from __future__ import annotations

import pytest
import torch

from lap.model import build_model
from lap.model.config import derive, tiny
from lap.model.synthetic import synthetic_batch
from tests.helpers.model import GEMMA3_TINY, randomize

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


@pytest.mark.slow
def test_compiled_layers_match_eager_on_cpu():
    eager = build_model(tiny(), "cpu")
    randomize(eager)
    compiled = build_model(derive(tiny(), compile=True), "cpu")
    compiled.load_state_dict(eager.state_dict())
    batch = synthetic_batch(tiny())
    noise, t = torch.randn(2, 16, 7), torch.rand(2)
    want, _ = eager.compute_loss(batch, noise=noise, time=t)
    got, _ = compiled.compute_loss(batch, noise=noise, time=t)
    got.backward()
    torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-4)


def _cuda_model(**updates):
    model = build_model(derive(GEMMA3_TINY, **updates), "cuda")
    randomize(model)
    return model


@pytest.mark.gpu
@needs_cuda
def test_flex_attention_trains_and_matches_sdpa_on_cuda():
    batch = synthetic_batch(GEMMA3_TINY, batch_size=4).to("cuda")
    noise, t = torch.randn(4, 16, 7, device="cuda"), torch.rand(4, device="cuda")
    sdpa, flex = _cuda_model(attention="sdpa"), _cuda_model(attention="flex")
    want, _ = sdpa.compute_loss(batch, noise=noise, time=t)
    got, _ = flex.compute_loss(batch, noise=noise, time=t)
    got.backward()
    torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-4)
    assert all(torch.isfinite(p.grad).all() for p in flex.parameters() if p.grad is not None)
    cached = flex.sample_actions(batch, noise=noise)
    torch.testing.assert_close(cached, flex.sample_actions(batch, noise=noise, use_cache=False), atol=1e-4, rtol=0)


@pytest.mark.gpu
@needs_cuda
def test_bf16_compiled_flex_training_step_on_cuda():
    batch = synthetic_batch(GEMMA3_TINY, batch_size=4).to("cuda")
    noise, t = torch.randn(4, 16, 7, device="cuda"), torch.rand(4, device="cuda")
    reference = _cuda_model()
    want, _ = reference.compute_loss(batch, noise=noise, time=t)
    fast = _cuda_model(attention="flex", compute_dtype="bfloat16", compile=True)
    got, metrics = fast.compute_loss(batch, noise=noise, time=t)
    got.backward()
    assert got.item() == pytest.approx(want.item(), rel=0.05)
    assert all(torch.isfinite(p.grad).all() for p in fast.parameters() if p.grad is not None)
    assert torch.isfinite(metrics["flow_loss"]) and torch.isfinite(metrics["ce_loss"])
