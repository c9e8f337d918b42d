"""Parameter counts per part and the FLOP formula of a LapModel.

Parts, by parameter name: vision_tower (`vision.*`), projector (`projector.*`), language_model
(`embed.*`, `layers.*.vlm.*`, `vlm_norm.*`) and expert (everything else: `layers.*.expert.*`,
`expert_norm.*`, `action_head.*`). The VLM is the first three.
"""

from __future__ import annotations

from collections.abc import Iterator

from torch import nn


def part_of(name: str) -> str:
    """vision_tower, projector, language_model or expert, for a parameter or module name."""
    if name.startswith("vision."):
        return "vision_tower"
    if name.startswith("projector."):
        return "projector"
    if name.startswith(("embed.", "vlm_norm.")) or ".vlm." in name:
        return "language_model"
    return "expert"


def parameter_counts(model: nn.Module) -> dict[str, int]:
    """Parameters per part, plus vlm (vision tower + projector + language model) and total."""
    counts = dict.fromkeys(("vision_tower", "projector", "language_model", "expert"), 0)
    for name, p in model.named_parameters():
        counts[part_of(name)] += p.numel()
    counts["vlm"] = counts["vision_tower"] + counts["projector"] + counts["language_model"]
    counts["total"] = counts["vlm"] + counts["expert"]
    return counts


def vlm_parameters(model: nn.Module) -> Iterator[tuple[str, nn.Parameter]]:
    """The VLM's named parameters (e.g. to check knowledge insulation)."""
    for name, p in model.named_parameters():
        if part_of(name) != "expert":
            yield name, p


def _matmul_weights(model: nn.Module) -> dict[str, int]:
    """Matmul weights per group of equal token counts (see flops_per_sample)."""
    sums = dict.fromkeys(("vision", "projector", "per_view", "vlm", "expert", "per_sample"), 0)
    for name, module in model.named_modules():
        if not isinstance(module, nn.Linear | nn.Conv2d):
            continue
        if name.endswith("modulation") or ".time_" in name:
            key = "per_sample"
        elif name == "projector.keypoints":
            key = "per_view"
        else:
            key = {"vision_tower": "vision", "projector": "projector", "language_model": "vlm"}.get(
                part_of(name + "."), "expert"
            )
        sums[key] += module.weight.numel()
    return sums


def forward_flops(model: nn.Module, num_text_tokens: int, *, num_answer_tokens: int = 0) -> dict[str, float]:
    """Forward matmul FLOPs of one sample by where they run (dense attention: masked entries count, as the
    kernels compute them): vision (tower + projector), layers (the joint layers, with the action in/out
    projections and the time MLP) and lm_head (the tied head over the answer tokens).

    2 x matmul weights x tokens through them: vision tower: patches; projector: image tokens (its keypoints:
    once per view, after 2 x patches x width x 2 for their coordinates); VLM layers:
    P = image tokens + L; expert layers and action in/out: A; adaRMS modulations and the time MLP: 1; the
    LM head: the answer tokens. Attention: 4 x S_q x S_k x heads x head_dim per layer (QK^T and AV), with
    S = P + A in the joint layers and the patch count in the vision tower.
    """
    cfg, v = model.config, model.config.vision
    patches, image_tokens = (v.image_size // v.patch_size) ** 2, v.num_tokens
    prefix = cfg.num_views * image_tokens + num_text_tokens
    actions = cfg.action_horizon if cfg.has_expert else 0
    weights = _matmul_weights(model)
    vision = 2 * (weights["vision"] * cfg.num_views * patches + weights["projector"] * cfg.num_views * image_tokens)
    vision += cfg.num_views * v.depth * 4 * patches**2 * v.width
    if v.keypoints:  # softmax-weighted grid coordinates, then one projection per view
        vision += cfg.num_views * (2 * patches * v.width * 2 + 2 * weights["per_view"])
    layers = 2 * (weights["vlm"] * prefix + weights["expert"] * actions + weights["per_sample"])
    layers += cfg.vlm.depth * 4 * (prefix + actions) ** 2 * cfg.vlm.num_heads * cfg.vlm.head_dim
    lm_head = 2 * cfg.vlm.width * cfg.vocab_size * num_answer_tokens
    return {"vision": float(vision), "layers": float(layers), "lm_head": float(lm_head)}


def flops_per_sample(
    model: nn.Module, num_text_tokens: int, *, num_answer_tokens: int = 0, training: bool = True
) -> float:
    """Matmul FLOPs of one sample (forward_flops summed); training = 3 x forward (backward = 2 x forward)."""
    forward = sum(forward_flops(model, num_text_tokens, num_answer_tokens=num_answer_tokens).values())
    return float(3 * forward if training else forward)
