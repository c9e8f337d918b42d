"""`lap model info PRESET|CHECKPOINT`: a preset's (or a checkpoint's) parameter counts, built on the meta device."""

from __future__ import annotations

from lap.model.config import PUBLISHED_VLM_PARAMS, ModelConfig
from lap.model.vla import build_model

_ROWS = (
    ("vision_tower", "vision tower"),
    ("projector", "projector"),
    ("language_model", "language model"),
    ("vlm", "VLM (all of the above)"),
    ("expert", "action expert (+ heads)"),
    ("total", "total"),
)


def describe_preset(name: str | ModelConfig, *, variant: str | None = None, source: str | None = None) -> str:
    """A table of parameter counts; the VLM row compares against the published size where there is one.

    `name` may be a ModelConfig (a checkpoint's), then `source` names where it came from."""
    model = build_model(name, device="meta", variant=variant)
    cfg, counts = model.config, model.parameter_counts()
    name = name if isinstance(name, str) else (cfg.preset or "(custom)")
    where = f" ({source})" if source else ""
    lines = [f"preset {name}{where}: variant {cfg.variant}, family {cfg.family}, built on meta", ""]
    lines.append(f"{'part':<26}{'parameters':>16}")
    for key, label in _ROWS:
        line = f"{label:<26}{counts[key]:>16,}"
        if key == "vlm" and name in PUBLISHED_VLM_PARAMS:
            published = PUBLISHED_VLM_PARAMS[name]
            line += f"   published {published / 1e9:.2f} B ({(counts[key] - published) / published:+.2%})"
        lines.append(line)
    v = cfg.vision
    lines += [
        "",
        f"images: {cfg.num_views} views of {v.image_size} px -> {v.num_tokens} tokens each; "
        f"text tokens {cfg.max_token_len}; actions {cfg.action_horizon} x {cfg.action_dim}",
        f"VLM {cfg.vlm.depth} x {cfg.vlm.width} (MLP {cfg.vlm.mlp_dim}, heads {cfg.vlm.num_heads}/"
        f"{cfg.vlm.num_kv_heads} x {cfg.vlm.head_dim}); expert width {cfg.expert.width} (MLP {cfg.expert.mlp_dim}); "
        f"knowledge insulation {'on' if cfg.insulate else 'off'}",
    ]
    return "\n".join(lines)
