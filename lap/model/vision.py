"""SigLIP vision tower and the projectors that turn its patch features into VLM tokens.

PaliGemma projects every patch with one biased linear layer; Gemma3 average-pools the patch grid,
RMS-normalises and projects without bias. Neither scales image tokens by sqrt(width) (only text
embeddings are scaled), as Hugging Face's implementations.

Legend: N images (batch x views), P patches, G patch-grid side, W tower width, D VLM width.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lap.model.config import VisionConfig
from lap.model.gemma import RMSNorm

LAYER_NORM_EPS = 1e-6


class VisionBlock(nn.Module):
    """Pre-LayerNorm transformer block with biased projections and a GELU(tanh) MLP."""

    def __init__(self, cfg: VisionConfig) -> None:
        super().__init__()
        w = cfg.width
        self.num_heads = cfg.num_heads
        self.norm1 = nn.LayerNorm(w, eps=LAYER_NORM_EPS)
        self.q_proj, self.k_proj, self.v_proj = nn.Linear(w, w), nn.Linear(w, w), nn.Linear(w, w)
        self.o_proj = nn.Linear(w, w)
        self.norm2 = nn.LayerNorm(w, eps=LAYER_NORM_EPS)
        self.fc1 = nn.Linear(w, cfg.mlp_dim)
        self.fc2 = nn.Linear(cfg.mlp_dim, w)

    def forward(self, x_NPW: Tensor) -> Tensor:
        n, p, w = x_NPW.shape
        h = self.norm1(x_NPW)

        def heads(proj: nn.Linear) -> Tensor:
            return proj(h).view(n, p, self.num_heads, w // self.num_heads).transpose(1, 2)

        attn = F.scaled_dot_product_attention(heads(self.q_proj), heads(self.k_proj), heads(self.v_proj))
        x_NPW = x_NPW + self.o_proj(attn.transpose(1, 2).reshape(n, p, w))
        return x_NPW + self.fc2(F.gelu(self.fc1(self.norm2(x_NPW)), approximate="tanh"))


class VisionTower(nn.Module):
    """Patch embedding + learned positions + encoder + final LayerNorm: images in [-1, 1] to patch features."""

    def __init__(self, cfg: VisionConfig) -> None:
        super().__init__()
        self.cfg = cfg
        num_patches = (cfg.image_size // cfg.patch_size) ** 2
        self.patch_embed = nn.Conv2d(3, cfg.width, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.pos_embed = nn.Parameter(torch.zeros(num_patches, cfg.width))
        self.blocks = nn.ModuleList(VisionBlock(cfg) for _ in range(cfg.depth))
        self.final_norm = nn.LayerNorm(cfg.width, eps=LAYER_NORM_EPS)

    def forward(self, pixels_N3HW: Tensor) -> Tensor:
        x_NPW = self.patch_embed(pixels_N3HW).flatten(2).transpose(1, 2) + self.pos_embed
        for block in self.blocks:
            x_NPW = block(x_NPW)
        return self.final_norm(x_NPW)


class Projector(nn.Module):
    """Patch features [N, P, W] to image tokens [N, P / pool^2, D], plus the view's keypoints when configured."""

    def __init__(self, cfg: VisionConfig, out_dim: int, *, gemma3: bool) -> None:
        super().__init__()
        self.grid = cfg.image_size // cfg.patch_size
        self.pool = cfg.pool
        self.norm = RMSNorm(cfg.width) if gemma3 else None
        self.linear = nn.Linear(cfg.width, out_dim, bias=not gemma3)
        self.keypoints = nn.Linear(2 * cfg.width, out_dim) if cfg.keypoints else None
        self.keypoint_temperature = (
            nn.Parameter(torch.empty(1)) if cfg.keypoints else None
        )  # 1-D: FSDP2 shards no scalars

    def forward(self, feat_NPW: Tensor) -> Tensor:
        tokens = self._tokens(feat_NPW)
        if self.keypoints is None:
            return tokens
        return tokens + self.keypoints(self.keypoint_xy(feat_NPW).flatten(1))[:, None, :]

    def keypoint_xy(self, feat_NPW: Tensor) -> Tensor:
        """[N, W, 2]: each channel's softmax over the patch grid, as expected (x, y) in [-1, 1] (x right, y down)."""
        weight_NPW = (feat_NPW * self.keypoint_temperature).softmax(dim=1)
        axis = torch.linspace(-1.0, 1.0, self.grid, device=feat_NPW.device, dtype=weight_NPW.dtype)
        xy_P2 = torch.stack(torch.meshgrid(axis, axis, indexing="xy"), dim=-1).reshape(-1, 2)
        return torch.einsum("npw,pc->nwc", weight_NPW, xy_P2)

    def _tokens(self, feat_NPW: Tensor) -> Tensor:
        if self.pool > 1:
            n, _, w = feat_NPW.shape
            grid_NWGG = feat_NPW.transpose(1, 2).reshape(n, w, self.grid, self.grid)
            feat_NPW = F.avg_pool2d(grid_NWGG, self.pool).flatten(2).transpose(1, 2)
        if self.norm is not None:
            feat_NPW = self.norm(feat_NPW)
        return self.linear(feat_NPW)
