"""One source of defaults: params.yaml holds the models' defaults except the declared overrides, values that must
be equal are checked, and `lap config dump` renders the defaults as a params file that loads back unchanged."""

import copy
from pathlib import Path

import pytest
import yaml
from click.testing import CliRunner

from lap import config
from lap.cli import main
from lap.sim.embodiments import HELD_OUT_ARMS

PARAMS = Path(__file__).resolve().parents[2] / "params.yaml"


@pytest.fixture(scope="module")
def raw() -> dict:
    return yaml.safe_load(PARAMS.read_text())


def test_params_yaml_holds_the_defaults(raw):
    found = config.default_disagreements(raw)
    fix = "change the default, or declare the key in lap.config.DEFAULT_OVERRIDES with its reason"
    assert not found, f"params.yaml and the models' defaults disagree ({fix}):\n" + "\n".join(found)


def test_a_disagreement_names_the_key_and_both_values(raw):
    changed = copy.deepcopy(raw)
    changed["pretrain"]["num_steps"] = 1234
    changed["sim"]["held_out_embodiments"] = ["ur5e"]
    found = config.default_disagreements(changed)
    assert "pretrain.num_steps: params.yaml 1234, default 1500" in found
    assert "sim.held_out_embodiments: params.yaml ['ur5e'], default ['ur5e', 'kinova3']" in found
    assert len(found) == 2


def test_a_declared_override_may_differ(raw):
    changed = copy.deepcopy(raw)
    changed["retrain"]["gate"]["closed_loop"]["min_improvement"] = -0.1
    assert config.default_disagreements(changed) == []
    for key, reason in config.DEFAULT_OVERRIDES.items():
        assert reason, key
        section = key.split(".")[0]
        assert section in config.Params.model_fields, key


def test_a_key_the_default_lacks_is_a_disagreement(raw):
    changed = copy.deepcopy(raw)
    changed["data"]["mixtures"]["mine"] = [{"name": "m", "path": "data/m", "entry": "sim"}]
    found = config.default_disagreements(changed)
    assert len(found) == 1 and found[0].startswith("data.mixtures.mine: params.yaml [") and "no default" in found[0]


@pytest.mark.parametrize(("key", "other"), [(key, other) for key, other, _ in config.EQUAL_KEYS])
def test_a_broken_equality_names_both_keys_and_values(raw, key, other):
    changed = copy.deepcopy(raw)
    if key.startswith("retrain.evaluation.closed_loop."):
        changed["retrain"]["evaluation"]["closed_loop"] = copy.deepcopy(raw["evaluate"]["closed_loop"])
        changed["retrain"]["evaluation"]["closed_loop"]["trials"]["seed"] = 1000  # tuning seeds, as retrain's
    config.validate_params(changed)  # equal: valid
    node = changed
    *parents, leaf = key.split(".")
    for part in parents:
        node = node[part]
    value = node[leaf]
    node[leaf] = value // 2
    with pytest.raises(config.ConfigError) as err:
        config.validate_params(changed)
    assert f"{key} ({value // 2}) must equal {other} ({value})" in str(err.value)


def test_held_out_defaults_agree_everywhere(raw):
    params = config.Params()
    assert config.SimConfig().held_out_embodiments == HELD_OUT_ARMS
    assert config.ClosedLoopEvalConfig().unseen_embodiments == HELD_OUT_ARMS
    assert params.sim.held_out_embodiments == params.evaluate.closed_loop.unseen_embodiments == HELD_OUT_ARMS
    assert tuple(raw["sim"]["held_out_embodiments"]) == HELD_OUT_ARMS
    assert tuple(raw["evaluate"]["closed_loop"]["unseen_embodiments"]) == HELD_OUT_ARMS
    assert params.retrain.evaluation.resolved(params.evaluate).closed_loop.unseen_embodiments == HELD_OUT_ARMS


def test_dump_loads_back_to_the_defaults(tmp_path):
    text = config.dump_defaults()
    assert config.validate_params(yaml.safe_load(text)) == config.Params()
    sections = [line.split(":")[0] for line in text.splitlines() if line and line[0].isalpha()]
    assert sections == list(config.Params.model_fields)
    assert "  # Optimizer steps (paper: 40,000).\n  num_steps: 1500\n" in text  # documentation above each key
    out = CliRunner().invoke(main, ["config", "dump"])
    assert out.exit_code == 0 and out.output == text


def test_sections_follow_params_yaml(raw):
    assert list(raw) == list(config.Params.model_fields)
