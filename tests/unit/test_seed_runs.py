"""Training seeds as named runs (pretrain.seed_runs, <method>-seed<N>): what they change, what the config
refuses."""

from __future__ import annotations

import pytest

from lap.config import ConfigError, apply_profile, load_params, parse_seed_run, seed_run_name
from pipelines.pretrain import seed_run


def test_a_seed_run_changes_the_initial_weights_data_order_and_augmentation_seeds_only(repo_root):
    params = load_params(repo_root / "params.yaml")
    same, method, extra = seed_run(params, "pi05_fast")
    assert (same, method, extra) == (params, "pi05_fast", None)
    moved, method, extra = seed_run(params, "lap-seed2")
    assert method == "lap" and extra == {"run": "lap-seed2", "training_seed": 2}
    assert (moved.pretrain.seed, moved.loader.seed) == (params.pretrain.seed + 2, params.loader.seed + 2)
    assert moved.pretrain.model_copy(update={"seed": params.pretrain.seed}) == params.pretrain
    assert moved.model == params.model and moved.data == params.data


def test_run_names_round_trip_and_bad_ones_are_named():
    assert [parse_seed_run(n) for n in ("lap", "lap-seed1", "lap_cotrain-seed12")] == [
        ("lap", 0), ("lap", 1), ("lap_cotrain", 12)
    ]  # fmt: skip
    assert seed_run_name("pi05_fast", 3) == "pi05_fast-seed3" and seed_run_name("lap", 0) == "lap"
    with pytest.raises(ValueError, match=r"'lap-seedx' is not a method name or <method>-seed<N>"):
        parse_seed_run("lap-seedx")


@pytest.mark.parametrize(
    ("pretrain", "evaluate", "error"),
    [
        (["lap-seed0"], [], r"pretrain_seeds.runs: 'lap-seed0': expected <method>-seed<N> with N >= 1"),
        (["lap_cotrain-seed1"], [], r"pretrain_seeds.runs: 'lap_cotrain-seed1': its method is not one of pretrain"),
        (["lap-seed1", "lap-seed1"], [], r"pretrain_seeds.runs: expected distinct runs"),
        (["lap-seed1"], ["lap-seed2"], r"evaluate.seed_runs: 'lap-seed2' must be a run of pretrain_seeds.runs"),
    ],
)
def test_the_config_refuses_seed_runs_that_are_not_trained(repo_root, tmp_path, pretrain, evaluate, error):
    text = (repo_root / "params.yaml").read_text()
    text = text.replace("  runs: []                      # section of its own", f"  runs: {pretrain}  #", 1)
    text = text.replace("  seed_runs: []                 # more training seeds (runs", f"  seed_runs: {evaluate}  #", 1)
    (tmp_path / "params.yaml").write_text(text)
    with pytest.raises(ConfigError, match=error):
        load_params(tmp_path / "params.yaml")


def test_the_seeds_profile_trains_and_evaluates_three_seeds_of_lap_and_pi05_fast(repo_root):
    params = apply_profile(load_params(repo_root / "params.yaml"), "seeds")
    for method in ("lap", "pi05_fast"):
        runs = [n for n in params.evaluate.seed_runs if parse_seed_run(n)[0] == method]
        assert len(runs) + 1 >= 3  # the method's own run is seed 0
    assert params.evaluate.role == "test"


def test_adding_a_training_seed_retrains_no_other_run(repo_root, tmp_path):
    """A real DVC on the repository's dvc.yaml: with pretrain@lap recorded as done, a run added to
    pretrain_seeds.runs leaves it up to date (the runs are a section of their own) and is itself to be run."""
    import json
    import shutil
    import subprocess
    import sys

    import yaml

    def dvc(*args: str) -> str:
        done = subprocess.run(
            [sys.executable, "-m", "dvc", *args], cwd=repo, capture_output=True, text=True, timeout=300
        )
        assert done.returncode == 0, f"dvc {' '.join(args)}\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}"
        return done.stdout

    repo = tmp_path / "repo"
    for name in ("lap", "pipelines"):
        shutil.copytree(repo_root / name, repo / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("dvc.yaml", "params.yaml"):
        shutil.copy(repo_root / name, repo / name)
    for out in (
        "outputs/shards/manifest.json",
        "outputs/pretrain/lap-tiny.json",
        "outputs/pretrain/metrics/lap-tiny.json",
    ):
        (repo / out).parent.mkdir(parents=True, exist_ok=True)
        (repo / out).write_text("{}\n")
    subprocess.run(["git", "init", "-q"], cwd=repo, check=True)
    dvc("init", "-q")
    dvc("commit", "-f", "-q", "pretrain@lap")
    assert json.loads(dvc("status", "--json", "pretrain@lap")) == {}
    params = yaml.safe_load((repo / "params.yaml").read_text())
    params["pretrain_seeds"]["runs"] = ["lap-seed1"]
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    assert json.loads(dvc("status", "--json", "pretrain@lap")) == {}
    assert "pretrain_seeds@lap-seed1" in json.loads(dvc("status", "--json"))
