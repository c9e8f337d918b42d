"""The mixture-of-transformers layer: per-stream weights, one joint attention over all streams.

Stream 0 is the VLM (images + text), stream 1 the action expert. Each stream projects its own
queries, keys and values; keys and values of all streams (and of a prefix cache, when given) are
concatenated and every stream's queries attend over them under the block mask. Knowledge
insulation detaches the VLM keys and values that expert queries read, so the flow loss cannot
reach the VLM while the expert still sees its features.

A stream may be absent (None): the VLM alone fills the prefix cache and decodes text; the expert
alone denoises against a read-only cache.

Legend: B batch, T tokens of a stream, P cached prefix tokens, S keys, N query heads,
K key/value heads, H head dim, D width, C condition width.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from torch import Tensor, nn

from lap.model.attention import attend
from lap.model.config import ModelConfig
from lap.model.gemma import DecoderBlock
from lap.model.masks import Tokens

VLM, EXPERT = 0, 1


@dataclasses.dataclass(frozen=True)
class PrefixCache:
    """Keys and values of VLM tokens at every layer, with those tokens' attributes. Never mutated."""

    keys: tuple[Tensor, ...]  # per layer [B, P, K, H], RoPE applied
    values: tuple[Tensor, ...]  # per layer [B, P, K, H]
    tokens: Tokens  # the P cached tokens

    def extend(self, keys: list[Tensor], values: list[Tensor], tokens: Tokens) -> PrefixCache:
        """A new cache with more tokens appended (used by autoregressive decoding)."""
        return PrefixCache(
            keys=tuple(torch.cat([old, new], dim=1) for old, new in zip(self.keys, keys, strict=True)),
            values=tuple(torch.cat([old, new], dim=1) for old, new in zip(self.values, values, strict=True)),
            tokens=Tokens.cat([self.tokens, tokens]),
        )


@dataclasses.dataclass(frozen=True)
class Stream:
    """One stream's input to a layer."""

    x: Tensor  # [B, T, D] residual stream
    cond: Tensor | None  # [B, C] adaRMS condition (expert) or None
    rope: dict[bool, tuple[Tensor, Tensor]]  # is_local -> (cos, sin) [B, T, H]
    masks: dict[bool, Any]  # is_local -> this stream's rows of the prepared mask over all keys


class JointLayer(nn.Module):
    """Layer `index` of every stream. Local (sliding-window) layers are every layer but each global_every-th."""

    def __init__(self, cfg: ModelConfig, index: int) -> None:
        super().__init__()
        gemma3 = cfg.family == "gemma3"
        self.is_local = (index + 1) % cfg.global_every != 0
        self.vlm = DecoderBlock(cfg.vlm, gemma3=gemma3, cond_dim=None)
        self.expert = DecoderBlock(cfg.expert, gemma3=gemma3, cond_dim=cfg.expert.width) if cfg.has_expert else None

    def forward(
        self,
        streams: list[Stream | None],
        cached_kv: tuple[Tensor, Tensor] | None,
        *,
        insulate: bool,
        backend: str,
    ) -> tuple[list[Tensor | None], tuple[Tensor, Tensor] | None]:
        """New residual streams, and this layer's VLM keys/values (for a cache) when the VLM stream is present."""
        blocks = (self.vlm, self.expert)
        local = self.is_local
        proj = [None if s is None else blocks[i].project(s.x, s.cond, *s.rope[local]) for i, s in enumerate(streams)]
        # Key/value chunks in the mask's column order: cache, VLM stream, expert stream.
        chunks = [] if cached_kv is None else [(*cached_kv, True)]
        chunks += [(p[1], p[2], i == VLM) for i, p in enumerate(proj) if p is not None]
        out: list[Tensor | None] = [None, None]
        for i, s in enumerate(streams):
            if s is None:
                continue
            q_BTNH, _, _, gate = proj[i]
            cut = insulate and i == EXPERT
            k_BSKH = torch.cat([k.detach() if cut and is_vlm else k for k, _, is_vlm in chunks], dim=1)
            v_BSKH = torch.cat([v.detach() if cut and is_vlm else v for _, v, is_vlm in chunks], dim=1)
            attn_BTNH = attend(q_BTNH, k_BSKH, v_BSKH, s.masks[self.is_local], scale=blocks[i].scale, backend=backend)
            out[i] = blocks[i].finish(s.x, attn_BTNH, gate, s.cond)
        vlm_kv = None if proj[VLM] is None else (proj[VLM][1], proj[VLM][2])
        return out, vlm_kv
