from __future__ import annotations

import subprocess
import sys

import pytest
import yaml

from lap import config


def test_shipped_params_validate(repo_root):
    params = config.load_params(repo_root / "params.yaml")
    assert params.language_action.rotation_step_deg == 10.0


def test_bad_value_names_key_path(tmp_path, repo_root):
    raw = yaml.safe_load((repo_root / "params.yaml").read_text())
    raw["language_action"]["rotation_step_deg"] = -5
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(config.ConfigError) as info:
        config.load_params(path)
    assert "language_action.rotation_step_deg: must be > 0, got -5" in str(info.value)


def test_unknown_key_is_rejected(tmp_path, repo_root):
    raw = yaml.safe_load((repo_root / "params.yaml").read_text())
    raw["language_action"]["rotation_stepdeg"] = 10
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(config.ConfigError, match=r"language_action.rotation_stepdeg: unknown key"):
        config.load_params(path)


def test_unknown_section_is_rejected():
    with pytest.raises(config.ConfigError, match=r"trainng: unknown key"):
        config.validate_params({"trainng": {}})


def test_overrides_revalidate(repo_root):
    params = config.load_params(repo_root / "params.yaml")
    changed = config.apply_overrides(params, ["language_action.rotation_step_deg=1"])
    assert changed.language_action.rotation_step_deg == 1
    with pytest.raises(config.ConfigError, match="must be > 0"):
        config.apply_overrides(params, ["language_action.rotation_step_deg=0"])


@pytest.mark.parametrize("key", ["serve.rtc_beta", "evaluate.closed_loop.rtc_beta"])
def test_a_negative_rtc_beta_names_its_key(repo_root, key):
    params = config.load_params(repo_root / "params.yaml")
    with pytest.raises(config.ConfigError, match=rf"{key}: must be >= 0, got -1"):
        config.apply_overrides(params, [f"{key}=-1"])


def test_rtc_beta_defaults_to_the_papers_clip():
    from lap.model.guidance import DEFAULT_BETA

    assert config.ServeConfig().rtc_beta == config.ClosedLoopEvalConfig().rtc_beta == DEFAULT_BETA == 5.0


def test_cli_config_check_fails_with_key_path(tmp_path, repo_root):
    raw = yaml.safe_load((repo_root / "params.yaml").read_text())
    raw["language_action"]["state_bins"] = 1
    bad = tmp_path / "params.yaml"
    bad.write_text(yaml.safe_dump(raw))
    ok = subprocess.run(
        [sys.executable, "-m", "lap.cli", "config", "check", str(repo_root / "params.yaml")],
        capture_output=True,
        text=True,
    )
    assert ok.returncode == 0, ok.stderr
    res = subprocess.run([sys.executable, "-m", "lap.cli", "config", "check", str(bad)], capture_output=True, text=True)
    assert res.returncode == 2
    assert "language_action.state_bins: must be >= 2, got 1" in res.stderr


def test_shipped_profiles_resolve(repo_root):
    params = config.load_params(repo_root / "params.yaml")
    assert {"default", "full-oxe", "scaling"} <= set(params.profiles)
    assert config.apply_profile(params, "default") == params
    oxe = config.apply_profile(params, "full-oxe")
    assert oxe.data.mixture == "full-oxe" and oxe.model.preset == "lap-3b" and oxe.shards.image_size == 224
    assert {s.name for s in oxe.fetch.all_sources} <= {s.name for s in oxe.data.sources}
    scaling = config.apply_profile(params, "scaling")
    assert scaling.pretrain.scaling_presets == ("lap-gemma3-4b", "lap-gemma3-12b", "lap-gemma3-27b")
    assert config.profile_overrides(params, "scaling")[0] == (
        "pretrain.scaling_presets=[lap-gemma3-4b,lap-gemma3-12b,lap-gemma3-27b]"
    )


def test_embedded_default_trains_without_insulation_and_the_paper_profiles_with_it(repo_root):
    from lap.train.driver import pretrain_model

    params = config.load_params(repo_root / "params.yaml")
    # the CPU VLM starts from random weights: nothing to insulate (docs/model.md)
    assert not any(pretrain_model(params, m).insulate for m in params.pretrain.methods)
    for profile in ("full-oxe", "scaling"):
        paper = config.apply_profile(params, profile)
        on = {m: pretrain_model(paper, m).insulate for m in ("lap", "pi05_fast", "pi0", "vla0", "lap_cotrain")}
        assert on == {"lap": True, "pi05_fast": True, "pi0": False, "vla0": False, "lap_cotrain": True}, profile


def test_bad_profiles_fail_with_the_key_path(repo_root):
    params = config.load_params(repo_root / "params.yaml")
    with pytest.raises(config.ConfigError, match="profiles.nope: no such profile; known: default"):
        config.apply_profile(params, "nope")
    raw = params.model_dump(mode="json")
    raw["profiles"]["typo"] = {"set": {"pretrain.num_step": 5}}
    with pytest.raises(config.ConfigError, match=r"(?s)profiles.typo: .*pretrain.num_step: unknown key"):
        config.apply_profile(config.validate_params(raw), "typo")
    raw["profiles"]["typo"] = {"set": {"pretrain.num_steps": -1}}
    with pytest.raises(config.ConfigError, match=r"pretrain.num_steps: must be > 0, got -1"):
        config.apply_profile(config.validate_params(raw), "typo")
    raw["profiles"]["typo"] = {"set": {"data.mixture": "two words"}}
    with pytest.raises(config.ConfigError, match=r"profiles.typo.set: .*no spaces"):
        config.validate_params(raw)
    raw["profiles"]["typo"] = {"set": {"fetch.sources": [{"name": "x"}]}}
    with pytest.raises(config.ConfigError, match=r"scalar or a list of scalars"):
        config.validate_params(raw)


def test_fetch_source_set_is_added_to_the_sources():
    src = {"name": "a", "url": "memory://a"}
    cfg = config.FetchConfig(sources=[src], source_sets={"more": [{"name": "b", "url": "memory://b"}]},
                             source_set="more")  # fmt: skip
    assert [s.name for s in cfg.all_sources] == ["a", "b"]
    with pytest.raises(ValueError, match="source_set 'other' is not one of the source_sets"):
        config.FetchConfig(source_set="other")
    with pytest.raises(ValueError, match="source names must be unique"):
        config.FetchConfig(sources=[src], source_sets={"dup": [src]}, source_set="dup")


def test_cli_profile_prints_dvc_arguments(repo_root):
    run = [sys.executable, "-m", "lap.cli", "config", "profile"]
    listed = subprocess.run(run, cwd=repo_root, capture_output=True, text=True, check=True).stdout
    assert listed.startswith("default: ") and "\nscaling: " in listed
    args = subprocess.run([*run, "full-oxe"], cwd=repo_root, capture_output=True, text=True, check=True).stdout
    assert args.split()[:4] == ["-S", "fetch.source_set=full-oxe", "-S", "data.mixture=full-oxe"]
    bad = subprocess.run([*run, "nope"], cwd=repo_root, capture_output=True, text=True)
    assert bad.returncode == 2 and "profiles.nope: no such profile" in bad.stderr


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        ({"model": {"preset": "tinyy"}}, "model.preset: unknown model preset 'tinyy'"),
        ({"model": {"preset": "tiny", "vlm": {"num_kv_heads": 3}}}, "model.vlm.num_kv_heads: num_kv_heads (3) must"),
        ({"data": {"mixture": "nope"}}, "data.mixture: mixture 'nope' is not one of the mixtures"),
        ({"shards": {"rows_per_shard": 100, "rows_per_group": 30}}, "shards.rows_per_group: rows_per_group (30) must"),
        ({"serve": {"safety": {"workspace_min": None}}}, "serve.safety.workspace_max: set both workspace_min and"),
        ({"pretrain": {"global_batch_size": 10, "micro_batch_size": 4}}, "pretrain.micro_batch_size: micro_batch"),
        (
            {"pretrain": {"global_batch_size": 32, "micro_batch_size": 32, "ray": {"num_workers": 2}}},
            "pretrain.global_batch_size: global_batch_size (32) must be a multiple of micro_batch_size (32) x ray.num",
        ),
        ({"sweep": {"grid": "nope"}}, "sweep.grid: grid 'nope' is not one of the grids"),
        ({"language_action": {"window_steps": 4}}, "language_action.window_seconds: set exactly one of"),
        (
            {"language_action": {"convention": "reference"}, "pretrain": {"model_overrides": {"vla0": {}}}},
            "pretrain.model_overrides.vla0: language_action.convention reference trains VLA-0 with "
            "{'action_horizon': 10",
        ),
    ],
)
def test_cross_field_errors_name_the_field_not_only_the_section(raw, message):
    with pytest.raises(config.ConfigError) as info:
        config.validate_params(raw)
    assert message in str(info.value) and "value error" not in str(info.value)


def test_plain_config_check_validates_every_profile(tmp_path, repo_root):
    from click.testing import CliRunner

    from lap.cli import main

    raw = yaml.safe_load((repo_root / "params.yaml").read_text())
    assert CliRunner().invoke(main, ["config", "check", "--quiet", str(repo_root / "params.yaml")]).exit_code == 0
    raw["profiles"]["full-oxe"]["set"]["pretrain.num_stpes"] = 5  # a typo inside one profile's set:
    raw["profiles"]["scaling"]["set"]["model.preset"] = "lap-gemma3-5b"
    bad = tmp_path / "params.yaml"
    bad.write_text(yaml.safe_dump(raw))
    result = CliRunner().invoke(main, ["config", "check", "--quiet", str(bad)])
    assert result.exit_code == 2, result.output
    assert "profiles.full-oxe: " in result.output and "pretrain.num_stpes: unknown key" in result.output
    assert (
        "profiles.scaling: " in result.output and "model.preset: unknown model preset 'lap-gemma3-5b'" in result.output
    )


def test_reference_convention_takes_the_reference_vla0():
    from lap.methods.vla0 import Vla0Digits

    assert config.REFERENCE_VLA0_MAX_TOKEN_LEN == Vla0Digits.REFERENCE_MAX_TOKEN_LEN
    vla0 = {"action_horizon": 10, "max_token_len": 390, "language_loss_weight": 0.6}
    raw = {"language_action": {"convention": "reference"}, "pretrain": {"model_overrides": {"vla0": vla0}}}
    assert config.validate_params(raw).pretrain.model_overrides["vla0"]["max_token_len"] == 390
    without = {"language_action": {"convention": "reference"}, "pretrain": {"methods": ["lap", "pi0"]}}
    assert config.validate_params(without).language_action.convention == "reference"  # no VLA-0 trained
    implicit = config.validate_params({"language_action": {"convention": "reference"}})  # no overrides given
    assert implicit.pretrain.model_overrides["vla0"] == vla0
    assert config.validate_params({}).pretrain.model_overrides["vla0"]["max_token_len"] == 256  # exact: the CPU's
