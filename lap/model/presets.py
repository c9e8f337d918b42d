"""Model presets: each a few lines deriving from a base. `lap model info PRESET` prints their sizes.

Full presets follow the reference table (lap-reference-code.md section 6.1); CPU presets keep the
same architecture at sizes that train in minutes on two cores (64 x 64 images, as the embedded
default data is rendered). The scale-* family grows only the VLM (the vision tower and the expert's
width stay fixed, as in the paper's Gemma3 scaling study).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from lap.config import DecoderConfig, ModelConfig, VisionConfig

SO400M_224 = VisionConfig(image_size=224, patch_size=14, width=1152, depth=27, mlp_dim=4304, num_heads=16)
"""SigLIP So400m/14 at 224 px: 256 tokens per view (PaliGemma-3B)."""
SO400M_896 = SO400M_224.model_copy(update={"image_size": 896, "pool": 4})
"""The same tower at 896 px, pooled 4 x 4 to 256 tokens per view (Gemma 3)."""
CPU_VISION = VisionConfig(image_size=64, patch_size=16, width=32, depth=2, mlp_dim=128, num_heads=2, keypoints=True)
"""64 px views in 16 patches; the CPU presets' tower."""

PUBLISHED_VLM_PARAMS = {
    "lap-3b": 2.92e9,  # PaliGemma-3B
    "lap-gemma3-4b": 4.30e9,
    "lap-gemma3-12b": 12.2e9,
    "lap-gemma3-27b": 27.4e9,
}
"""Published VLM sizes (vision tower included) the full presets must match within 2%."""


def derive(base: ModelConfig, **updates: Any) -> ModelConfig:
    """`base` with `updates` applied (nested dicts update nested sections), validated."""
    from lap.config import _deep_merge

    return ModelConfig.model_validate(_deep_merge(base.model_dump(), updates))


def lap_3b() -> ModelConfig:
    """PaliGemma-3B (SigLIP So400m/14 at 224 + gemma_2b) with the gemma_300m action expert."""
    return ModelConfig(
        family="gemma",
        vocab_size=257_152,
        vlm=DecoderConfig(width=2048, depth=18, mlp_dim=16_384, num_heads=8, num_kv_heads=1, head_dim=256),
        expert=DecoderConfig(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256),
        vision=SO400M_224,
    )


def _gemma3(width: int, depth: int, mlp_dim: int, heads: int, kv_heads: int, head_dim: int) -> ModelConfig:
    # Vocab 262,208 as the published HF checkpoints' embedding (the JAX release has 262,144).
    attn = {"num_heads": heads, "num_kv_heads": kv_heads, "head_dim": head_dim}
    return ModelConfig(
        family="gemma3",
        vocab_size=262_208,
        max_token_len=800,
        global_every=6,
        rope_base=1_000_000.0,
        rope_scale=8.0,
        vlm=DecoderConfig(width=width, depth=depth, mlp_dim=mlp_dim, sliding_window=1024, **attn),
        expert=DecoderConfig(width=768, depth=depth, mlp_dim=3072, sliding_window=512, **attn),
        vision=SO400M_896,
    )


def lap_gemma3_4b() -> ModelConfig:
    """Gemma 3 4B with the gemma3_300m expert (34 layers, 8 / 4 heads)."""
    return _gemma3(2560, 34, 10_240, 8, 4, 256)


def lap_gemma3_12b() -> ModelConfig:
    """Gemma 3 12B with the gemma3_300m_48 expert (48 layers, 16 / 8 heads)."""
    return _gemma3(3840, 48, 15_360, 16, 8, 256)


def lap_gemma3_27b() -> ModelConfig:
    """Gemma 3 27B with the gemma3_300m_62 expert (62 layers, 32 / 16 heads of 128); queries scaled by 168."""
    return derive(_gemma3(5376, 62, 21_504, 32, 16, 128), vlm={"query_scale": 168.0})


def tiny() -> ModelConfig:
    """The debug preset: a few hundred CPU steps in minutes."""
    return ModelConfig(
        family="gemma",
        vocab_size=2048,
        max_token_len=128,  # digit-split state tokens take 40: 96 cut 9% of the simulator's rows
        vlm=DecoderConfig(width=64, depth=2, mlp_dim=256, num_heads=4, num_kv_heads=1, head_dim=16),
        expert=DecoderConfig(width=32, depth=2, mlp_dim=128, num_heads=4, num_kv_heads=1, head_dim=16),
        vision=CPU_VISION,
    )


def small() -> ModelConfig:
    """A few times tiny: 4 layers, 128 wide, 64 tokens per view."""
    return derive(
        tiny(),
        vocab_size=4096,
        vlm={"width": 128, "depth": 4, "mlp_dim": 512, "head_dim": 32},
        expert={"width": 64, "depth": 4, "mlp_dim": 256, "head_dim": 32},
        vision={"patch_size": 8, "width": 64, "mlp_dim": 256},
    )


def _scale(width: int, depth: int, num_heads: int) -> ModelConfig:
    attn = {"num_heads": num_heads, "num_kv_heads": 1, "head_dim": 32}
    return derive(
        small(),
        vlm={"width": width, "depth": depth, "mlp_dim": 4 * width, **attn},
        expert={"width": 64, "depth": depth, "mlp_dim": 256, **attn},
    )


def scale_s() -> ModelConfig:
    """CPU scaling study, smallest VLM (2 layers x 64)."""
    return _scale(64, 2, 2)


def scale_m() -> ModelConfig:
    """CPU scaling study, middle VLM (3 layers x 128)."""
    return _scale(128, 3, 4)


def scale_l() -> ModelConfig:
    """CPU scaling study, largest VLM (4 layers x 256)."""
    return _scale(256, 4, 8)


PRESETS: dict[str, Callable[[], ModelConfig]] = {
    "lap-3b": lap_3b,
    "lap-gemma3-4b": lap_gemma3_4b,
    "lap-gemma3-12b": lap_gemma3_12b,
    "lap-gemma3-27b": lap_gemma3_27b,
    "tiny": tiny,
    "small": small,
    "scale-s": scale_s,
    "scale-m": scale_m,
    "scale-l": scale_l,
}


def _lookup(name: str) -> Callable[[], ModelConfig]:
    if name not in PRESETS:
        raise ValueError(f"unknown model preset {name!r}; known: {', '.join(PRESETS)}")
    return PRESETS[name]


def get_preset(name: str) -> ModelConfig:
    """The named preset, with `preset` set so it dumps as just its name."""
    return _lookup(name)().model_copy(update={"preset": name})


def preset_dump(name: str, *, mode: str = "python") -> dict[str, Any]:
    """Every field of the named preset (what `preset: NAME` in params.yaml expands to)."""
    return _lookup(name)().model_dump(mode=mode)
