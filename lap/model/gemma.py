"""Gemma and Gemma3 decoder blocks: the per-stream weights of one mixture-of-transformers layer.

Leaf modules first (norms, RoPE, MLP), then the block. A block projects its own stream to queries,
keys and values, and finishes its stream once the joint attention (mot.py) has mixed all streams.
Numerics follow Hugging Face's Gemma/Gemma3 so published checkpoints load unchanged: norm weights
are offsets from 1 and normalise in float32; RoPE rotates the two halves of each head.

Legend: B batch, T tokens of this stream, D width, C condition width, N query heads,
K key/value heads, H head dim, F MLP width.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lap.model.config import DecoderConfig

NORM_EPS = 1e-6


def _rms(x_BTD: Tensor, eps: float) -> Tensor:
    x = x_BTD.float()
    return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps)


class RMSNorm(nn.Module):
    """x / rms(x) * (1 + w); w starts at zero."""

    def __init__(self, dim: int, eps: float = NORM_EPS) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.zeros(dim))

    def forward(self, x: Tensor) -> Tensor:
        return (_rms(x, self.eps) * (1.0 + self.weight.float())).type_as(x)


class AdaRMSNorm(nn.Module):
    """RMSNorm whose scale, shift and residual gate come from a condition (pi0.5's adaRMS time conditioning).

    The modulation starts at zero, so at init every expert block is an identity (gate 0) and the
    expert learns how much of each block to let through.
    """

    def __init__(self, dim: int, cond_dim: int, eps: float = NORM_EPS) -> None:
        super().__init__()
        self.eps = eps
        self.modulation = nn.Linear(cond_dim, 3 * dim)

    def forward(self, x_BTD: Tensor, cond_BC: Tensor) -> tuple[Tensor, Tensor]:
        scale_B1D, shift_B1D, gate_B1D = self.modulation(cond_BC)[:, None].chunk(3, dim=-1)
        normed = _rms(x_BTD, self.eps) * (1.0 + scale_B1D.float()) + shift_B1D.float()
        return normed.type_as(x_BTD), gate_B1D


def apply_norm(norm: nn.Module, x_BTD: Tensor, cond_BC: Tensor | None) -> tuple[Tensor, Tensor | None]:
    """Normalise with either norm kind; returns (normed, residual gate or None)."""
    if isinstance(norm, AdaRMSNorm):
        assert cond_BC is not None, "adaptive norms need the time condition"
        return norm(x_BTD, cond_BC)
    return norm(x_BTD), None


def gated_residual(x_BTD: Tensor, out_BTD: Tensor, gate_B1D: Tensor | None) -> Tensor:
    return x_BTD + (out_BTD if gate_B1D is None else out_BTD * gate_B1D)


# -- RoPE ---------------------------------------------------------------------------------------------


def rope_tables(pos_BT: Tensor, head_dim: int, base: float, scale: float = 1.0) -> tuple[Tensor, Tensor]:
    """cos, sin float32 [B, T, H] for integer positions (linear scaling divides the frequencies)."""
    exponent = torch.arange(0, head_dim, 2, device=pos_BT.device, dtype=torch.float32) / head_dim
    inv_freq = 1.0 / (base**exponent) / scale
    angle_BTh = pos_BT.float()[..., None] * inv_freq
    angle_BTH = torch.cat([angle_BTh, angle_BTh], dim=-1)
    return angle_BTH.cos(), angle_BTH.sin()


def apply_rope(x_BTNH: Tensor, cos_BTH: Tensor, sin_BTH: Tensor) -> Tensor:
    half = x_BTNH.shape[-1] // 2
    rotated = torch.cat([-x_BTNH[..., half:], x_BTNH[..., :half]], dim=-1)
    cos, sin = cos_BTH[:, :, None].to(x_BTNH.dtype), sin_BTH[:, :, None].to(x_BTNH.dtype)
    return x_BTNH * cos + rotated * sin


# -- blocks -------------------------------------------------------------------------------------------


class GatedMLP(nn.Module):
    """down(gelu_tanh(gate(x)) * up(x))."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.gate_proj = nn.Linear(dim, hidden, bias=False)
        self.up_proj = nn.Linear(dim, hidden, bias=False)
        self.down_proj = nn.Linear(hidden, dim, bias=False)

    def forward(self, x_BTD: Tensor) -> Tensor:
        return self.down_proj(F.gelu(self.gate_proj(x_BTD), approximate="tanh") * self.up_proj(x_BTD))


class DecoderBlock(nn.Module):
    """One stream's weights in one layer. `cond_dim` turns the pre-norms into adaRMS (the action expert).

    gemma: pre-attention norm, attention, pre-MLP norm, MLP.
    gemma3: adds RMSNorm on each query/key head and a norm after attention and after the MLP.
    """

    def __init__(self, cfg: DecoderConfig, *, gemma3: bool, cond_dim: int | None) -> None:
        super().__init__()
        d, n, k, h = cfg.width, cfg.num_heads, cfg.num_kv_heads, cfg.head_dim
        self.num_heads, self.num_kv_heads, self.head_dim = n, k, h
        self.scale = (cfg.query_scale or h) ** -0.5
        self.sliding_window = cfg.sliding_window

        def pre_norm() -> nn.Module:
            return AdaRMSNorm(d, cond_dim) if cond_dim else RMSNorm(d)

        self.attn_norm = pre_norm()
        self.q_proj = nn.Linear(d, n * h, bias=False)
        self.k_proj = nn.Linear(d, k * h, bias=False)
        self.v_proj = nn.Linear(d, k * h, bias=False)
        self.o_proj = nn.Linear(n * h, d, bias=False)
        self.q_norm = RMSNorm(h) if gemma3 else None
        self.k_norm = RMSNorm(h) if gemma3 else None
        self.post_attn_norm = RMSNorm(d) if gemma3 else None
        self.mlp_norm = pre_norm()
        self.mlp = GatedMLP(d, cfg.mlp_dim)
        self.post_mlp_norm = RMSNorm(d) if gemma3 else None

    def project(
        self, x_BTD: Tensor, cond_BC: Tensor | None, cos_BTH: Tensor, sin_BTH: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        """Queries [B,T,N,H], keys and values [B,T,K,H] (RoPE applied) and the attention residual gate."""
        h_BTD, gate = apply_norm(self.attn_norm, x_BTD, cond_BC)
        b, t, _ = x_BTD.shape
        q_BTNH = self.q_proj(h_BTD).view(b, t, self.num_heads, self.head_dim)
        k_BTKH = self.k_proj(h_BTD).view(b, t, self.num_kv_heads, self.head_dim)
        v_BTKH = self.v_proj(h_BTD).view(b, t, self.num_kv_heads, self.head_dim)
        if self.q_norm is not None:
            q_BTNH, k_BTKH = self.q_norm(q_BTNH), self.k_norm(k_BTKH)
        return apply_rope(q_BTNH, cos_BTH, sin_BTH), apply_rope(k_BTKH, cos_BTH, sin_BTH), v_BTKH, gate

    def finish(self, x_BTD: Tensor, attn_BTNH: Tensor, gate: Tensor | None, cond_BC: Tensor | None) -> Tensor:
        """Output projection, residual, MLP, residual."""
        out_BTD = self.o_proj(attn_BTNH.flatten(2))
        if self.post_attn_norm is not None:
            out_BTD = self.post_attn_norm(out_BTD)
        x_BTD = gated_residual(x_BTD, out_BTD, gate)
        h_BTD, gate = apply_norm(self.mlp_norm, x_BTD, cond_BC)
        out_BTD = self.mlp(h_BTD)
        if self.post_mlp_norm is not None:
            out_BTD = self.post_mlp_norm(out_BTD)
        return gated_residual(x_BTD, out_BTD, gate)
