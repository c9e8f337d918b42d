"""A YAML syntax error in params.yaml, a profile value or a --set value is one error naming the file (or the
override), the line and column and the problem, never a parser traceback; an unknown finetune.mixture names its
key path and the mixtures that exist."""

from __future__ import annotations

import re

import pytest
from click.testing import CliRunner

from lap import config
from lap.cli import main
from pipelines import stats

PROBLEM = r"not valid YAML: expected ',' or '\]', but got"


def _check(args: list[str]) -> tuple[int, str]:
    result = CliRunner().invoke(main, ["config", "check", "--quiet", *args])
    return result.exit_code, result.output


def test_a_syntax_error_in_params_yaml_names_the_file_line_and_column(repo_root, tmp_path):
    text = (repo_root / "params.yaml").read_text()
    lines = text.splitlines()
    row = next(i for i, line in enumerate(lines) if line.startswith("  mixture: sim "))
    lines[row] = "  mixture: [sim"
    bad = tmp_path / "params.yaml"
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(config.ConfigError) as caught:
        config.load_params(bad)
    message = str(caught.value)
    assert re.match(rf"{bad}: line {row + 2}, column \d+: {PROBLEM}", message)  # where the parser gave up
    assert f"while parsing a flow sequence at line {row + 1}, column 12" in message and "\n" not in message
    code, output = _check([str(bad)])
    assert code == 2 and output.strip() == message and "Traceback" not in output


def test_a_set_value_that_is_not_yaml_names_the_override(repo_root):
    params = config.load_params(repo_root / "params.yaml")
    with pytest.raises(
        config.ConfigError, match=rf"^override 'data.mixture=\[1': value '\[1': line 1, column 3: {PROBLEM}"
    ):
        config.apply_overrides(params, ["data.mixture=[1"])
    code, output = _check([str(repo_root / "params.yaml"), "--set", "data.mixture=[1"])
    assert code == 2 and "override 'data.mixture=[1'" in output and "Traceback" not in output


def test_a_stage_with_a_bad_set_value_exits_with_the_error(repo_root, caplog):
    assert stats.main(["--params", str(repo_root / "params.yaml"), "--set", "stats.num_cpus=[1"]) == 2
    assert "override 'stats.num_cpus=[1': value '[1': line 1, column 3: not valid YAML" in caplog.text


def test_a_profile_value_that_is_not_yaml_names_the_profile(repo_root):
    raw = config.load_params(repo_root / "params.yaml").model_dump(mode="json")
    raw["profiles"] = {"broken": {"set": {"data.mixture": "[x"}}}
    params = config.validate_params(raw)
    with pytest.raises(config.ConfigError, match=r"^profiles.broken: override 'data.mixture=\[x': value '\[x': line 1"):
        config.apply_profile(params, "broken")
    with pytest.raises(config.ConfigError, match=r"profiles.broken: override 'data.mixture=\[x'"):
        config.check_profiles(params)


def test_an_unknown_finetune_mixture_names_the_key_path_and_the_mixtures(repo_root):
    params = config.load_params(repo_root / "params.yaml")
    with pytest.raises(config.ConfigError) as caught:
        config.apply_overrides(params, ["finetune.mixture=nosuch"])
    known = ", ".join(sorted(params.data.mixtures))
    assert (
        str(caught.value).splitlines()[1] == f"finetune.mixture: 'nosuch' is not one of data.mixtures (known: {known})"
    )
