"""Presets: full sizes on the meta device, the CLI table, config resolution and the FLOP formula."""

from __future__ import annotations

import pytest
import torch
import yaml
from click.testing import CliRunner
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode

from lap import cli, config
from lap.model import build_model
from lap.model import config as presets
from lap.model.synthetic import synthetic_batch

pytestmark = pytest.mark.usefixtures("one_thread")  # one torch thread per module (tests/conftest.py)

FULL = sorted(presets.PUBLISHED_VLM_PARAMS)


@pytest.mark.parametrize("name", FULL)
def test_full_presets_match_published_vlm_sizes(name):
    model = build_model(name, device="meta")
    assert all(p.is_meta for p in model.parameters())
    counts = model.parameter_counts()
    published = presets.PUBLISHED_VLM_PARAMS[name]
    assert abs(counts["vlm"] - published) / published < 0.02, counts
    assert counts["vlm"] == counts["vision_tower"] + counts["projector"] + counts["language_model"]
    assert counts["total"] == counts["vlm"] + counts["expert"] == sum(p.numel() for p in model.parameters())
    assert counts["expert"] > 0.02 * published


def test_vla0_has_no_expert_and_cpu_presets_are_small():
    assert build_model("lap-3b", variant="vla0").parameter_counts()["expert"] == 0
    sizes = {name: build_model(name).num_parameters() for name in ("tiny", "small", "scale-s", "scale-m", "scale-l")}
    assert sizes["tiny"] < sizes["small"] < 5e6
    assert sizes["scale-s"] < sizes["scale-m"] < sizes["scale-l"] < 2e7
    for name in ("tiny", "small", "scale-s"):
        assert presets.get_preset(name).vision.image_size == 64


def test_cli_model_info_prints_the_table():
    runner = CliRunner()
    res = runner.invoke(cli.main, ["model", "info", "lap-3b"])
    assert res.exit_code == 0, res.output
    for label in ("vision tower", "language model", "VLM (all of the above)", "action expert", "total"):
        assert label in res.output
    assert "published 2.92 B" in res.output
    bad = runner.invoke(cli.main, ["model", "info", "lap-4b"])
    assert bad.exit_code == 2 and "unknown model preset 'lap-4b'" in bad.output


def test_preset_plus_overrides_round_trip():
    cfg = config.ModelConfig.model_validate(
        {"preset": "small", "variant": "pi0", "vlm": {"depth": 3}, "expert": {"depth": 3}}
    )
    assert cfg.vlm.depth == 3 and cfg.vlm.width == presets.get_preset("small").vlm.width
    dumped = cfg.model_dump()
    assert dumped == {"preset": "small", "variant": "pi0", "vlm": {"depth": 3}, "expert": {"depth": 3}, "vision": {}}
    assert config.ModelConfig.model_validate(dumped) == cfg
    assert not cfg.insulate and presets.get_preset("small").insulate


def test_params_yaml_model_section_and_overrides(repo_root):
    params = config.load_params(repo_root / "params.yaml")
    assert params.model.preset == "tiny" and params.model.variant == "lap"
    changed = config.apply_overrides(params, ["model.preset=lap-3b", "model.vlm.depth=4", "model.expert.depth=4"])
    assert changed.model.vlm.width == 2048 and changed.model.vlm.depth == 4
    assert yaml.safe_load(config.dump_params(changed))["model"]["vlm"] == {"depth": 4}


@pytest.mark.parametrize(
    ("update", "message"),
    [
        ({"preset": "nope"}, "model.preset: unknown model preset 'nope'"),
        (
            {"preset": "tiny", "variant": "pi0", "knowledge_insulation": True},
            "model.knowledge_insulation: variant pi0 has no CE",
        ),
        (
            {"preset": "tiny", "expert": {"depth": 3}},
            r"model.expert.depth: expert.depth \(3\) must equal vlm.depth \(2\)",
        ),
        ({"preset": "tiny", "expert": {"num_heads": 2}}, "model.expert: expert and vlm must agree on num_heads"),
        ({"preset": "tiny", "vision": {"patch_size": 7}}, "model.vision.image_size: .*multiple of patch_size"),
        ({"preset": "tiny", "vlm": {"num_kv_heads": 3}}, "model.vlm.num_kv_heads: .*must divide num_heads"),
        ({"preset": "tiny", "varient": "lap"}, "varient: unknown key"),
    ],
)
def test_bad_model_configs_name_the_problem(update, message):
    with pytest.raises(config.ConfigError, match=message):
        config.validate_params({"model": update})


def test_build_model_variant_override_keeps_the_preset():
    model = build_model("tiny", variant="vla0")
    assert model.config.preset == "tiny" and model.config.variant == "vla0" and not model.config.has_expert
    assert all(layer.expert is None for layer in model.layers)


@pytest.mark.parametrize("variant", ["lap", "vla0"])
def test_forward_flops_formula_matches_a_flop_counter(variant):
    model = build_model("small", "cpu", variant=variant)
    batch = synthetic_batch(model.config, batch_size=1, prompt_len=10, answer_len=6)
    num_answer = int(batch.target_mask[:, 1:].sum())
    with sdpa_kernel(SDPBackend.MATH), FlopCounterMode(display=False) as counter:  # math SDPA: counted matmuls
        model.compute_loss(batch)
    formula = model.flops_per_sample(batch.tokens.shape[1], num_answer_tokens=num_answer, training=False)
    assert formula == pytest.approx(counter.get_total_flops(), rel=1e-9)
    assert model.flops_per_sample(batch.tokens.shape[1], num_answer_tokens=num_answer) == pytest.approx(3 * formula)


def test_meta_model_materializes_and_reinitializes():
    model = build_model("tiny", "meta")
    model.to_empty(device="cpu")
    model.reset_parameters()
    assert all(torch.isfinite(p).all() for p in model.parameters())
    loss, _ = model.compute_loss(synthetic_batch(model.config))
    assert torch.isfinite(loss)


def test_initialization_scales_with_fan_in_unless_fixed():
    def big_linears(model):
        return [m for m in model.modules() if isinstance(m, torch.nn.Linear) and m.weight.numel() >= 4096]

    for m in big_linears(build_model("tiny", "cpu")):
        assert m.weight.std().item() == pytest.approx(m.in_features**-0.5, rel=0.1)
    fixed = build_model(config.ModelConfig.model_validate({"preset": "tiny", "init_std": 0.02}), "cpu")
    for m in big_linears(fixed):
        assert m.weight.std().item() == pytest.approx(0.02, rel=0.1)


def test_keypoints_follow_the_brightest_patch_and_only_the_cpu_towers_have_them():
    model = build_model("tiny", "cpu")
    proj, grid = model.projector, model.config.vision.image_size // model.config.vision.patch_size
    assert proj.keypoints is not None and proj.keypoint_temperature.item() == model.config.vision.keypoint_temperature
    feat = torch.zeros(1, grid * grid, model.config.vision.width)
    row, col = grid - 1, 0  # bottom-left patch
    feat[0, row * grid + col, 3] = 5.0
    xy = proj.keypoint_xy(feat)[0, 3]
    assert xy[0].item() < -0.9 and xy[1].item() > 0.9  # x right, y down, in [-1, 1]
    assert proj.keypoint_xy(torch.zeros_like(feat)).abs().max() < 1e-6  # nothing stands out: the centre
    moved = feat.roll(1, dims=1)  # the patch one to the right
    assert proj.keypoint_xy(moved)[0, 3, 0] > xy[0]
    tokens = proj(feat)
    assert tokens.shape == (1, model.config.vision.num_tokens, model.config.vlm.width)
    assert not torch.allclose(tokens, proj(moved))  # every token of the view carries where it is
    for name in ("lap-3b", "lap-gemma3-4b"):
        assert build_model(name, "meta").projector.keypoints is None
