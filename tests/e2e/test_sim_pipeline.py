"""The sim stage end to end (tiny sizes), its manifest, what the data readers make of it, and `lap sim demo`."""

from __future__ import annotations

import json

import av
import pytest
import yaml
from click.testing import CliRunner

from lap.cli import main as lap_main

pytestmark = pytest.mark.sim


def _params(tmp_path, executor: str) -> str:
    sim = {
        "out_dir": str(tmp_path / "sim"),
        "training_embodiments": ["panda"],
        "held_out_embodiments": ["kinova3"],
        "tasks": ["lift"],
        "training_episodes": 1,
        "held_out_episodes": 1,
        "executor": executor,
        "num_cpus": 2,
        "progress": False,
    }
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump({"sim": sim}))
    return str(path)


def _check_manifest(out_dir) -> dict:
    manifest = json.loads((out_dir / "manifest.json").read_text())
    assert manifest["episodes"] == 2 and manifest["discarded_failures"] == 0
    emb = manifest["embodiments"]
    assert emb["panda"]["held_out"] is False and emb["panda"]["episodes"] == 1
    assert emb["kinova3"]["held_out"] is True and emb["kinova3"]["expert_success_rate"] == 1.0
    assert {b["embodiment"] for b in manifest["blocks"]} == {"panda", "kinova3"}
    assert manifest["steps"] == sum(b["steps"] for b in manifest["blocks"])
    assert not {"seconds", "cpu_seconds"} & {*manifest, *manifest["blocks"][0]}, "timings belong beside the output"
    timing = json.loads(out_dir.with_name(f"{out_dir.name}_metrics.json").read_text())
    assert timing["seconds"] > 0
    assert [b["embodiment"] for b in timing["blocks"]] == [b["embodiment"] for b in manifest["blocks"]]
    assert timing["cpu_seconds"] == pytest.approx(sum(b["cpu_seconds"] for b in timing["blocks"]), abs=0.05)
    return manifest


def test_stage_writes_datasets_the_readers_take(tmp_path):
    from lap.data.readers.sources import iter_lerobot
    from lap.data.readers.standardize import standardize_episode
    from lap.data.table import get_entry
    from pipelines import sim as stage

    assert stage.main(["--params", _params(tmp_path, "local")]) == 0
    out = tmp_path / "sim"
    manifest = _check_manifest(out)
    assert sorted(p.name for p in out.iterdir()) == ["kinova3__lift", "manifest.json", "panda__lift"]
    episodes = [
        standardize_episode(get_entry("sim"), raw, with_images=False) for raw in iter_lerobot(out, videos=False)
    ]
    assert sorted(e.embodiment for e in episodes) == ["kinova3", "panda"]
    assert sum(len(e) for e in episodes) == manifest["steps"]
    assert [e.metadata["held_out"] for e in episodes if e.embodiment == "kinova3"] == [True]
    # A rerun replaces the previous output; a directory the stage did not write is left alone.
    assert stage.main(["--params", _params(tmp_path, "local"), "--set", "sim.held_out_embodiments=[]"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "panda__lift"]
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "keep.txt").write_text("x")
    assert stage.main(["--params", _params(tmp_path, "local"), "--set", f"sim.out_dir={tmp_path / 'other'}"]) == 2
    assert (tmp_path / "other" / "keep.txt").exists()


@pytest.mark.slow
@pytest.mark.ray
def test_stage_on_ray_is_deterministic(tmp_path):
    from lap.data.readers.lerobot import LeRobotDataset
    from pipelines import sim as stage

    assert stage.main(["--params", _params(tmp_path, "ray")]) == 0
    _check_manifest(tmp_path / "sim")
    first = LeRobotDataset(tmp_path / "sim" / "panda__lift").episode(0, videos=False)
    assert stage.main(["--params", _params(tmp_path, "local")]) == 0
    again = LeRobotDataset(tmp_path / "sim" / "panda__lift").episode(0, videos=False)
    for key in ("observation.state.ee_pos", "observation.state.joint_position", "action"):
        assert (first[key] == again[key]).all(), key
    assert first["task"] == again["task"]


def test_lap_sim_demo_writes_an_mp4(tmp_path):
    out = tmp_path / "demo.mp4"
    result = CliRunner().invoke(
        lap_main, ["sim", "demo", "--embodiment", "xarm7", "--task", "lift", "--out", str(out), "--size", "96",
                   "--params", _params(tmp_path, "local")],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "success" in result.output
    with av.open(str(out)) as container:
        stream = container.streams.video[0]
        assert (stream.height, stream.width) == (96, 192)
        assert sum(1 for _ in container.decode(video=0)) > 30
    bad = CliRunner().invoke(lap_main, ["sim", "demo", "--embodiment", "baxter", "--out", str(out)])
    assert bad.exit_code == 2 and "unknown embodiment 'baxter'" in bad.output
