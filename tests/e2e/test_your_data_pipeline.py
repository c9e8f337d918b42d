"""Acceptance of docs/your-data.md, with the commands a user types: after a completed (tiny) pipeline, a LeRobot
dataset with a flat joint-only observation.state and a URDF copied to data/raw/arm6 goes through every `$ ` command
of the guide, in its order and exactly as written (the test checks its list is the guide's): `lap inspect`,
`--suggest --write`, `lap config check`, `--entry ... --export`, `lap describe`, a `dvc exp run -s finetune@lap-4`
that reruns only the fine-tuning stage (stats, shards and pre-training stay up to date for DVC), then the
guide's second path: the dataset in a pre-training mixture as a held-out embodiment (stats, shards and pretrain
rerun, fine-tuning reads its eval split). Slow (minutes; `make test-all`)."""

from __future__ import annotations

import json
import os
import re
import shlex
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

GUIDE = Path(__file__).resolve().parents[2] / "docs" / "your-data.md"
COMMANDS = (
    "lap inspect data/raw/arm6",
    "lap inspect data/raw/arm6 --suggest --model data/raw/arm6.urdf --name arm6_demo --write",
    "lap config check params.yaml",
    "lap inspect data/raw/arm6 --entry arm6_demo --params params.yaml --actions 2 --export ep.npz",
    "lap describe ep.npz",
    "lap describe ep.npz --frame end_effector --window-steps 5",
    "dvc exp run -s finetune@lap-4 -S finetune.mixture=arm6_demo -S finetune.target_embodiment=arm6_follower",
    "dvc exp run finetune@lap-4 -S data.mixture=with_arm6 -S 'data.held_out_embodiments=[arm6_follower]' "
    "-S finetune.mixture=null -S finetune.target_embodiment=arm6_follower",
)
"""The guide's `$ ` lines, comments dropped, in order (test_the_commands_are_the_guides checks it)."""

SMALL_TRAIN = {
    "executor": "local", "num_steps": 3, "log_every": 1, "val_every": None, "checkpoint_every": 3,
    "micro_batch_size": 4, "global_batch_size": 8, "num_threads": 1,
    "optim": {"lr": 1.0e-3, "warmup_steps": 1}, "ema": {"start_step": 2},
}  # fmt: skip


def guide_commands(text: str) -> list[str]:
    """The `$ ` lines of the guide's code blocks, without their trailing comments."""
    blocks = re.findall(r"^```[a-z]*\n(.*?)^```", text, flags=re.MULTILINE | re.DOTALL)
    lines = [line[2:] for block in blocks for line in block.splitlines() if line.startswith("$ ")]
    return [shlex.join(shlex.split(line, comments=True)) for line in lines]


def test_the_commands_are_the_guides():
    assert guide_commands(GUIDE.read_text()) == [shlex.join(shlex.split(c)) for c in COMMANDS]


def _run(args: list[str], cwd: Path, env: dict[str, str]) -> str:
    done = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=1800)
    assert done.returncode == 0, f"{' '.join(args)}\n{done.stdout[-4000:]}\n{done.stderr[-4000:]}"
    return done.stdout + done.stderr


def _guide(command: str, cwd: Path, env: dict[str, str]) -> str:
    """One of the guide's commands as typed (`lap` and `dvc` from this interpreter's environment)."""
    args = shlex.split(command)
    tool = {"lap": [sys.executable, "-m", "lap.cli"], "dvc": [sys.executable, "-m", "dvc"]}[args[0]]
    return _run([*tool, *args[1:]], cwd, env)


def _stages_run(output: str) -> list[str]:
    return re.findall(r"Running stage '([^']+)'", output)


def _completed_pipeline(repo_root: Path, repo: Path, env: dict[str, str], tmp_path_factory) -> None:
    """A clone after `dvc repro` of the tiny pipeline: the fixture's stats and shards, 3 pre-training steps, the
    upstream stages committed to dvc.lock (the simulator's stand-in: a sim-like dataset in data/sim)."""
    for name in ("lap", "pipelines"):
        shutil.copytree(repo_root / name, repo / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("dvc.yaml", "params.yaml", "pyproject.toml"):
        shutil.copy(repo_root / name, repo / name)
    write_sim_like_dataset(repo / "data" / "sim" / "panda__lift", embodiment="panda", num_episodes=6, seed=1)
    _, out, _ = cached_build(tmp_path_factory)
    params = yaml.safe_load((repo / "params.yaml").read_text())
    # The text format the fixture's shards were written with (tests/helpers/shards.py: the defaults).
    params["language_action"] = json.loads((out / "shards" / "manifest.json").read_text())["params"]["language_action"]
    local = {"executor": "local", "progress": False}
    params["stats"].update(local)
    params["shards"].update(local, fast_fit_rows=500)
    params["tracking"]["enabled"] = False
    params["pretrain"].update(SMALL_TRAIN, shards_dir="outputs/shards")  # methods as they are: profiles name them
    params["finetune"].update(SMALL_TRAIN, num_episodes=[4], methods=["lap"])
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    for name in ("stats", "shards"):
        shutil.copytree(out / name, repo / "outputs" / name)
    for name in ("stats_metrics.json", "shards_metrics.json"):  # the stages' timings, beside their outputs
        shutil.copy(out / name, repo / "outputs" / name)
    (repo / "data" / "sim_metrics.json").write_text('{"seconds": 0.0}\n')  # the stand-in's: nothing recorded
    _run([sys.executable, "-m", "pipelines.fetch", "--params", "params.yaml"], repo, env)
    _run([sys.executable, "-m", "pipelines.pretrain", "--params", "params.yaml", "--method", "lap"], repo, env)
    (repo / ".gitignore").write_text("/data/raw/\n/outputs/ray_results/\n__pycache__/\n/ep.npz\n")
    for args in (["git", "init", "-q"], ["git", "config", "user.email", "t@example.com"],
                 ["git", "config", "user.name", "t"], [sys.executable, "-m", "dvc", "init", "-q"],
                 [sys.executable, "-m", "dvc", "commit", "-f", "-q", "fetch", "sim", "stats", "shards", "pretrain@lap"],
                 ["git", "add", "-A"],
                 ["git", "commit", "-qm", "a completed pipeline"]):  # fmt: skip
        _run(args, repo, env)


def test_the_guides_commands_rerun_only_the_finetuning_stage(repo_root, tmp_path, tmp_path_factory):
    repo = tmp_path / "repo"
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}", "PYTHONPATH": str(repo)}
    _completed_pipeline(repo_root, repo, env, tmp_path_factory)
    locked = (repo / "dvc.lock").read_text()
    # Step 1: the user's dataset and the arm's URDF, copied under data/raw.
    write_arm6_dataset(repo / "data" / "raw" / "arm6")
    inspect, suggest, check, entry, describe, windows, finetune, held_out = COMMANDS
    assert "6 episodes" in _guide(inspect, repo, env)
    written = _guide(suggest, repo, env)
    assert "unit: deg" in written and "wrote data.entries.arm6_demo and data.mixtures.arm6_demo" in written
    _guide(check, repo, env)
    report = _guide(entry, repo, env)
    assert "end-effector pose from forward kinematics of data/raw/arm6.urdf" in report and "end_effector t=0" in report
    assert "window 10 steps, frame base" in _guide(describe, repo, env)
    assert "frame end_effector" in _guide(windows, repo, env)
    # Step 6: only the fine-tuning stage runs, and the stages before it stay up to date for DVC.
    ran = _guide(finetune, repo, env)
    assert _stages_run(ran) == ["finetune@lap-4"], ran[-3000:]
    status = json.loads(_run([sys.executable, "-m", "dvc", "status", "--json", "stats", "shards", "pretrain@lap"],
                             repo, env))  # fmt: skip
    assert status == {}, status
    lock = yaml.safe_load((repo / "dvc.lock").read_text())["stages"]
    before = yaml.safe_load(locked)["stages"]
    assert all(lock[s] == before[s] for s in ("stats", "shards", "pretrain@lap")), "a stage before finetune changed"
    manifest = json.loads((repo / "outputs" / "finetune" / "lap-tiny-arm6_follower-4.json").read_text())
    assert manifest["step"] == 3 and manifest["mixture"] == "arm6_demo" and len(manifest["train_episodes"]) == 4
    assert Path(manifest["checkpoint"]).is_dir()
    stats = json.loads((repo / "outputs/finetune/data/arm6_demo/stats/manifest.json").read_text())
    assert stats["global"]["sources"] == ["arm6_demo"]  # its own statistics
    shown = json.loads(_run([sys.executable, "-m", "dvc", "exp", "show", "--json"], repo, env))
    experiments = [rev for head in shown for exp in head.get("experiments") or [] for rev in exp["revs"]]
    assert [e["data"]["params"]["params.yaml"]["data"]["finetune"]["mixture"] for e in experiments] == ["arm6_demo"]
    # The second path: the dataset in a pre-training mixture (the guide's YAML), held out of pre-training.
    mixture = re.search(r"```yaml\ndata:\n  mixtures:\n    with_arm6:\n(.*?)```", GUIDE.read_text(), re.DOTALL)
    params = yaml.safe_load((repo / "params.yaml").read_text())
    params["data"]["mixtures"]["with_arm6"] = yaml.safe_load(mixture.group(1))
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    ran = _stages_run(_guide(held_out, repo, env))
    assert {"stats", "shards", "pretrain@lap", "finetune@lap-4"} <= set(ran), ran
    stats = json.loads((repo / "outputs/stats/manifest.json").read_text())
    assert stats["global"]["sources"] == ["sim"] and "arm6_demo" in stats["sources"]  # held out of the global
    shards = json.loads((repo / "outputs/shards/manifest.json").read_text())
    rows = shards["sources"]["arm6_demo"]["rows"]
    assert rows.get("eval/arm6_follower", 0) > 0 and rows.get("train", 0) == 0, rows  # held out of pre-training
    assert shards["sources"]["sim"]["rows"]["train"] > 0
    pretrained = json.loads((repo / "outputs/pretrain/lap-tiny.json").read_text())
    assert pretrained["step"] == 3
    manifest = json.loads((repo / "outputs" / "finetune" / "lap-tiny-arm6_follower-4.json").read_text())
    assert manifest["step"] == 3 and manifest["mixture"] is None and len(manifest["train_episodes"]) == 4
    assert manifest["pretrained_checkpoint"] == pretrained["checkpoint"]
