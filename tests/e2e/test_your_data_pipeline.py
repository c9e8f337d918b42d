"""Acceptance of docs/your-data.md, with the commands a user types: a LeRobot dataset with a flat joint-only
observation.state and a URDF goes through `lap inspect --suggest`, an entry pasted into params.yaml, and a short
fine-tune both ways the guide describes, in a temporary copy of the repository: a real `dvc exp run -S
finetune.mixture=...` of the finetune stage (which builds the mixture's own stats and shards), and a real `dvc exp
run -S data.mixture=...` that puts the dataset into the pre-training mixture as a held-out embodiment (the stats
and shards stages rebuild, pre-training runs without it, fine-tuning reads its eval split)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from lap.data.writers.synthetic import write_sim_like_dataset
from tests.helpers.layouts import write_arm6_dataset
from tests.helpers.shards import cached_build

pytestmark = [pytest.mark.slow, pytest.mark.sim]
pytest.importorskip("mujoco")

SMALL_TRAIN = {
    "executor": "local", "num_steps": 3, "log_every": 1, "val_every": None, "checkpoint_every": 3,
    "micro_batch_size": 4, "global_batch_size": 8, "num_threads": 1,
    "optim": {"lr": 1.0e-3, "warmup_steps": 1}, "ema": {"start_step": 2},
}  # fmt: skip


def _run(args: list[str], cwd: Path, env: dict[str, str]) -> str:
    done = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, f"{' '.join(args)}\n{done.stdout[-4000:]}\n{done.stderr[-4000:]}"
    return done.stdout


def test_joint_only_lerobot_dataset_to_a_finetuned_checkpoint(repo_root, tmp_path, tmp_path_factory):
    repo = tmp_path / "repo"
    repo.mkdir()
    for name in ("lap", "pipelines"):
        shutil.copytree(repo_root / name, repo / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("dvc.yaml", "params.yaml", "pyproject.toml"):
        shutil.copy(repo_root / name, repo / name)
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}", "PYTHONPATH": str(repo)}
    # The user's dataset (as fetched from the hub) and the arm's URDF, under data/raw.
    write_arm6_dataset(repo / "data" / "raw" / "arm6")
    # Robot data to pre-train on beside it (the paper's setting: the new embodiment is held out of pre-training).
    simlike = repo / "data" / "raw" / "simlike" / "panda__lift"
    write_sim_like_dataset(simlike, embodiment="panda", num_episodes=6, seed=1)
    # 1. lap inspect --suggest proposes the entry; it is pasted into params.yaml with a mixture that reads it.
    suggestion = _run(
        [sys.executable, "-m", "lap.cli", "inspect", "data/raw/arm6", "--suggest", "--model", "data/raw/arm6.urdf",
         "--name", "arm6_demo"], repo, env,
    )  # fmt: skip
    assert "kinematics:" in suggestion and "unit: deg" in suggestion
    params = yaml.safe_load((repo / "params.yaml").read_text())
    params["data"]["entries"] = yaml.safe_load(suggestion)
    params["data"]["mixtures"]["arm6_demo"] = [{"name": "arm6_demo", "path": "data/raw/arm6", "entry": "arm6_demo"}]
    params["data"]["mixtures"]["with_arm6"] = [
        {"name": "simlike", "path": "data/raw/simlike", "entry": "sim"},
        {"name": "arm6_demo", "path": "data/raw/arm6", "entry": "arm6_demo", "weight": 0.0},  # held out: no training
    ]
    local = {"executor": "local", "progress": False}
    params["stats"].update(local)
    params["shards"].update(local, fast_fit_rows=500)
    params["tracking"]["enabled"] = False
    params["pretrain"].update(SMALL_TRAIN, shards_dir="outputs/shards", methods=["lap"])
    params["finetune"].update(SMALL_TRAIN, target_embodiment="arm6_follower", num_episodes=[4], methods=["lap"])
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    _run([sys.executable, "-m", "lap.cli", "config", "check", "params.yaml"], repo, env)
    # The language-actions of the new entry read sensibly before any training.
    report = _run(
        [sys.executable, "-m", "lap.cli", "inspect", "data/raw/arm6", "--entry", "arm6_demo", "--params", "params.yaml",
         "--actions", "2"], repo, env,
    )  # fmt: skip
    assert "end-effector pose from forward kinematics of data/raw/arm6.urdf" in report and "end_effector t=0" in report
    # 2. The pipeline up to a pre-trained checkpoint, as a clone has it after `dvc repro pretrain@lap`: here the
    # fixture's stats and shards (the embedded default's, smaller), the pretrain stage run for a few steps, and
    # the upstream stages committed to dvc.lock without rerunning the simulator.
    _, out, _ = cached_build(tmp_path_factory)
    for name in ("stats", "shards"):
        shutil.copytree(out / name, repo / "outputs" / name)
    (repo / "data" / "sim").mkdir(parents=True)
    (repo / "data" / "sim" / "README").write_text("the simulator's datasets (not recorded in this test)\n")
    _run([sys.executable, "-m", "pipelines.fetch", "--params", "params.yaml"], repo, env)
    _run([sys.executable, "-m", "pipelines.pretrain", "--params", "params.yaml", "--method", "lap"], repo, env)
    (repo / ".gitignore").write_text("/data/raw/\n/outputs/ray_results/\n__pycache__/\n")
    for args in (["git", "init", "-q"], ["git", "config", "user.email", "t@example.com"],
                 ["git", "config", "user.name", "t"], [sys.executable, "-m", "dvc", "init", "-q"],
                 [sys.executable, "-m", "dvc", "commit", "-f", "-q", "fetch", "sim", "stats", "shards", "pretrain@lap"],
                 ["git", "add", "-A"],
                 ["git", "commit", "-qm", "copy"]):  # fmt: skip
        _run(args, repo, env)
    # 3. dvc exp run of the finetune stage with the mixture set on the command line.
    _run([sys.executable, "-m", "dvc", "exp", "run", "-s", "finetune@lap-4", "-S", "finetune.mixture=arm6_demo"],
         repo, env)  # fmt: skip
    manifest = json.loads((repo / "outputs" / "finetune" / "lap-tiny-arm6_follower-4.json").read_text())
    assert manifest["step"] == 3 and manifest["mixture"] == "arm6_demo" and len(manifest["train_episodes"]) == 4
    assert Path(manifest["checkpoint"]).is_dir()
    stats = json.loads((repo / "outputs/finetune/data/arm6_demo/stats/manifest.json").read_text())
    assert stats["global"]["sources"] == ["arm6_demo"]  # its own statistics
    shown = json.loads(_run([sys.executable, "-m", "dvc", "exp", "show", "--json"], repo, env))
    experiments = [rev for head in shown for exp in head.get("experiments") or [] for rev in exp["revs"]]
    assert [e["data"]["params"]["params.yaml"]["data"]["finetune"]["mixture"] for e in experiments] == ["arm6_demo"]
    # 4. The dataset in the pre-training mixture, held out: `dvc exp run -S data.mixture=...` reruns stats, shards
    # and pretrain@lap (DVC sees the changed params), then fine-tunes on the shards' eval/arm6_follower split.
    _run([sys.executable, "-m", "dvc", "exp", "run", "finetune@lap-4", "-S", "data.mixture=with_arm6",
          "-S", "data.held_out_embodiments=[arm6_follower]", "-S", "finetune.mixture=null"], repo, env)  # fmt: skip
    stats = json.loads((repo / "outputs/stats/manifest.json").read_text())
    assert stats["global"]["sources"] == ["simlike"] and "arm6_demo" in stats["sources"]  # held out of the global
    shards = json.loads((repo / "outputs/shards/manifest.json").read_text())
    rows = shards["sources"]["arm6_demo"]["rows"]
    assert rows.get("eval/arm6_follower", 0) > 0 and rows.get("train", 0) == 0, rows  # held out of pre-training
    assert shards["sources"]["simlike"]["rows"]["train"] > 0
    pretrained = json.loads((repo / "outputs/pretrain/lap-tiny.json").read_text())
    assert pretrained["step"] == 3
    manifest = json.loads((repo / "outputs" / "finetune" / "lap-tiny-arm6_follower-4.json").read_text())
    assert manifest["step"] == 3 and manifest["mixture"] is None and len(manifest["train_episodes"]) == 4
    assert manifest["pretrained_checkpoint"] == pretrained["checkpoint"]
