"""dvc.yaml names every module a stage runs: a change to imported code reruns the stage (tests/helpers/deps.py)."""

from __future__ import annotations

import shutil

from tests.helpers import deps


def test_every_stage_depends_on_its_whole_import_closure(repo_root):
    missing = deps.missing_deps(repo_root / "dvc.yaml")
    assert not missing, "\n".join(map(str, missing)) + "\n(fix: python -m tests.helpers.deps --write)"


def test_no_code_dep_is_a_module_the_stage_never_imports(repo_root):
    assert deps.uncalled_deps(repo_root / "dvc.yaml") == []


def test_a_dropped_dep_fails_and_names_the_module(repo_root, tmp_path):
    dvc_yaml = tmp_path / "dvc.yaml"
    text = (repo_root / "dvc.yaml").read_text()
    stats = text.index("\n  stats:")
    dropped = text.index("      - lap/hashing.py\n", stats)
    dvc_yaml.write_text(text[:dropped] + text[dropped + len("      - lap/hashing.py\n") :])
    missing = deps.missing_deps(dvc_yaml)
    assert [(m.stage, m.module, m.path) for m in missing] == [("stats", "lap.hashing", "lap/hashing.py")]
    assert "dvc.yaml stage 'stats' runs lap.hashing (lap/hashing.py) but no dep covers it" in str(missing[0])


def test_a_folder_dep_covers_the_modules_inside_it(repo_root, tmp_path):
    dvc_yaml = tmp_path / "dvc.yaml"
    shutil.copy(repo_root / "dvc.yaml", dvc_yaml)
    text = dvc_yaml.read_text()
    start = text.index("\n  sim:")
    end = text.index("\n  pretrain:")
    sim = text[start:end]
    files = [line for line in sim.splitlines(keepends=True) if line.strip().startswith("- lap/data/")]
    assert files, "the sim stage writes its datasets with lap/data"
    for line in files[1:]:
        sim = sim.replace(line, "")
    sim = sim.replace(files[0], "      - lap/data\n")
    dvc_yaml.write_text(text[:start] + sim + text[end:])
    assert [m for m in deps.missing_deps(dvc_yaml) if m.stage == "sim"] == []


def test_the_closure_holds_imports_inside_functions_packages_and_lazy_names():
    evaluate = deps.closure("pipelines.evaluate")
    assert "lap.serve.policy" in evaluate  # imported inside pipelines/evaluate.py's _load
    assert {"lap", "lap.eval", "pipelines"} <= evaluate  # the packages' __init__.py run first
    untrained = deps.closure("lap.serve.untrained")  # `from lap.model import build_model`: lap/model/__init__'s _LAZY
    assert {"lap.model.vla", "lap.model.tokenizer"} <= untrained
    assert "lap.model.vla" not in deps.closure("pipelines.sim")  # the sim stage never builds a model


def test_a_model_edit_does_not_rerun_the_simulator(repo_root):
    sim_deps = deps.suggested_deps("pipelines.sim")
    assert not any(dep in ("lap/model", "lap") or dep.startswith("lap/model/vla") for dep in sim_deps)
    assert "lap/data/writers/lerobot.py" in sim_deps  # the simulator writes its datasets with lap/data/writers
