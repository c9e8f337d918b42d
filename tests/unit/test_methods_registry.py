"""The method registry: lookups name the known methods, and no code outside lap/methods tests a method's name."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import pytest

from lap.methods import lap, pi0, registry
from lap.model.config import ModelConfig

ROOT = Path(__file__).resolve().parents[2]
ALLOWED = {("lap/__init__.py", "PROJECT_NAME")}
"""(file, assigned name) where a method's name may stand as the project's name."""


def _assigned(tree: ast.AST) -> dict[int, str]:
    """id of each string constant assigned to a plain name -> that name."""
    out = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and isinstance(node.value, ast.Constant):
            for target in node.targets:
                if isinstance(target, ast.Name):
                    out[id(node.value)] = target.id
    return out


def method_literals(root: Path = ROOT) -> list[str]:
    """file:line of each string literal equal to a registered method's name, outside lap/methods."""
    names, found = set(registry.names()), []
    for path in sorted([*(root / "lap").rglob("*.py"), *(root / "pipelines").rglob("*.py")]):
        rel = path.relative_to(root).as_posix()
        if rel.startswith("lap/methods/"):
            continue
        tree = ast.parse(path.read_text(), filename=rel)
        assigned = _assigned(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value in names:
                if (rel, assigned.get(id(node))) not in ALLOWED:
                    found.append(f"{rel}:{node.lineno}: {node.value!r}")
    return found


def test_no_method_name_is_tested_outside_lap_methods():
    found = method_literals()
    assert not found, "method names outside lap/methods (ask lap.methods.registry instead):\n" + "\n".join(found)


def test_the_ast_walk_finds_a_planted_literal(tmp_path):
    (tmp_path / "lap" / "serve").mkdir(parents=True)
    (tmp_path / "pipelines").mkdir()
    (tmp_path / "lap" / "methods").mkdir()
    (tmp_path / "lap" / "serve" / "x.py").write_text('a = 1\nif variant == "pi0":\n    pass\n')
    (tmp_path / "lap" / "methods" / "ok.py").write_text('NAME = "pi0"\n')
    (tmp_path / "lap" / "__init__.py").write_text('PROJECT_NAME = "lap"\nOTHER = "lap"\n')
    assert method_literals(tmp_path) == ["lap/__init__.py:2: 'lap'", "lap/serve/x.py:2: 'pi0'"]


def test_lookups_name_the_known_methods():
    assert registry.names() == ("lap", "pi05_fast", "pi0", "vla0", "lap_cotrain")
    with pytest.raises(ValueError, match="method: expected one of lap, pi05_fast, pi0, vla0, lap_cotrain, got 'rt2'"):
        registry.get("rt2")
    with pytest.raises(ValueError, match="method: expected one of .* got 'rt2'"):
        ModelConfig.model_validate({"preset": "tiny", "variant": "rt2"})
    with pytest.raises(ValueError, match="already registered"):
        registry.register(lap.METHOD)
    with pytest.raises(ValueError, match="built in"):
        registry.unregister("pi0")


def test_the_model_reads_its_facts_from_the_method():
    facts = {}
    for name in registry.names():
        cfg = ModelConfig.model_validate({"preset": "tiny", "variant": name})
        facts[name] = (cfg.has_expert, cfg.has_ce, cfg.insulate, cfg.method.find_unused_parameters)
    assert facts == {
        "lap": (True, True, True, False),
        "pi05_fast": (True, True, True, False),
        "pi0": (True, False, False, True),
        "vla0": (False, True, False, False),
        "lap_cotrain": (True, True, True, False),
    }


def test_answer_tokens_go_with_a_cross_entropy():
    with pytest.raises(ValueError, match="'toy_ce': answer_tokens 0 with vlm_target 'text'"):
        dataclasses.replace(lap.METHOD, name="toy_ce", answer_tokens=0)
    with pytest.raises(ValueError, match="'toy_none': answer_tokens 8 with vlm_target 'none'"):
        dataclasses.replace(pi0.METHOD, name="toy_none", answer_tokens=8)


def test_a_registered_method_is_a_valid_variant():
    toy = registry.register(dataclasses.replace(pi0.METHOD, name="toy_flow", summary="a test's flow-only method"))
    try:
        cfg = ModelConfig.model_validate({"preset": "tiny", "variant": "toy_flow"})
        assert cfg.method is toy and not cfg.has_ce and cfg.has_expert
    finally:
        registry.unregister("toy_flow")
    assert "toy_flow" not in registry.names()
