"""The whole evaluation chain on generated data: shards -> pretrain (lap, pi05_fast, pi0) -> finetune (two sizes)
-> the evaluate stage -> `lap report` from MLflow alone (a real MLflow server) -> headless Chromium.

Slow (several CPU minutes): `pytest -m slow tests/e2e/test_report_pipeline.py`.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from lap.eval import browser
from lap.services import mlflow_server
from tests.helpers import shards as shard_fixtures

pytestmark = [pytest.mark.slow, pytest.mark.sim]

METHODS = ("lap", "pi05_fast", "pi0")


def _stage(repo: Path, *args: str) -> None:
    done = subprocess.run([sys.executable, "-m", *args], cwd=repo, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, f"{' '.join(args[:1])} failed:\n{done.stdout[-3000:]}\n{done.stderr[-6000:]}"


def _params(root: Path, url: str) -> Path:
    train = {"executor": "local", "shards_dir": str(root / "out" / "shards"), "num_steps": 4, "val_every": None,
             "checkpoint_every": 2, "num_threads": 1, "ray": {"storage_path": str(root / "ray")}}  # fmt: skip
    doc = {
        "tracking": {"uri": url, "experiment_prefix": "e2e", "log_system_metrics": False},
        "pretrain": {**train, "out_dir": str(root / "pretrain")},
        "pretrain_seeds": {"runs": ["lap-seed1"]},
        "finetune": {
            **train,
            "pretrained_dir": str(root / "pretrain"),
            "out_dir": str(root / "finetune"),
            "data_dir": str(root / "ftdata"),
        },  # fmt: skip
        "evaluate": {
            "shards_dir": str(root / "out" / "shards"),
            "pretrain_dir": str(root / "pretrain"),
            "finetune_dir": str(root / "finetune"),
            "out_dir": str(root / "evaluate"),
            "methods": list(METHODS),
            "seed_runs": ["lap-seed1"],  # a second training seed of lap, on the same trials
            "num_threads": 1,
            "device": "cpu",
            "progress": False,
            "finetune_trials": 1,
            "offline": {
                "max_samples_per_split": 24,
                "batch_size": 12,
                "flow_steps": 3,
                "decode_samples": 4,
                "tsne_samples": 12,
            },
            "closed_loop": {
                "seen_embodiments": ["panda"],
                "unseen_embodiments": ["ur5e"],
                "tasks": ["lift"],
                "trials": {"num_trials": 2, "time_limit_s": 0.8, "num_videos": 1},
            },
            "tsne": {"perplexity": 5.0, "max_iter": 250},
        },  # fmt: skip
        "report": {"evaluate_dir": str(root / "evaluate"), "out_dir": str(root / "report")},
    }
    path = root / "params.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_evaluate_then_report_from_mlflow_alone(tmp_path, repo_root) -> None:
    if browser.find_chromium() is None and os.environ.get("CI") != "true":
        pytest.skip(f"headless Chromium not installed; install it with: {browser.INSTALL_HINT}")
    sources, out = tmp_path / "sources", tmp_path / "out"
    shard_fixtures.write_sources(sources)
    shard_fixtures.build(sources, out)
    with mlflow_server.start_server(tmp_path / "mlflow", timeout_s=180) as server:
        params = _params(tmp_path, server.url)
        for method in (*METHODS, "lap-seed1"):
            _stage(repo_root, "pipelines.pretrain", "--params", str(params), "--method", method)
        seed1 = json.loads((tmp_path / "pretrain" / "lap-seed1-tiny.json").read_text())
        assert seed1["method"] == "lap" and seed1["training_seed"] == 1
        for n in (1, 2):
            _stage(repo_root, "pipelines.finetune", "--params", str(params), "--method", "lap", "--episodes", str(n),
                   "--embodiment", "ur5e")  # fmt: skip
        _stage(repo_root, "pipelines.evaluate", "--params", str(params))
        manifest = json.loads((tmp_path / "evaluate" / "manifest.json").read_text())
        metrics = json.loads((tmp_path / "evaluate" / "metrics.json").read_text())
        assert set(METHODS) <= set(metrics)
        shutil.rmtree(tmp_path / "evaluate")  # `lap report` needs nothing but MLflow
        _stage(repo_root, "lap.cli", "report", "--params", str(params), "--latest")
        from mlflow import MlflowClient

        client = MlflowClient(server.url)
        children = {m: client.get_run(manifest["children"][m]).data.metrics for m in METHODS}
    md = (tmp_path / "report" / "report.md").read_text()
    comparison = md.split("## Comparison of methods")[1].split("## ")[0]
    for method in METHODS:
        m = children[method]
        row = next(line for line in comparison.splitlines() if line.startswith(f"| {method} |"))
        for which in ("seen", "unseen"):  # closed-loop success with its intervals, as logged by the evaluate run
            k, n = int(m[f"closed_loop/{which}/successes"]), int(m[f"closed_loop/{which}/trials"])
            assert f"{k}/{n} ({100 * k / n:.0f}%)" in row
            assert f"[{m[f'closed_loop/{which}/cp_low']:.2f}, {m[f'closed_loop/{which}/cp_high']:.2f}]" in row
        assert f"{m['offline/unseen/action_l2']:.4g}" in row
    offline = md.split("## Offline metrics")[1].split("### ")[0]
    for method in METHODS:
        for which in ("seen", "unseen"):
            row = next(line for line in offline.splitlines() if line.startswith(f"| {method} | {which} |"))
            assert f"{children[method][f'offline/{which}/flow_loss']:.4g}" in row
    seeds = md.split("## Training seeds")[1].split("## ")[0]
    assert "(seed 0), " in seeds and "(seed 1)" in seeds and "Holm" in seeds  # lap's two seeds, the pairs corrected
    assert "Trial seeds 100000-100001" in md and "test seeds" in md
    assert "## Data efficiency" in md and "Not run" not in md.split("## Data efficiency")[1].split("## ")[0]
    dom = browser.dump_dom(tmp_path / "report" / "report.html")
    table = re.search(r'<table id="comparison">(.*?)</table>', dom, re.S)
    assert table and all(f"<td>{m}</td>" in table.group(1) for m in METHODS)
    for src in re.findall(r'<img src="([^"]+)"', dom):
        assert (tmp_path / "report" / src).is_file()
    browser.screenshot(tmp_path / "report" / "report.html", tmp_path / "page.png")
