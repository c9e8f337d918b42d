"""Load published Hugging Face PaliGemma / Gemma3 safetensors checkpoints into the VLM.

Supported: google/paligemma-3b-pt-224 (and other PaliGemma-1 checkpoints) and
google/gemma-3-{4b,12b,27b}-pt, from a local directory (config.json + model.safetensors or
sharded model-*.safetensors with model.safetensors.index.json). The action expert keeps its own init.

Checkpoint keys come in more than one layout: the published one (`language_model.model.*`,
`vision_tower.vision_model.*`, written by transformers 4) and transformers 5's
(`vision_tower.*` on disk, `model.language_model.*` in memory). An explicit prefix table first brings
every key to one canonical layout; an explicit per-key map then names the parameter it fills.
The vlm_pretrain stage's checkpoints (save_vlm_weights) use the same layout, with lap_vlm.json in place of
config.json. Loading fails, listing the keys, if any checkpoint key is unused, any VLM parameter is left unfilled
or any shape differs, and when config.json describes another architecture than the model's.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from lap.methods import vla0 as vlm_only
from lap.model.config import DecoderConfig, ModelConfig, VisionConfig

log = logging.getLogger(__name__)

PREFIXES = (
    ("model.language_model.", "language_model."),
    ("language_model.model.", "language_model."),
    ("language_model.lm_head.", "lm_head."),
    ("model.vision_tower.vision_model.", "vision_tower."),
    ("model.vision_tower.", "vision_tower."),
    ("vision_tower.vision_model.", "vision_tower."),
    ("model.multi_modal_projector.", "multi_modal_projector."),
)
"""(layout prefix, canonical prefix); the first match wins."""

_VISION_LAYER = (
    ("layer_norm1", "norm1"),
    ("self_attn.q_proj", "q_proj"),
    ("self_attn.k_proj", "k_proj"),
    ("self_attn.v_proj", "v_proj"),
    ("self_attn.out_proj", "o_proj"),
    ("layer_norm2", "norm2"),
    ("mlp.fc1", "fc1"),
    ("mlp.fc2", "fc2"),
)
_TEXT_LAYER = (
    ("input_layernorm", "attn_norm"),
    ("self_attn.q_proj", "q_proj"),
    ("self_attn.k_proj", "k_proj"),
    ("self_attn.v_proj", "v_proj"),
    ("self_attn.o_proj", "o_proj"),
    ("mlp.gate_proj", "mlp.gate_proj"),
    ("mlp.up_proj", "mlp.up_proj"),
    ("mlp.down_proj", "mlp.down_proj"),
)
_GEMMA_NORMS = (("post_attention_layernorm", "mlp_norm"),)  # Gemma 1 names its pre-MLP norm "post attention"
_GEMMA3_NORMS = (
    ("self_attn.q_norm", "q_norm"),
    ("self_attn.k_norm", "k_norm"),
    ("post_attention_layernorm", "post_attn_norm"),
    ("pre_feedforward_layernorm", "mlp_norm"),
    ("post_feedforward_layernorm", "post_mlp_norm"),
)


def canonical_key(key: str) -> str:
    for prefix, canonical in PREFIXES:
        if key.startswith(prefix):
            return canonical + key[len(prefix) :]
    return key


def vlm_key_map(cfg: ModelConfig) -> dict[str, tuple[str, bool]]:
    """Canonical checkpoint key -> (our parameter name, stored transposed)."""
    key_map: dict[str, tuple[str, bool]] = {
        "language_model.embed_tokens.weight": ("embed.weight", False),
        "language_model.norm.weight": ("vlm_norm.weight", False),
        "vision_tower.embeddings.patch_embedding.weight": ("vision.patch_embed.weight", False),
        "vision_tower.embeddings.patch_embedding.bias": ("vision.patch_embed.bias", False),
        "vision_tower.embeddings.position_embedding.weight": ("vision.pos_embed", False),
        "vision_tower.post_layernorm.weight": ("vision.final_norm.weight", False),
        "vision_tower.post_layernorm.bias": ("vision.final_norm.bias", False),
    }
    for i in range(cfg.vision.depth):
        for src, dst in _VISION_LAYER:
            for leaf in ("weight", "bias"):
                key_map[f"vision_tower.encoder.layers.{i}.{src}.{leaf}"] = (f"vision.blocks.{i}.{dst}.{leaf}", False)
    norms = _GEMMA3_NORMS if cfg.family == "gemma3" else _GEMMA_NORMS
    for i in range(cfg.vlm.depth):
        for src, dst in _TEXT_LAYER + norms:
            key_map[f"language_model.layers.{i}.{src}.weight"] = (f"layers.{i}.vlm.{dst}.weight", False)
    if cfg.family == "gemma3":
        key_map["multi_modal_projector.mm_input_projection_weight"] = ("projector.linear.weight", True)
        key_map["multi_modal_projector.mm_soft_emb_norm.weight"] = ("projector.norm.weight", False)
    else:
        key_map["multi_modal_projector.linear.weight"] = ("projector.linear.weight", False)
        key_map["multi_modal_projector.linear.bias"] = ("projector.linear.bias", False)
    return key_map


def checkpoint_files(directory: str | Path) -> list[Path]:
    """The safetensors files of a checkpoint directory (sharded via model.safetensors.index.json or not)."""
    directory = Path(directory)
    index = directory / "model.safetensors.index.json"
    if index.is_file():
        names = sorted(set(json.loads(index.read_text())["weight_map"].values()))
        return [directory / name for name in names]
    files = sorted(directory.glob("*.safetensors"))
    if not files:
        raise FileNotFoundError(f"{directory}: no *.safetensors checkpoint files")
    return files


def load_vlm_weights(model: torch.nn.Module, directory: str | Path) -> dict[str, Any]:
    """Fill the VLM of a materialized LapModel from a checkpoint; returns {"files", "tensors"}."""
    from safetensors import safe_open

    directory = Path(directory)
    if (directory / "config.json").is_file():
        check_architecture(model.config, directory)
    elif (directory / LAP_VLM_META).is_file():
        check_lap_architecture(model.config, directory)
    params = dict(model.named_parameters())
    if any(p.is_meta for p in params.values()):
        raise ValueError("load_vlm_weights: the model is on the meta device; build it on a real device first")
    key_map, files = vlm_key_map(model.config), checkpoint_files(directory)
    filled, unexpected, mismatched, lm_head = set(), [], [], None
    for path in files:
        with safe_open(str(path), framework="pt") as f:
            for key in f.keys():
                canonical = canonical_key(key)
                if canonical == "lm_head.weight":
                    lm_head = f.get_tensor(key)
                elif canonical.startswith(LAP_ONLY) and canonical[len(LAP_ONLY) :] in params:
                    key_map[canonical] = (canonical[len(LAP_ONLY) :], False)  # filled below, never "missing"
                    mismatched += _copy(params, canonical[len(LAP_ONLY) :], f.get_tensor(key), key, filled)
                elif canonical not in key_map:
                    unexpected.append(f"{path.name}:{key}")
                else:
                    name, transposed = key_map[canonical]
                    tensor = f.get_tensor(key)
                    mismatched += _copy(params, name, tensor.T if transposed else tensor, key, filled)
    if lm_head is not None and not torch.equal(lm_head.to(params["embed.weight"]), params["embed.weight"].detach()):
        mismatched.append("lm_head.weight differs from the token embedding (only tied heads are supported)")
    missing = sorted({name for name, _ in key_map.values()} - filled)
    raise_if_bad(
        f"{directory}: checkpoint does not match the VLM",
        {"unexpected": unexpected, "missing": missing, "mismatched": mismatched},
    )
    log.info("loaded %d VLM tensors from %s (%d files)", len(filled), directory, len(files))
    return {"files": [str(p) for p in files], "tensors": len(filled)}


def _copy(params: dict[str, torch.nn.Parameter], name: str, tensor: torch.Tensor, key: str, filled: set) -> list[str]:
    """Copy checkpoint `key`'s tensor into parameter `name`; [the mismatch] instead when the shapes differ (then
    `name` counts as filled: reported as mismatched, not again as missing)."""
    filled.add(name)
    if tuple(tensor.shape) != tuple(params[name].shape):
        return [f"{key} {tuple(tensor.shape)} -> {name} {tuple(params[name].shape)}"]
    with torch.no_grad():
        params[name].copy_(tensor)
    return []


def raise_if_bad(header: str, problems: Mapping[str, list[str]], *, shown: int = 25) -> None:
    """ValueError(header + every non-empty kind of problem, the first `shown` items each) when any is non-empty:
    the one report of a checkpoint that does not fit the model (HF safetensors here, openpi's orbax in
    lap.model.openpi_weights)."""
    lines = []
    for kind, items in problems.items():
        if items:
            more = f"\n    ... and {len(items) - shown} more" if len(items) > shown else ""
            lines.append(f"  {len(items)} {kind}:\n    " + "\n    ".join(items[:shown]) + more)
    if lines:
        raise ValueError(header + "\n" + "\n".join(lines))


# -- architecture from config.json ------------------------------------------------------------------


def model_config_from_hf(
    directory: str | Path, *, expert: DecoderConfig | None = None, **overrides: Any
) -> ModelConfig:
    """A ModelConfig whose VLM matches the checkpoint's config.json; the expert defaults to half the VLM width."""
    path = Path(directory) / "config.json"
    hf = json.loads(path.read_text())
    family = {"paligemma": "gemma", "gemma3": "gemma3"}.get(hf.get("model_type"))
    if family is None:
        raise ValueError(f"{path}: model_type {hf.get('model_type')!r} is not paligemma or gemma3")
    text, vision = hf["text_config"], hf["vision_config"]
    _check_supported(path, text, vision, family)
    vlm = _decoder_from_hf(text, family)
    if expert is None:
        width = vlm.width // 2
        expert = vlm.model_copy(update={"width": width, "mlp_dim": 4 * width, "query_scale": None})
    fields: dict[str, Any] = {
        "family": family,
        "vocab_size": text["vocab_size"],
        "vlm": vlm,
        "expert": expert,
        "vision": _vision_from_hf(hf, vision, family),
        **_rope_from_hf(path, text, family),
    }
    return ModelConfig.model_validate({**fields, **overrides})


def check_architecture(cfg: ModelConfig, directory: str | Path) -> None:
    """Raise, listing every difference, when config.json describes another VLM than `cfg`."""
    # A method without an expert (VLA-0): config.json describes no expert to hold to the VLM's attention shape.
    want = model_config_from_hf(directory, expert=cfg.expert, variant=vlm_only.METHOD.name)
    fields = ("family", "vocab_size", "vlm", "vision", "global_every", "rope_base", "rope_local_base", "rope_scale")
    diffs = [
        f"{k}: checkpoint {getattr(want, k)!r}, model {getattr(cfg, k)!r}"
        for k in fields
        if getattr(want, k) != getattr(cfg, k)
    ]
    if diffs:
        raise ValueError(
            f"{Path(directory) / 'config.json'}: architecture differs from the model\n  " + "\n  ".join(diffs)
        )


def _check_supported(path: Path, text: dict[str, Any], vision: dict[str, Any], family: str) -> None:
    problems = []
    act = text.get("hidden_activation") or text.get("hidden_act")
    if act not in (None, "gelu_pytorch_tanh"):
        problems.append(f"text hidden activation {act!r} (only gelu_pytorch_tanh)")
    for key in ("attn_logit_softcapping", "final_logit_softcapping"):
        if text.get(key) is not None:
            problems.append(f"text {key}={text[key]} (Gemma 2 features are not implemented)")
    if family == "gemma" and text.get("model_type", "gemma") != "gemma":
        problems.append(f"text model_type {text.get('model_type')!r} (PaliGemma 1 uses gemma)")
    if text.get("rms_norm_eps", 1e-6) != 1e-6 or vision.get("layer_norm_eps", 1e-6) != 1e-6:
        problems.append("norm eps other than 1e-6")
    if not text.get("tie_word_embeddings", True):
        problems.append("untied LM head")
    if problems:
        raise ValueError(f"{path}: unsupported architecture: " + "; ".join(problems))


def _decoder_from_hf(text: dict[str, Any], family: str) -> DecoderConfig:
    head_dim = text.get("head_dim") or text["hidden_size"] // text["num_attention_heads"]
    scalar = text.get("query_pre_attn_scalar")
    return DecoderConfig(
        width=text["hidden_size"],
        depth=text["num_hidden_layers"],
        mlp_dim=text["intermediate_size"],
        num_heads=text["num_attention_heads"],
        num_kv_heads=text.get("num_key_value_heads", text["num_attention_heads"]),
        head_dim=head_dim,
        query_scale=float(scalar) if family == "gemma3" and scalar and scalar != head_dim else None,
        sliding_window=text.get("sliding_window") if family == "gemma3" else None,
    )


def _vision_from_hf(hf: dict[str, Any], vision: dict[str, Any], family: str) -> VisionConfig:
    grid = vision["image_size"] // vision["patch_size"]
    pool = grid // math.isqrt(hf.get("mm_tokens_per_image", 256)) if family == "gemma3" else 1
    return VisionConfig(
        image_size=vision["image_size"],
        patch_size=vision["patch_size"],
        width=vision["hidden_size"],
        depth=vision["num_hidden_layers"],
        mlp_dim=vision["intermediate_size"],
        num_heads=vision["num_attention_heads"],
        pool=pool,
    )


def _rope_from_hf(path: Path, text: dict[str, Any], family: str) -> dict[str, Any]:
    """global_every, rope_base, rope_local_base, rope_scale from either config.json format."""
    params = text.get("rope_parameters")
    if family == "gemma":
        base = (params or {}).get("rope_theta", text.get("rope_theta", 10_000.0))
        return {"global_every": 1, "rope_base": float(base), "rope_local_base": float(base), "rope_scale": 1.0}
    if params and "full_attention" in params:  # transformers 5: one entry per layer type
        full, local = params["full_attention"], params.get("sliding_attention", {})
    else:  # transformers 4: rope_theta, rope_local_base_freq, rope_scaling
        full = {"rope_theta": text.get("rope_theta", 1e6), **(text.get("rope_scaling") or {})}
        local = {"rope_theta": text.get("rope_local_base_freq", 1e4)}
    for which in (full, local):
        if which.get("rope_type", which.get("type", "default")) not in ("default", "linear"):
            raise ValueError(f"{path}: RoPE type {which.get('rope_type')!r} is not supported (default or linear)")
    return {
        "global_every": _global_every(path, text),
        "rope_base": float(full["rope_theta"]),
        "rope_local_base": float(local.get("rope_theta", 1e4)),
        "rope_scale": float(full.get("factor", 1.0)),
    }


def _global_every(path: Path, text: dict[str, Any]) -> int:
    types = text.get("layer_types")
    if not types:
        return int(text.get("sliding_window_pattern", 6))
    every = types.index("full_attention") + 1 if "full_attention" in types else len(types) + 1
    expected = ["full_attention" if (i + 1) % every == 0 else "sliding_attention" for i in range(len(types))]
    if types != expected:
        raise ValueError(f"{path}: layer_types must put a global layer every Nth layer, got {types}")
    return every


# -- checkpoints of lap's own VLM pre-training (the vlm_pretrain stage) --------------------------------

LAP_ONLY = "lap."
"""Key prefix of VLM tensors no HF checkpoint has (the CPU presets' keypoint projector): lap's own checkpoints."""
LAP_VLM_META = "lap_vlm.json"
"""Written beside model.safetensors by save_vlm_weights: the architecture and what trained it."""


def save_vlm_weights(model: torch.nn.Module, directory: str | Path, meta: Mapping[str, Any]) -> Path:
    """Write the VLM of `model` as model.safetensors in the canonical HF layout load_vlm_weights reads, plus the
    projector tensors HF has no key for under "lap." (the action expert is left out), and lap_vlm.json (`meta` and
    the architecture); returns the directory."""
    from safetensors.torch import save_file

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    params, key_map = dict(model.named_parameters()), vlm_key_map(model.config)
    tensors = {
        key: (params[name].detach().T if transposed else params[name].detach()).contiguous().cpu()
        for key, (name, transposed) in key_map.items()
    }
    known = {name for name, _ in key_map.values()}
    for name, p in params.items():  # the VLM's own extras (keypoint projector), never the expert's tensors
        if name.startswith("projector.") and name not in known:
            tensors[LAP_ONLY + name] = p.detach().contiguous().cpu()
    save_file(tensors, str(directory / "model.safetensors"))
    arch = vlm_architecture(model.config)
    doc = {"format": "lap.vlm-pretrain/1", "architecture": arch, **meta}
    (directory / LAP_VLM_META).write_text(json.dumps(doc, indent=1))
    return directory


def vlm_architecture(cfg: ModelConfig) -> dict[str, Any]:
    """The resolved fields that decide the VLM's tensors (a ModelConfig's own dump keeps only a preset's changes)."""
    fields = ("family", "vocab_size", "vlm", "vision")
    values = {k: getattr(cfg, k) for k in fields}
    return {k: v.model_dump(mode="json") if hasattr(v, "model_dump") else v for k, v in values.items()}


def check_lap_architecture(cfg: ModelConfig, directory: str | Path) -> None:
    """Raise, listing every difference, when lap_vlm.json describes another VLM than `cfg`."""
    path = Path(directory) / LAP_VLM_META
    want, have = json.loads(path.read_text())["architecture"], vlm_architecture(cfg)
    diffs = [f"{k}: checkpoint {want[k]!r}, model {have[k]!r}" for k in want if want[k] != have[k]]
    if diffs:
        raise ValueError(f"{path}: architecture differs from the model\n  " + "\n  ".join(diffs))


def vlm_weights_digest(directory: str | Path) -> str:
    """sha256 of a VLM checkpoint's safetensors files (names and bytes, in checkpoint_files order)."""
    import hashlib

    digest = hashlib.sha256()
    for path in checkpoint_files(directory):
        digest.update(path.name.encode() + b"\0")
        with path.open("rb") as f:
            for block in iter(lambda: f.read(1 << 24), b""):
                digest.update(block)
    return digest.hexdigest()


def vlm_origin(directory: str | Path | None) -> dict[str, str]:
    """What a run's VLM started from: {"source": "random"}, or the checkpoint's path, sha256 and kind."""
    if not directory:
        return {"source": "random"}
    kind = "lap-vlm-pretrain" if (Path(directory) / LAP_VLM_META).is_file() else "hf"
    return {"source": kind, "path": str(directory), "sha256": vlm_weights_digest(directory)}
