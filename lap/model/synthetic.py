"""Synthetic batches laid out as the loader lays them out, for model tests and benchmarks.

Each row is BOS + prompt + answer (ending in EOS), right-padded; rows differ in prompt length so
padding is exercised. Images and ids are random; nothing here is a learned or recorded value.
"""

from __future__ import annotations

import torch

from lap.model.config import ModelConfig
from lap.types import STATE_DIM, Batch

BOS, EOS, PAD = 2, 1, 0


def synthetic_batch(
    cfg: ModelConfig,
    *,
    batch_size: int = 2,
    prompt_len: int = 10,
    answer_len: int = 6,
    seed: int = 0,
    answer_ids: tuple[int, int] | None = None,
    drop_last_wrist: bool = True,
) -> Batch:
    """A Batch for `cfg`: prompt ids drawn from [3, vocab/2), answer ids from `answer_ids` (default the same).

    Row i's prompt is (i % 3) tokens shorter than prompt_len. With drop_last_wrist the last row's
    second view is marked missing.
    """
    gen = torch.Generator().manual_seed(seed)
    num_text = 1 + prompt_len + answer_len
    low, high = answer_ids or (3, cfg.vocab_size // 2)
    tokens = torch.full((batch_size, num_text), PAD, dtype=torch.long)
    target = torch.zeros(batch_size, num_text, dtype=torch.bool)
    for i in range(batch_size):
        n_prompt = max(prompt_len - i % 3, 0)
        prompt = torch.randint(3, cfg.vocab_size // 2, (n_prompt,), generator=gen)
        answer = torch.randint(low, high, (answer_len - 1,), generator=gen)
        row = torch.cat([torch.tensor([BOS]), prompt, answer, torch.tensor([EOS])])
        tokens[i, : len(row)] = row
        target[i, 1 + n_prompt : len(row)] = True
    size = cfg.vision.image_size
    image_valid = torch.ones(batch_size, cfg.num_views, dtype=torch.bool)
    if drop_last_wrist and cfg.num_views > 1:
        image_valid[-1, 1:] = False
    return Batch(
        images=torch.randint(0, 256, (batch_size, cfg.num_views, size, size, 3), generator=gen, dtype=torch.uint8),
        image_valid=image_valid,
        tokens=tokens,
        token_valid=tokens != PAD,
        target_mask=target,
        ce_weight=torch.ones(batch_size),
        state=torch.rand(batch_size, STATE_DIM, generator=gen) * 2 - 1,
        actions=(torch.randn(batch_size, cfg.action_horizon, cfg.action_dim, generator=gen) * 0.5).clamp(-1, 1),
        flow_weight=torch.ones(batch_size),
    )
