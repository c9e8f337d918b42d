"""Which code each DVC stage runs, and whether dvc.yaml names it: the import closure of `pipelines/<stage>.py`.

grimp (import-linter's graph) reads every import statement of lap/ and pipelines/, those inside functions
included, and leaves out imports under `if TYPE_CHECKING:` (they never run). Python also runs the `__init__.py`
of every package above an imported module: they are added. A package's lazy names (a module-level `_LAZY`
table read by its `__getattr__`, as lap/model/__init__.py has) import their modules on first use: a module that
imports the package itself (`from lap.model import build_model`) gets them all. A data
file a module reads (lap/data/entries.yaml) is code too, and `DATA_FILES` ties it to its reader.

    python -m tests.helpers.deps          # the missing deps of every stage, or "every stage covered"
    python -m tests.helpers.deps --write  # rewrite the code deps (lap/..., pipelines/...) of every stage

--write names a folder where the stage imports most of it (FOLDER_SHARE of its files) and the files otherwise,
so that an edit to code a stage does not run (a model file, for the 8-minute sim stage) does not rerun it.
"""

from __future__ import annotations

import importlib
import re
import sys
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("lap", "pipelines")
STAGE_MODULE = re.compile(r"python -m (pipelines\.\w+)")

FOLDER_SHARE = 0.7
CODE_FILES = (".py", ".yaml")

DATA_FILES = {"lap.data.table": ("lap/data/entries.yaml",)}
"""Files a module reads at run time, beside its source (relative to the repository)."""


@dataclass(frozen=True)
class Missing:
    stage: str
    module: str
    path: str

    def __str__(self) -> str:
        return f"dvc.yaml stage {self.stage!r} runs {self.module} ({self.path}) but no dep covers it"


@cache
def _graph():
    import grimp

    return grimp.build_graph(*PACKAGES, exclude_type_checking_imports=True)


def _lazy_targets(package: str) -> set[str]:
    table = getattr(importlib.import_module(package), "_LAZY", None)
    return set(table.values()) if isinstance(table, dict) else set()


def _with_parents(modules: set[str]) -> set[str]:
    out = set(modules)
    for name in modules:
        parts = name.split(".")
        out |= {".".join(parts[:i]) for i in range(1, len(parts))}
    return out


def closure(module: str) -> set[str]:
    """Every module of lap/ and pipelines/ that running `python -m module` can import."""
    graph = _graph()
    done: set[str] = set()
    todo = {module}
    while todo:
        found = graph.find_upstream_modules(todo.pop()) | {module}
        for name in found - done:
            imported = graph.find_modules_directly_imported_by(name)
            todo |= {lazy for pkg in imported if _is_package(pkg) for lazy in _lazy_targets(pkg)}
        done |= _with_parents(found)
        todo -= done
    return done


def _is_package(module: str) -> bool:
    return (ROOT / module.replace(".", "/") / "__init__.py").is_file()


def module_files(module: str) -> list[str]:
    """The repository files a module stands for: its source, and the data files it reads."""
    base = module.replace(".", "/")
    source = f"{base}/__init__.py" if _is_package(module) else f"{base}.py"
    return [source, *DATA_FILES.get(module, ())]


def stage_modules(dvc_yaml: Path) -> dict[str, str]:
    """Stage name -> the pipelines module its command runs."""
    stages = yaml.safe_load(dvc_yaml.read_text())["stages"]
    out = {}
    for name, stage in stages.items():
        match = STAGE_MODULE.search(stage["cmd"])
        if match is None:
            raise ValueError(f"{dvc_yaml}: stage {name!r}: cmd {stage['cmd']!r} runs no `python -m pipelines.<stage>`")
        out[name] = match.group(1)
    return out


def _covered(path: str, deps: list[str]) -> bool:
    return any(path == dep or path.startswith(dep.rstrip("/") + "/") for dep in deps)


def missing_deps(dvc_yaml: Path) -> list[Missing]:
    """Every (stage, module) whose file no dep of that stage names, itself or by a folder above it."""
    stages = yaml.safe_load(dvc_yaml.read_text())["stages"]
    out = []
    for name, module in stage_modules(dvc_yaml).items():
        deps = [d for d in stages[name].get("deps", []) if isinstance(d, str)]
        for mod in sorted(closure(module)):
            out += [Missing(name, mod, f) for f in module_files(mod) if not _covered(f, deps)]
    return out


def uncalled_deps(dvc_yaml: Path) -> list[str]:
    """Code deps (under lap/ or pipelines/) that no module of the stage's closure lives in: a file dep that is
    not imported reruns the stage for nothing."""
    stages = yaml.safe_load(dvc_yaml.read_text())["stages"]
    out = []
    for name, module in stage_modules(dvc_yaml).items():
        files = [f for mod in closure(module) for f in module_files(mod)]
        for dep in stages[name].get("deps", []):
            if dep.split("/")[0] in PACKAGES and not any(_covered(f, [dep]) for f in files):
                out.append(f"dvc.yaml stage {name!r}: dep {dep} holds no module the stage imports")
    return out


def _code_files(folder: str) -> set[str]:
    return {
        str(p.relative_to(ROOT))
        for p in (ROOT / folder).rglob("*")
        if p.is_file() and p.suffix in CODE_FILES and "__pycache__" not in p.parts
    }


def suggested_deps(module: str) -> list[str]:
    """The code deps that cover `module`'s closure: folders it mostly imports, files elsewhere."""
    files = {f for mod in closure(module) for f in module_files(mod)}
    out: list[str] = []

    def walk(folder: str, top: bool) -> None:
        inside = _code_files(folder)
        if not top and len(inside & files) >= FOLDER_SHARE * len(inside):
            out.append(folder)
            return
        for sub in sorted((ROOT / folder).iterdir()):
            rel = str(sub.relative_to(ROOT))
            if sub.is_dir() and sub.name != "__pycache__" and _code_files(rel) & files:
                walk(rel, top=False)
            elif rel in files:
                out.append(rel)

    for package in PACKAGES:
        walk(package, top=True)
    return out


def write_deps(dvc_yaml: Path) -> None:
    """Replace each stage's code deps in dvc.yaml by suggested_deps, keeping every other line (data deps,
    comments) where it is."""
    modules = stage_modules(dvc_yaml)
    lines, out, stage = dvc_yaml.read_text().splitlines(keepends=True), [], None
    in_deps = False
    for line in lines:
        stripped = line.split("#", 1)[0].strip()
        indent = len(line) - len(line.lstrip())
        if indent == 2 and stripped.endswith(":"):
            stage, in_deps = stripped[:-1] if stripped[:-1] in modules else None, False
        elif stage and stripped == "deps:":
            in_deps = True
            out.append(line)
            out += [f"{' ' * (indent + 2)}- {dep}\n" for dep in suggested_deps(modules[stage])]
            continue
        elif in_deps and not stripped.startswith("- "):
            in_deps = False
        if in_deps and stripped[2:].split("/")[0].split()[0] in PACKAGES:
            continue  # an old code dep: replaced above
        out.append(line)
    dvc_yaml.write_text("".join(out))


if __name__ == "__main__":
    if "--write" in sys.argv[1:]:
        write_deps(ROOT / "dvc.yaml")
    problems = [str(m) for m in missing_deps(ROOT / "dvc.yaml")] + uncalled_deps(ROOT / "dvc.yaml")
    print("\n".join(problems) or "every stage covered")
    sys.exit(1 if problems else 0)
