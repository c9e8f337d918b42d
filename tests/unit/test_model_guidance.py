"""Real-time chunking guidance (lap/model/guidance.py) in sample_actions."""

from __future__ import annotations

import pytest
import torch

from lap.model import build_model
from lap.model.config import tiny
from lap.model.guidance import FlowGuide, guidance_weight, soft_mask
from lap.model.synthetic import synthetic_batch
from tests.helpers.model import randomize

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)

DELAY = 4


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    model = build_model(tiny(), "cpu")
    randomize(model)
    batch = synthetic_batch(model.config, batch_size=2)
    noise = torch.randn(2, model.config.action_horizon, model.config.action_dim)
    target = torch.randn_like(noise)
    return model, batch, noise, target


def test_zero_weights_give_the_unguided_chunk_bit_for_bit(setup):
    model, batch, noise, target = setup
    unguided = model.sample_actions(batch, noise=noise, num_steps=5)
    guide = FlowGuide(target, torch.zeros(target.shape[:2]))
    torch.testing.assert_close(
        model.sample_actions(batch, noise=noise, num_steps=5, guide=guide), unguided, atol=0, rtol=0
    )
    no_clip = FlowGuide(target, torch.ones(target.shape[:2]), beta=0.0)  # beta 0: no correction at all
    torch.testing.assert_close(
        model.sample_actions(batch, noise=noise, num_steps=5, guide=no_clip), unguided, atol=0, rtol=0
    )


def test_guided_first_actions_approach_the_target(setup):
    model, batch, noise, target = setup
    weight = torch.zeros(target.shape[:2])
    weight[:, :DELAY] = 1.0
    unguided = model.sample_actions(batch, noise=noise, num_steps=10)
    guided = model.sample_actions(batch, noise=noise, num_steps=10, guide=FlowGuide(target, weight))
    err_unguided = (unguided[:, :DELAY] - target[:, :DELAY]).abs().mean()
    err_guided = (guided[:, :DELAY] - target[:, :DELAY]).abs().mean()
    assert err_guided < 0.25 * err_unguided, (err_guided, err_unguided)
    assert torch.isfinite(guided).all()


def test_guidance_weight_is_clipped_at_beta():
    for beta in (0.5, 5.0, 100.0):
        for t in (0.0, 0.05, 0.3, 0.5, 0.7, 0.95, 1.0):
            assert guidance_weight(t, beta) <= beta
    assert guidance_weight(1.0, 5.0) == 5.0  # infinite at pure noise: the clip
    assert guidance_weight(0.5, 5.0) == pytest.approx(2.0)  # ((1/2)^2 + (1/2)^2) / (1/4), under the clip
    assert guidance_weight(0.3, 100.0) == pytest.approx(guidance_weight(0.7, 100.0))  # symmetric in t, 1 - t


def test_soft_mask_is_one_then_decays_then_zero():
    w = soft_mask(16, delay=4, overlap=10)
    assert w.shape == (16,)
    assert (w[:4] == 1).all() and (w[10:] == 0).all()
    assert (w[4:10] > 0).all() and (w[4:10] < 1).all() and (w[4:10].diff() < 0).all()
    with pytest.raises(ValueError):
        soft_mask(16, delay=8, overlap=6)
