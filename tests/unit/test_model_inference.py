"""Inference: the prefix cache, greedy decoding, answer embeddings, attention backends and bf16."""

from __future__ import annotations

import dataclasses
import warnings

import pytest
import torch

from lap.model import build_model
from lap.model.config import derive, tiny
from lap.model.synthetic import synthetic_batch
from tests.helpers.model import GEMMA3_TINY, randomize

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)

CONFIGS = {"gemma": tiny(), "gemma3": GEMMA3_TINY}


@pytest.mark.parametrize("family", sorted(CONFIGS))
def test_sampling_with_the_prefix_cache_equals_recomputing_it(family):
    model = build_model(CONFIGS[family], "cpu")
    randomize(model)
    batch = synthetic_batch(model.config, batch_size=3)
    noise = torch.randn(3, model.config.action_horizon, 7)
    steps = 10 if family == "gemma" else 4
    cached = model.sample_actions(batch, noise=noise, num_steps=steps)
    recomputed = model.sample_actions(batch, noise=noise, num_steps=steps, use_cache=False)
    torch.testing.assert_close(cached, recomputed, atol=1e-5, rtol=0)
    assert cached.shape == (3, 16, 7) and not torch.allclose(cached, noise)
    # Answer tokens are ignored: sampling from the prompt alone gives the same actions.
    no_answer = dataclasses.replace(batch, token_valid=batch.token_valid & ~batch.target_mask)
    torch.testing.assert_close(model.sample_actions(no_answer, noise=noise, num_steps=steps), cached, atol=1e-5, rtol=0)


def test_one_euler_step_is_noise_minus_the_velocity():
    model = build_model(tiny(), "cpu")
    randomize(model)
    batch = synthetic_batch(model.config, batch_size=2)
    noise = torch.randn(2, 16, 7)
    velocity = model.velocity(batch, noise, torch.ones(2))
    torch.testing.assert_close(
        model.sample_actions(batch, noise=noise, num_steps=1), noise - velocity, atol=1e-5, rtol=0
    )


@pytest.mark.parametrize("family", sorted(CONFIGS))
def test_greedy_decoding_agrees_with_teacher_forcing(family):
    model = build_model(CONFIGS[family], "cpu")
    randomize(model)
    batch = synthetic_batch(model.config, batch_size=3)
    model.eos_id = -1  # never stop early: compare all steps
    generated = model.generate(batch, max_new_tokens=5)
    assert generated.shape == (3, 5)
    # Put the generated tokens in as the answer; teacher-forced argmax must reproduce them.
    prompt = batch.token_valid & ~batch.target_mask
    lengths = prompt.sum(1)
    tokens = torch.zeros(3, int(lengths.max()) + 5, dtype=torch.long)
    target = torch.zeros_like(tokens, dtype=torch.bool)
    for i in range(3):
        n = int(lengths[i])
        tokens[i, :n], tokens[i, n : n + 5], target[i, n : n + 5] = batch.tokens[i, :n], generated[i], True
    forced = dataclasses.replace(batch, tokens=tokens, token_valid=tokens != 0, target_mask=target)
    logits = model.logits(model.vlm_hidden(forced))
    offset = logits.shape[1] - tokens.shape[1]
    for i in range(3):
        n = int(lengths[i])
        assert logits[i, offset + n - 1 : offset + n + 4].argmax(-1).tolist() == generated[i].tolist()


def test_generate_stops_at_eos_and_pads():
    model = build_model(tiny(), "cpu", variant="vla0")
    randomize(model)
    batch = synthetic_batch(model.config, batch_size=2)
    first = model.generate(batch, max_new_tokens=1)[:, 0]
    model.eos_id = int(first[0])  # row 0 "ends" at once
    out = model.generate(batch, max_new_tokens=4)
    assert out[0].tolist()[0] == model.eos_id and set(out[0].tolist()[1:]) <= {model.pad_id}


def test_answer_embeddings_are_the_mean_over_answer_tokens():
    model = build_model(tiny(), "cpu")
    randomize(model)
    batch = synthetic_batch(model.config, batch_size=3)
    emb = model.answer_embeddings(batch)
    hidden = model.vlm_hidden(batch)[:, -batch.tokens.shape[1] :]
    for i in range(3):
        want = hidden[i][batch.target_mask[i]].mean(0)
        torch.testing.assert_close(emb[i], want)
    assert emb.shape == (3, model.config.vlm.width)


def test_flex_attention_matches_sdpa():
    batch = synthetic_batch(GEMMA3_TINY, batch_size=2)
    noise, t = torch.randn(2, 16, 7), torch.rand(2)
    results = {}
    for backend in ("sdpa", "flex"):
        model = build_model(derive(GEMMA3_TINY, attention=backend), "cpu")
        randomize(model)
        with warnings.catch_warnings(), torch.no_grad():  # FlexAttention has no CPU backward
            warnings.simplefilter("ignore")  # eager FlexAttention on CPU warns that it is slow
            loss, metrics = model.compute_loss(batch, noise=noise, time=t)
            results[backend] = (loss, model.sample_actions(batch, noise=noise, num_steps=2))
    torch.testing.assert_close(results["flex"][0], results["sdpa"][0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(results["flex"][1], results["sdpa"][1], atol=1e-5, rtol=1e-5)


def test_bfloat16_compute_stays_close_to_float32():
    batch = synthetic_batch(tiny(), batch_size=3)
    noise, t = torch.randn(3, 16, 7), torch.rand(3)
    losses = {}
    for dtype in ("float32", "bfloat16"):
        model = build_model(derive(tiny(), compute_dtype=dtype), "cpu")
        randomize(model)
        loss, _ = model.compute_loss(batch, noise=noise, time=t)
        loss.backward()
        assert loss.dtype == torch.float32 and all(
            p.grad.dtype == torch.float32 for p in model.parameters() if p.grad is not None
        )
        losses[dtype] = loss.item()
    assert losses["bfloat16"] == pytest.approx(losses["float32"], rel=0.05)


def test_bad_batches_name_the_field():
    model = build_model(tiny(), "cpu")
    batch = synthetic_batch(model.config)
    with pytest.raises(ValueError, match=r"Batch.images: expected uint8 \[B, 2, 64, 64, 3\]"):
        model.compute_loss(dataclasses.replace(batch, images=batch.images[:, :, :32]))
    with pytest.raises(ValueError, match=r"Batch.tokens: ids must lie in \[0, 2048\)"):
        model.compute_loss(dataclasses.replace(batch, tokens=batch.tokens + 5000))
    with pytest.raises(ValueError, match=r"Batch.actions: expected \[B, 16, 7\]"):
        model.compute_loss(dataclasses.replace(batch, actions=batch.actions[:, :10]))
    with pytest.raises(ValueError, match="vla0 has no action expert"):
        build_model(tiny(), "cpu", variant="vla0").sample_actions(batch)
    with pytest.raises(ValueError, match="pi0 trains no answer"):
        build_model(tiny(), "cpu", variant="pi0").generate(batch, max_new_tokens=3)
