"""Masks and positions by hand, per variant; what the expert can and cannot see; knowledge insulation."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from lap.model import build_model, masks
from lap.model.config import derive, tiny
from lap.model.sizes import vlm_parameters
from lap.model.synthetic import synthetic_batch
from lap.types import Batch
from tests.helpers.model import GEMMA3_TINY, randomize

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)

VARIANTS = ("lap", "pi05_fast", "pi0", "vla0", "lap_cotrain")


def _grid(rows: list[str]) -> torch.Tensor:
    return torch.tensor([[c == "1" for c in row.replace(" ", "")] for row in rows])


# One view of one token each (8 px, 8 px patches), two views with the second missing, 2 actions.
# Text: BOS, one prompt token, two answer tokens (the last is EOS), one pad.
HAND_CFG = derive(tiny(), vision={"image_size": 8, "patch_size": 8}, action_horizon=2)


def _hand_batch() -> Batch:
    return Batch(
        images=torch.zeros(1, 2, 8, 8, 3, dtype=torch.uint8),
        image_valid=torch.tensor([[True, False]]),
        tokens=torch.tensor([[2, 7, 9, 1, 0]]),
        token_valid=torch.tensor([[True, True, True, True, False]]),
        target_mask=torch.tensor([[False, False, True, True, False]]),
        ce_weight=torch.ones(1),
        state=torch.zeros(1, 10),
        actions=torch.zeros(1, 2, 7),
        flow_weight=torch.ones(1),
    )


#            columns: I0 I1 B  P  A  A  pad X  X    (I1 is the missing view)
LAP_ALLOWED = [
    "1 0 1 1 0 0 0 0 0",  # image: bidirectional prefix
    "0 0 0 0 0 0 0 0 0",  # missing view
    "1 0 1 1 0 0 0 0 0",  # BOS
    "1 0 1 1 0 0 0 0 0",  # prompt
    "1 0 1 1 1 0 0 0 0",  # answer 1: prefix + itself
    "1 0 1 1 1 1 0 0 0",  # answer 2 (EOS): causal
    "0 0 0 0 0 0 0 0 0",  # pad
    "1 0 1 1 0 0 0 1 1",  # action: prefix and all actions, never the answer
    "1 0 1 1 0 0 0 1 1",
]
LAP_POS = [0, 0, 1, 2, 3, 4, 4, 3, 4]
PI0_ALLOWED = ["0 0 0 0 0 0 0 0 0" if i in (4, 5) else row for i, row in enumerate(LAP_ALLOWED)]  # answers dropped
PI0_POS = [0, 0, 1, 2, 2, 2, 2, 3, 4]
EXPECTED = {
    "lap": (LAP_ALLOWED, LAP_POS),
    "pi05_fast": (LAP_ALLOWED, LAP_POS),
    "lap_cotrain": (LAP_ALLOWED, LAP_POS),
    "pi0": (PI0_ALLOWED, PI0_POS),  # no CE: answer tokens are dropped from the sequence
    "vla0": ([row[:13] for row in LAP_ALLOWED[:7]], LAP_POS[:7]),  # no expert: no action tokens
}


@pytest.mark.parametrize("variant", VARIANTS)
def test_training_sequence_mask_by_hand(variant):
    model = build_model(HAND_CFG, "cpu", variant=variant)
    tok = model.training_tokens(_hand_batch())
    want_allowed, want_pos = EXPECTED[variant]
    assert torch.equal(masks.allowed(tok, tok)[0], _grid(want_allowed))
    assert tok.pos[0].tolist() == want_pos


def test_finite_rows_and_window_by_hand():
    tok = masks.Tokens(
        kind=torch.tensor([[masks.PROMPT, masks.ANSWER, masks.ANSWER, masks.ANSWER]]),
        pos=torch.tensor([[0, 1, 2, 3]]),
        valid=torch.tensor([[True, True, True, False]]),
    )
    allowed = masks.allowed(tok, tok)
    assert torch.equal(allowed[0], _grid(["1000", "1100", "1110", "0000"]))
    assert torch.equal(masks.within_window(allowed, tok, tok, 2)[0], _grid(["1000", "1100", "0110", "0000"]))
    assert torch.equal(masks.finite_rows(allowed)[0], _grid(["1000", "1100", "1110", "1111"]))


def test_rules_table_is_what_the_docs_say():
    assert masks.RULES[masks.ACTION] == {masks.IMAGE: "all", masks.PROMPT: "all", masks.ACTION: "all"}
    assert masks.RULES[masks.ANSWER][masks.ANSWER] == "causal"
    assert all(masks.ACTION not in masks.RULES[k] for k in (masks.IMAGE, masks.PROMPT, masks.ANSWER))


@pytest.mark.parametrize("family", ["gemma", "gemma3"])
def test_perturbing_answer_tokens_leaves_the_expert_unchanged(family):
    cfg = tiny() if family == "gemma" else GEMMA3_TINY
    model = build_model(cfg, "cpu")
    randomize(model)
    batch = synthetic_batch(cfg, batch_size=3)
    x_t, t = torch.randn(3, cfg.action_horizon, 7), torch.rand(3)
    base = model.velocity(batch, x_t, t)
    other = torch.where(batch.target_mask, (batch.tokens * 7 + 11) % (cfg.vocab_size // 2) + 3, batch.tokens)
    assert not torch.equal(other, batch.tokens)
    assert torch.equal(model.velocity(dataclasses.replace(batch, tokens=other), x_t, t), base)
    # The check can fail: a prompt token does reach the expert.
    prompt = batch.token_valid & ~batch.target_mask
    changed = torch.where(prompt & (torch.arange(batch.tokens.shape[1]) == 3), batch.tokens + 1, batch.tokens)
    assert not torch.allclose(model.velocity(dataclasses.replace(batch, tokens=changed), x_t, t), base)


@pytest.mark.parametrize("insulate", [True, False])
def test_knowledge_insulation_cuts_exactly_the_flow_gradient(insulate):
    model = build_model(derive(tiny(), knowledge_insulation=insulate), "cpu")
    randomize(model)
    flow, ce, _ = model.losses(synthetic_batch(model.config, batch_size=3))
    flow.backward(retain_graph=True)
    vlm = dict(vlm_parameters(model))
    grads = {n: p.grad for n, p in vlm.items() if p.grad is not None and bool(p.grad.abs().sum() > 0)}
    expert = [p.grad for n, p in model.named_parameters() if n not in vlm]
    assert all(g is not None and bool(g.abs().sum() > 0) for g in expert[:4])
    if insulate:
        assert grads == {}
    else:
        for name in (
            "vision.patch_embed.weight",
            "projector.linear.weight",
            "embed.weight",
            "layers.1.vlm.k_proj.weight",
        ):
            assert name in grads, name
    model.zero_grad()
    ce.backward()  # CE reaches the VLM either way
    assert any(p.grad is not None and bool(p.grad.abs().sum() > 0) for p in vlm.values())


def test_padding_and_missing_views_do_not_change_valid_outputs():
    cfg = tiny()
    model = build_model(cfg, "cpu")
    randomize(model)
    batch = synthetic_batch(cfg, batch_size=3)
    x_t, t = torch.randn(3, cfg.action_horizon, 7), torch.rand(3)
    base = model.velocity(batch, x_t, t)
    pad = torch.zeros(3, 4, dtype=torch.long)
    padded = dataclasses.replace(
        batch,
        tokens=torch.cat([batch.tokens, pad], 1),
        token_valid=torch.cat([batch.token_valid, pad.bool()], 1),
        target_mask=torch.cat([batch.target_mask, pad.bool()], 1),
    )
    torch.testing.assert_close(model.velocity(padded, x_t, t), base, atol=1e-5, rtol=1e-5)
    images = batch.images.clone()
    images[-1, 1] = 255 - images[-1, 1]  # the last row's wrist view is marked missing
    torch.testing.assert_close(model.velocity(dataclasses.replace(batch, images=images), x_t, t), base)
