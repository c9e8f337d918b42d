"""VLM-only pre-training on questions about images (the vlm_pretrain stage): cross-entropy on the answers.

    model = build_vlm(model_cfg, tokenizer)           # the VLA-0 variant: the VLM alone, no action expert
    train_vlm(model, images, rows, cfg, seed=...)     # rows: (image index, question, answer)
    answers = answer_questions(model, images, rows, cfg)

One process, one device; the checkpoint is the VLM alone (lap.model.weights.save_vlm_weights), which every
method's pre-training loads through pretrain.vlm_weights. The corpus is the caller's (lap.sim.vl_corpus).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch

from lap.config import VlmPretrainConfig
from lap.methods import vla0 as vlm_only
from lap.model.config import ModelConfig, derive
from lap.model.vla import LapModel, build_model
from lap.types import Batch, Tokenizer

log = logging.getLogger(__name__)

STATE_DIM = 10
"""The Batch's state width (the model reads none: it is in the prompt of the methods, absent here)."""


class Row(NamedTuple):
    image: int  # index into the images array
    question: str
    answer: str


def build_vlm(model: ModelConfig, tokenizer: Tokenizer, *, seed: int) -> LapModel:
    """The VLM of `model` (VLA-0 variant: no expert), with the tokenizer's vocabulary, seeded init."""
    cfg = derive(model, variant=vlm_only.METHOD.name, vocab_size=tokenizer.vocab_size)
    torch.manual_seed(seed)
    return build_model(cfg, device="cpu", tokenizer=tokenizer)


def make_batch(
    model: LapModel, images_NHW3: np.ndarray, rows: Sequence[Row], tokenizer: Tokenizer, *, with_answers: bool
) -> Batch:
    """The rows as a Batch: view 0 the scene image, other views invalid; tokens BOS + question (+ answer + EOS)."""
    cfg = model.config
    seqs, num_answer = [], []
    for r in rows:
        prompt = [tokenizer.bos_id, *tokenizer.encode(r.question)]
        answer = [*tokenizer.encode(r.answer), tokenizer.eos_id] if with_answers else []
        seqs.append(prompt + answer)
        num_answer.append(len(answer))
    b, length = len(rows), max(len(s) for s in seqs)
    tokens = torch.full((b, length), tokenizer.pad_id, dtype=torch.int64)
    valid = torch.zeros((b, length), dtype=torch.bool)
    target = torch.zeros((b, length), dtype=torch.bool)
    for i, (seq, n) in enumerate(zip(seqs, num_answer, strict=True)):
        tokens[i, : len(seq)], valid[i, : len(seq)] = torch.tensor(seq), True
        target[i, len(seq) - n : len(seq)] = n > 0
    size = cfg.vision.image_size
    images = torch.zeros((b, cfg.num_views, size, size, 3), dtype=torch.uint8)
    images[:, 0] = torch.from_numpy(images_NHW3[[r.image for r in rows]])
    image_valid = torch.zeros((b, cfg.num_views), dtype=torch.bool)
    image_valid[:, 0] = True
    return Batch(
        images=images, image_valid=image_valid, tokens=tokens, token_valid=valid, target_mask=target,
        ce_weight=torch.ones(b), state=torch.zeros((b, STATE_DIM)),
        actions=torch.zeros((b, cfg.action_horizon, cfg.action_dim)), flow_weight=torch.zeros(b),
    )  # fmt: skip


def lr_at(step: int, cfg: VlmPretrainConfig) -> float:
    """Linear warmup to cfg.lr, then cosine to 0 at num_steps."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.num_steps - cfg.warmup_steps)
    return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def train_vlm(
    model: LapModel,
    images_NHW3: np.ndarray,
    rows: Sequence[Row],
    tokenizer: Tokenizer,
    cfg: VlmPretrainConfig,
    *,
    seed: int,
) -> dict[str, float]:
    """cfg.num_steps AdamW steps on random batches of rows (CE on the answers); returns the last losses."""
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=(0.9, 0.95), weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(seed)
    model.train()
    started, losses = time.perf_counter(), []
    for step in range(cfg.num_steps):
        for group in optimizer.param_groups:
            group["lr"] = lr_at(step, cfg)
        picked = rng.choice(len(rows), size=min(cfg.batch_size, len(rows)), replace=False)
        batch = make_batch(model, images_NHW3, [rows[i] for i in picked], tokenizer, with_answers=True)
        _, ce, metrics = model.losses(batch)
        optimizer.zero_grad(set_to_none=True)
        ce.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        losses.append(float(ce.detach()))
        if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.num_steps:
            log.info("vlm_pretrain step %d/%d: ce %.4f, token accuracy %.3f (%.1f s)", step + 1, cfg.num_steps,
                     np.mean(losses[-cfg.log_every :]), float(metrics["token_accuracy"]),
                     time.perf_counter() - started)  # fmt: skip
    tail = losses[-cfg.log_every :]
    return {"train/ce_loss": float(np.mean(tail)), "train/seconds": round(time.perf_counter() - started, 1)}


@torch.no_grad()
def answer_questions(
    model: LapModel, images_NHW3: np.ndarray, rows: Sequence[Row], tokenizer: Tokenizer, cfg: VlmPretrainConfig
) -> list[str]:
    """Greedy answers, decoded to text."""
    model.eval()
    out: list[str] = []
    for start in range(0, len(rows), cfg.eval_batch_size):
        chunk = rows[start : start + cfg.eval_batch_size]
        batch = make_batch(model, images_NHW3, chunk, tokenizer, with_answers=False)
        ids = model.generate(batch, max_new_tokens=cfg.max_answer_tokens)
        out.extend(tokenizer.decode(row.tolist()).strip() for row in ids)
    return out
