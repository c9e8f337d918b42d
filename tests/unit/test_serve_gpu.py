"""The serving speed options that pay off on a GPU: torch.compile (also on CPU, slow), CUDA graphs and
bf16 weights on CUDA. Each compares chunks with the eager float32 policy of the same weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lap.serve.request import example_request
from tests.helpers.serve import serve_config, tiny_policy

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def _chunks(policy, seeds=(0, 1, 2)) -> list[np.ndarray]:
    """Consecutive requests, so a compiled or graphed policy reuses its buffers between them."""
    return [policy.infer({**example_request(policy.metadata, seed=s), "noise_seed": s})["actions"] for s in seeds]


def _assert_close(got: list[np.ndarray], want: list[np.ndarray], atol: float) -> None:
    for g, w in zip(got, want, strict=True):
        assert np.isfinite(g).all()
        np.testing.assert_allclose(g, w, rtol=0, atol=atol)


@pytest.mark.slow
def test_compiled_policy_matches_eager_on_cpu():
    eager = tiny_policy(serve_config(compute_dtype="float32"))
    compiled = tiny_policy(serve_config(compute_dtype="float32", compile=True))
    _assert_close(_chunks(compiled), _chunks(eager), atol=1e-4)


@pytest.mark.gpu
@needs_cuda
def test_cuda_policy_serves_bf16_weights_close_to_cpu_float32():
    want = _chunks(tiny_policy(serve_config(compute_dtype="float32")))
    cuda = tiny_policy(serve_config(device="cuda"))
    assert cuda.metadata["device"] == "cuda" and cuda.metadata["weights_dtype"] == "bfloat16"
    got = _chunks(cuda)
    scale = max(np.abs(w).max() for w in want)
    _assert_close(got, want, atol=0.1 * scale)


@pytest.mark.gpu
@needs_cuda
@pytest.mark.parametrize("mode", ["default", "reduce-overhead"])
def test_compiled_cuda_policy_matches_eager_cuda(mode):
    """reduce-overhead replays CUDA graphs: a later request must not overwrite an earlier one's cache."""
    eager = tiny_policy(serve_config(device="cuda", compute_dtype="float32"))
    fast = tiny_policy(serve_config(device="cuda", compute_dtype="float32", compile=True, compile_mode=mode))
    want = _chunks(eager, seeds=(0, 1, 2, 0))
    got = _chunks(fast, seeds=(0, 1, 2, 0))
    _assert_close(got, want, atol=1e-3)
    np.testing.assert_array_equal(got[0], got[3])


@pytest.mark.slow
def test_warmup_compiles_every_batch_size_the_server_can_form():
    from torch._dynamo.utils import counters

    policy = tiny_policy(serve_config(compute_dtype="float32", compile=True, max_batch_size=3))
    policy.warmup()
    compiled = counters["stats"]["unique_graphs"]
    assert compiled > 0
    for n in (3, 1, 2):
        out = policy.infer_batch([example_request(policy.metadata, seed=i) for i in range(n)])
        assert all(isinstance(o, dict) for o in out)
    assert counters["stats"]["unique_graphs"] == compiled  # no request waited for a compilation
