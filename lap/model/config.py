"""The `model` section and the presets it starts from: one module, since a configuration expands its preset
and every preset is a configuration. `lap model info PRESET` prints their sizes.

Model presets: each a few lines deriving from a base. `lap model info PRESET` prints their sizes.

Full presets follow the reference table (lap-reference-code.md section 6.1); CPU presets keep the
same architecture at sizes that train in minutes on two cores (64 x 64 images, as the embedded
default data is rendered). The scale-* family grows only the VLM (the vision tower and the expert's
width stay fixed, as in the paper's Gemma3 scaling study).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, Field, model_serializer, model_validator

from lap.methods import registry as methods
from lap.methods.method import Method
from lap.sections import FieldError, Section, deep_diff, deep_merge


class _Stack(Section):
    """What a transformer stack of either kind declares: its width, layers, MLP and attention heads."""

    width: int = Field(gt=0)
    """Residual width D."""
    depth: int = Field(gt=0)
    """Number of layers (a decoder expert's must equal the VLM's: they share one attention per layer)."""
    mlp_dim: int = Field(gt=0)
    """Hidden width of the MLP (gated in a decoder)."""
    num_heads: int = Field(gt=0)
    """Query heads; a vision tower's must divide its width."""


class DecoderConfig(_Stack):
    """One Gemma decoder stack: the VLM's language model or the action expert."""

    num_kv_heads: int = Field(gt=0)
    """Key/value heads (grouped-query attention); must divide num_heads."""
    head_dim: int = Field(gt=0)
    """Width of one attention head."""
    query_scale: float | None = Field(None, gt=0)
    """Queries are scaled by query_scale ** -0.5 (Gemma3's query_pre_attn_scalar). None: head_dim."""
    sliding_window: int | None = Field(None, gt=0)
    """In local layers a query drops keys this many positions or more behind it. None: local layers are global."""

    @model_validator(mode="after")
    def _heads_group(self) -> DecoderConfig:
        if self.num_heads % self.num_kv_heads:
            raise FieldError(
                "num_kv_heads", f"num_kv_heads ({self.num_kv_heads}) must divide num_heads ({self.num_heads})"
            )
        return self


class VisionConfig(_Stack):
    """The SigLIP vision tower (an encoder stack) and how its patch grid becomes image tokens."""

    image_size: int = Field(gt=0)
    """Square input size in pixels; the data side resizes every camera view to it."""
    patch_size: int = Field(gt=0)
    """Patch side in pixels; image_size must be a multiple."""
    pool: int = Field(1, gt=0)
    """Average-pool the patch grid by this factor before projecting (Gemma3: 4, so 896 px gives 256 tokens)."""
    keypoints: bool = False
    """Add the view's spatial-softmax keypoints (each tower channel's expected x, y over the patch grid),
    projected to the VLM width, to every image token of the view. The CPU presets: a tower trained from
    scratch otherwise tells the action expert what it sees, not where (docs/model.md). SigLIP and the
    released checkpoints have no such layer."""
    keypoint_temperature: float = Field(10.0, gt=0)
    """Initial value of the learned softmax temperature of the keypoints (1 leaves them near the centre)."""

    @model_validator(mode="after")
    def _grid(self) -> VisionConfig:
        if self.image_size % self.patch_size:
            raise FieldError(
                "image_size", f"image_size ({self.image_size}) must be a multiple of patch_size ({self.patch_size})"
            )
        if (self.image_size // self.patch_size) % self.pool:
            raise FieldError("pool", f"the {self.image_size // self.patch_size}-patch grid must be a multiple of pool")
        if self.width % self.num_heads:
            raise FieldError("num_heads", f"num_heads ({self.num_heads}) must divide width ({self.width})")
        return self

    @property
    def num_tokens(self) -> int:
        """Image tokens per camera view."""
        return (self.image_size // self.patch_size // self.pool) ** 2


ModelVariant = Annotated[str, AfterValidator(methods.check_name)]
"""A registered method's name (lap.methods.registry)."""


class ModelConfig(Section):
    """The model. Written as a preset name plus the keys that differ from it (`lap model info PRESET`).

    `preset: tiny` alone gives the whole tiny architecture; every other key given overrides the
    preset's value (nested keys too: `vlm: {depth: 4}`). Dumps are written back the same way, as the
    preset plus the keys that differ, so an override such as `--set model.preset=small` stays
    meaningful. With `preset` unset every architecture key is required.
    """

    preset: str | None = None
    """Architecture preset this configuration starts from (lap/model/config.py)."""
    variant: ModelVariant = methods.DEFAULT
    """The method (lap.methods): lap: language-action CE + expert + KI; pi05_fast: FAST-token CE + expert + KI;
    pi0: expert only; vla0: VLM only, digit targets decoded autoregressively; lap_cotrain: lap plus VQA samples."""
    family: Literal["gemma", "gemma3"]
    """Block design: gemma (PaliGemma) or gemma3 (QK-norm, post-norms, local/global layers)."""
    vocab_size: int = Field(gt=0)
    """Embedded token ids, including the reserved top ids (FAST tokens); equals the tokenizer's vocab_size."""
    vlm: DecoderConfig
    """The VLM's language model (expert 0, loadable from PaliGemma / Gemma3 checkpoints)."""
    expert: DecoderConfig
    """The flow-matching action expert (expert 1); unused by vla0."""
    vision: VisionConfig
    """The vision tower."""
    num_views: int = Field(2, gt=0)
    """Camera views per sample (primary + wrist)."""
    action_horizon: int = Field(16, gt=0)
    """Actions per chunk A (reference: 16; 10 for LIBERO and VLA-0)."""
    action_dim: int = Field(7, gt=0)
    """Dimensions of one action."""
    max_token_len: int = Field(180, gt=0)
    """Text tokens L the loader pads to (reference: 180 lap, 390 vla0, 800 Gemma3)."""
    global_every: int = Field(1, gt=0)
    """Every Nth layer is global and the others local (Gemma3: 6; 1: all layers global)."""
    rope_base: float = Field(10_000.0, gt=0)
    """RoPE base of the global layers (Gemma3: 1e6)."""
    rope_local_base: float = Field(10_000.0, gt=0)
    """RoPE base of the local layers."""
    rope_scale: float = Field(1.0, gt=0)
    """Linear RoPE position scaling of the global layers (Gemma3 4B-27B: 8)."""
    knowledge_insulation: bool | None = None
    """Stop-gradient on the VLM keys/values that expert queries read. None: the variant's default (on for lap,
    pi05_fast and lap_cotrain, off for pi0; vla0 has no expert)."""
    language_loss_weight: float = Field(0.8, ge=0)
    """lambda in loss = flow + lambda * CE (paper: 0.8 pre-training, 0.4 fine-tuning; reference code: 1.0)."""
    time_beta: tuple[float, float] = (1.5, 1.0)
    """Flow-matching training times t ~ Beta(a, b), mass near t = 1 (noise)."""
    time_min: float = Field(0.001, ge=0, lt=1)
    """Training times are scaled into (time_min, 1]."""
    attention: Literal["sdpa", "flex"] = "sdpa"
    """sdpa: scaled_dot_product_attention with boolean masks (any device); flex: FlexAttention block masks (GPU)."""
    compute_dtype: Literal["float32", "bfloat16"] = "float32"
    """Matmul dtype (bfloat16 runs under autocast; norms, softmax statistics and losses stay float32)."""
    compile: bool = False
    """torch.compile each joint layer and the vision tower (GPU)."""
    init_std: float | None = Field(None, gt=0)
    """Std of the normal initialisation of linear, conv and embedding weights when training from scratch.
    None: fan_in ** -0.5 per layer (about Gemma's 0.02 at 2048 wide; 0.02 leaves a 64-wide model's
    attention uniform for hundreds of steps, docs/model.md)."""

    @model_validator(mode="before")
    @classmethod
    def _start_from_preset(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("preset") is not None:
            try:
                base = preset_dump(data["preset"])
            except ValueError as exc:
                raise FieldError("preset", str(exc)) from None
            return deep_merge(base, data)
        return data

    @model_serializer(mode="wrap")
    def _relative_to_preset(self, handler: Any, info: Any) -> dict[str, Any]:
        full = handler(self)
        if self.preset is None or not isinstance(full, dict):
            return full
        return {"preset": self.preset, **deep_diff(full, preset_dump(self.preset, mode=info.mode))}

    @model_validator(mode="after")
    def _consistent(self) -> ModelConfig:
        vlm, exp = self.vlm, self.expert
        if self.has_expert:
            if exp.depth != vlm.depth:
                raise FieldError("expert.depth", f"expert.depth ({exp.depth}) must equal vlm.depth ({vlm.depth})")
            shared = ("num_heads", "num_kv_heads", "head_dim")
            if any(getattr(exp, k) != getattr(vlm, k) for k in shared):
                raise FieldError("expert", f"expert and vlm must agree on {', '.join(shared)} to share one attention")
        if self.has_expert and not self.has_ce and self.knowledge_insulation:
            raise FieldError(
                "knowledge_insulation",
                f"variant {self.variant} has no CE, so knowledge insulation would leave the VLM untrained",
            )
        return self

    @property
    def method(self) -> Method:
        """What the variant is (lap.methods.registry)."""
        return methods.get(self.variant)

    @property
    def has_expert(self) -> bool:
        """The variant trains a flow-matching action expert."""
        return self.method.has_expert

    @property
    def has_ce(self) -> bool:
        """The variant supervises the VLM with cross-entropy on answer tokens."""
        return self.method.has_ce

    @property
    def insulate(self) -> bool:
        """Knowledge insulation is on (resolved from the variant when unset)."""
        if not self.has_expert:
            return False
        return self.method.insulate_by_default if self.knowledge_insulation is None else self.knowledge_insulation


# -- presets -----------------------------------------------------------------------------------------------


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
    """`base` with `updates` applied (nested dicts update nested sections), validated: the one way a model
    configuration is made from another (a preset from its base, a method's variant, a matched vocabulary)."""
    return ModelConfig.model_validate(deep_merge(base.model_dump(mode="json"), updates))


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
        max_token_len=128,  # room for 40 digit-split state tokens beside the prompt (docs/experiments.md)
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
