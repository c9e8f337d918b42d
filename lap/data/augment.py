"""Image augmentation, batched in torch on the training device (reference section 5.1).

Legend: B batch, V camera views, H height, W width, N = B * V images.

Every view of a robot sample gets the reference chain with its own draws: a random crop to
`crop_scale` of each side resized back to H x W, a rotation within +-rotation_deg (one affine resample
for both, bilinear, zeros outside), then color jitter (brightness, contrast, saturation factors in
[1 - j, 1 + j]). VQA samples are left untouched (the two frames must stay comparable). The wrist view
of a robot sample is blacked out with wrist_dropout_prob; it stays marked valid with keep_black_prob
(the reference's random_mask_prob), so the model also sees valid black images.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F

from lap.data.config import LoaderConfig
from lap.types import Batch

_GRAY = (0.299, 0.587, 0.114)


def _uniform(n: int, lo: float, hi: float, generator: torch.Generator, device: torch.device) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=generator, device=device)


def _crop_rotate(x_NCHW: torch.Tensor, cfg: LoaderConfig, generator: torch.Generator) -> torch.Tensor:
    """Crop (side fraction s, random centre) + resize + rotate as one affine map in normalized coordinates:
    an output point p samples the input at c + s R(theta) p."""
    n, device, s = x_NCHW.shape[0], x_NCHW.device, cfg.crop_scale
    theta = torch.deg2rad(_uniform(n, -cfg.rotation_deg, cfg.rotation_deg, generator, device))
    cx = _uniform(n, -(1 - s), 1 - s, generator, device)
    cy = _uniform(n, -(1 - s), 1 - s, generator, device)
    cos, sin = torch.cos(theta) * s, torch.sin(theta) * s
    affine_N23 = torch.stack([torch.stack([cos, -sin, cx], -1), torch.stack([sin, cos, cy], -1)], 1)
    grid = F.affine_grid(affine_N23, list(x_NCHW.shape), align_corners=False)
    return F.grid_sample(x_NCHW, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def _gray(x_NCHW: torch.Tensor) -> torch.Tensor:
    """[N, 1, H, W] luma."""
    return _GRAY[0] * x_NCHW[:, 0:1] + _GRAY[1] * x_NCHW[:, 1:2] + _GRAY[2] * x_NCHW[:, 2:3]


def _color_jitter(x_NCHW: torch.Tensor, cfg: LoaderConfig, generator: torch.Generator) -> torch.Tensor:
    """Brightness, contrast (around the image's mean luma), saturation (around each pixel's luma); in place."""
    n, device = x_NCHW.shape[0], x_NCHW.device
    b, c, s = (
        _uniform(n, 1 - j, 1 + j, generator, device).view(n, 1, 1, 1)
        for j in (cfg.brightness, cfg.contrast, cfg.saturation)
    )
    x = x_NCHW.mul_(b).clamp_(0, 1)
    mean = _gray(x).mean(dim=(2, 3), keepdim=True)
    x = x.sub_(mean).mul_(c).add_(mean).clamp_(0, 1)
    gray = _gray(x)
    return x.sub_(gray).mul_(s).add_(gray).clamp_(0, 1)


def augment_images(
    images_BVHW3: torch.Tensor, apply_B: torch.Tensor, cfg: LoaderConfig, generator: torch.Generator
) -> torch.Tensor:
    """uint8 [B, V, H, W, 3] -> augmented uint8, rows where apply_B is False unchanged."""
    B, V, H, W, _ = images_BVHW3.shape
    if H != W:
        raise ValueError(f"augment: expected square images (resized with padding), got {H} x {W}")
    x_NCHW = images_BVHW3.reshape(B * V, H, W, 3).permute(0, 3, 1, 2).float().div_(255.0)
    x_NCHW = _color_jitter(_crop_rotate(x_NCHW, cfg, generator), cfg, generator)
    out_BVHW3 = x_NCHW.mul_(255.0).round_().to(torch.uint8).permute(0, 2, 3, 1).reshape(B, V, H, W, 3)
    return torch.where(apply_B.view(B, 1, 1, 1, 1), out_BVHW3, images_BVHW3)


def drop_wrist(
    images_BVHW3: torch.Tensor,
    valid_BV: torch.Tensor,
    apply_B: torch.Tensor,
    cfg: LoaderConfig,
    generator: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Black out view 1 (the wrist) of the rows in apply_B with wrist_dropout_prob; mark it invalid unless
    the keep_black_prob draw keeps it."""
    B, device = images_BVHW3.shape[0], images_BVHW3.device
    drop_B = (torch.rand(B, generator=generator, device=device) < cfg.wrist_dropout_prob) & apply_B & valid_BV[:, 1]
    keep_B = torch.rand(B, generator=generator, device=device) < cfg.keep_black_prob
    images = images_BVHW3.clone()
    images[drop_B, 1] = 0
    valid = valid_BV.clone()
    valid[:, 1] &= ~(drop_B & ~keep_B)
    return images, valid


def augmentation_seed(seed: int, epoch: int, index: int) -> int:
    """One generator seed per batch position, so a resumed run augments exactly as an uninterrupted one."""
    return ((seed * 1_000_003 + epoch) * 0x9E3779B1 + index) & (2**63 - 1)


def augment_batch(batch: Batch, cfg: LoaderConfig, generator: torch.Generator) -> Batch:
    """The training augmentation of a batch already on its device (robot samples only)."""
    if batch.is_vqa is None:
        raise ValueError("augment_batch: the batch has no is_vqa field (collate it with lap.data.collate.Collator)")
    robot_B = ~batch.is_vqa
    images = augment_images(batch.images, robot_B, cfg, generator)
    valid = batch.image_valid
    if images.shape[1] > 1:
        images, valid = drop_wrist(images, valid, robot_B, cfg, generator)
    return dataclasses.replace(batch, images=images, image_valid=valid)


def make_generator(device: torch.device | str, seed: int) -> torch.Generator:
    generator = torch.Generator(device=device)
    generator.manual_seed(int(seed) % (2**63 - 1))
    return generator
