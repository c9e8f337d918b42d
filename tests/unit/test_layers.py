"""The layering of docs/architecture.md, kept by import-linter's contracts in pyproject.toml (`make lint`)."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def _lint(repo_root: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(LINT_IMPORTS), "--no-cache", *args], cwd=repo_root, capture_output=True, text=True, timeout=300
    )


def test_every_import_contract_holds(repo_root):
    contracts = tomllib.loads((repo_root / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]
    assert len(contracts) >= 5
    run = _lint(repo_root)
    assert run.returncode == 0, run.stdout + run.stderr
    assert f"Contracts: {len(contracts)} kept, 0 broken." in run.stdout


def test_a_broken_contract_fails_and_names_the_import(repo_root, tmp_path):
    # lap.model builds on lap.sections: a contract that forbids it must fail, naming the import.
    config = tmp_path / "broken.toml"
    config.write_text(
        '[tool.importlinter]\nroot_packages = ["lap"]\n\n[[tool.importlinter.contracts]]\n'
        'name = "the model imports no configuration base"\ntype = "forbidden"\n'
        'source_modules = ["lap.model"]\nforbidden_modules = ["lap.sections"]\n'
    )
    run = _lint(repo_root, str(config))
    assert run.returncode == 1, run.stdout + run.stderr
    assert "the model imports no configuration base BROKEN" in run.stdout
    assert "lap.model.config -> lap.sections" in run.stdout
