"""Shared pieces of the model tests (this module holds no tests itself)."""

from __future__ import annotations

import torch

from lap.model.config import derive, tiny

GEMMA3_TINY = derive(
    tiny(),
    family="gemma3",
    global_every=2,
    rope_base=1e6,
    rope_scale=8.0,
    vlm={"sliding_window": 12, "query_scale": 12.0},
    expert={"sliding_window": 6},
    vision={"pool": 2, "patch_size": 8},
)
"""tiny with every Gemma3 feature: QK-norm, post-norms, local/global layers that bite, scaled RoPE, pooling."""


def randomize(model: torch.nn.Module, seed: int = 0, scale: float = 0.2) -> None:
    """Random weights everywhere: zero-initialised norms and gates would hide mistakes."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * scale)
