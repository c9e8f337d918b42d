"""`lap describe`: episode files in every supported format, errors naming file and key, the CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from lap.config import LanguageActionConfig
from lap.language_action import describe as ds
from lap.language_action import geometry as geo


@pytest.fixture()
def track() -> ds.PoseTrack:
    return ds.example_track()


def _write_all_formats(track: ds.PoseTrack, d: Path) -> dict[str, Path]:
    quat, euler = geo.matrix_to_quat(track.ee_rot), geo.matrix_to_euler(track.ee_rot)
    paths = {k: d / f"ep.{k}" for k in ("npz", "json", "parquet", "npy")}
    np.savez(paths["npz"], ee_pos=track.ee_pos, ee_quat=quat, gripper=track.gripper, fps=track.fps)
    paths["json"].write_text(json.dumps({"ee_pos": track.ee_pos.tolist(), "ee_euler": euler.tolist(),
                                         "gripper": track.gripper.tolist(), "fps": track.fps}))  # fmt: skip
    table = pa.table({"ee_pos": track.ee_pos.tolist(), "ee_rot": track.ee_rot.reshape(-1, 9).tolist(),
                      "gripper": track.gripper, "fps": np.full(len(track.gripper), track.fps)})  # fmt: skip
    pq.write_table(table, paths["parquet"])
    np.save(paths["npy"], np.concatenate([track.ee_pos, quat, track.gripper[:, None]], axis=1))
    return paths


@pytest.mark.parametrize("frame", ["base", "end_effector"])
def test_every_format_gives_the_same_language_actions(track, tmp_path, frame):
    expected = ds.describe_track(track, frame=frame, num_steps=10)
    assert len(expected) == len(track.gripper) and expected[-1] == "open gripper"
    for kind, path in _write_all_formats(track, tmp_path).items():
        loaded = ds.load_track(path)
        assert loaded.fps == (None if kind == "npy" else 10.0)
        assert ds.describe_track(loaded, frame=frame, num_steps=10) == expected, kind


def test_example_track_exercises_every_kind_of_clause(track):
    texts = " ".join(ds.describe_track(track, frame="base", num_steps=10))
    for word in ("move forward", "move down", "move up", "move left", "rotate counterclockwise", "tilt right",
                 "open gripper", "close gripper"):  # fmt: skip
        assert word in texts
    ee = ds.describe_track(track, frame="end_effector", num_steps=10, cfg=LanguageActionConfig())
    assert ee != ds.describe_track(track, frame="base", num_steps=10)  # differs once the gripper has turned


def test_bad_files_name_the_file_and_the_key(track, tmp_path):
    paths = _write_all_formats(track, tmp_path)
    bad = tmp_path / "bad.npz"
    np.savez(bad, ee_pos=track.ee_pos, ee_quat=geo.matrix_to_quat(track.ee_rot))
    with pytest.raises(ValueError, match=r"bad.npz: missing key 'gripper'"):
        ds.load_track(bad)
    q = geo.matrix_to_quat(track.ee_rot)
    q[7] *= 3
    np.savez(bad, ee_pos=track.ee_pos, ee_quat=q, gripper=track.gripper)
    with pytest.raises(ValueError, match=r"bad.npz: quaternion \(xyzw\)\[7\]: expected a unit quaternion"):
        ds.load_track(bad)
    np.savez(bad, ee_pos=track.ee_pos[:, :2], ee_euler=np.zeros((60, 3)), gripper=track.gripper)
    with pytest.raises(ValueError, match=r"bad.npz: key 'ee_pos': expected shape \[T, 3\]"):
        ds.load_track(bad)
    np.savez(bad, ee_pos=track.ee_pos, ee_euler=np.zeros((60, 3)), ee_quat=q, gripper=track.gripper)
    with pytest.raises(ValueError, match="exactly one rotation key"):
        ds.load_track(bad)
    np.savez(bad, ee_pos=track.ee_pos, ee_euler=np.zeros((60, 3)), gripper=track.gripper[:50])
    with pytest.raises(ValueError, match="ee_pos has 60 steps but ee_euler has 60 and gripper 50"):
        ds.load_track(bad)
    doc = json.loads(paths["json"].read_text())
    doc["gripper"][4] = None
    paths["json"].write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=r"ep.json: gripper\[4\]: expected a finite number"):
        ds.load_track(paths["json"])
    np.save(tmp_path / "w.npy", np.zeros((5, 9)))
    with pytest.raises(ValueError, match=r"w.npy: expected a \[T, 7\]"):
        ds.load_track(tmp_path / "w.npy")
    (tmp_path / "ep.csv").write_text("1,2,3")
    with pytest.raises(ValueError, match="unsupported file type '.csv'"):
        ds.load_track(tmp_path / "ep.csv")


def _lap(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lap.cli", "describe", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=120)  # fmt: skip


def test_cli_dataset_rules_follow_the_params_convention(repo_root, tmp_path):
    params = tmp_path / "params.yaml"
    params.write_text("language_action:\n  convention: reference\n")
    ref = _lap("--example", "--frame", "end_effector", "--dataset", "jaco_play", "--params", str(params), cwd=repo_root)
    exact = _lap("--example", "--frame", "end_effector", "--dataset", "jaco_play", cwd=repo_root)
    assert ref.returncode == 0 and exact.returncode == 0, ref.stderr + exact.stderr
    assert ref.stdout.splitlines()[0].endswith("convention reference, dataset jaco_play")
    assert ref.stdout.splitlines()[1:] != exact.stdout.splitlines()[1:]
    from lap.language_action import describe as ds
    from lap.language_action import motion_to_text, reference_convention

    track, cfg = ds.example_track(), LanguageActionConfig(convention="reference")
    motion = reference_convention.window_motion(
        track.ee_pos, track.ee_rot, track.gripper, 10, "end_effector", "jaco_play"
    )
    want = motion_to_text(motion, cfg)
    assert [line[6:] for line in ref.stdout.splitlines()[1:]] == want


def test_cli_example_both_frames(repo_root):
    for frame in ("base", "end_effector"):
        out = _lap("--example", "--frame", frame, cwd=repo_root)
        assert out.returncode == 0, out.stderr
        lines = out.stdout.splitlines()
        assert lines[0] == f"# <built-in example>: 60 steps at 10 fps, window 10 steps, frame {frame}, convention exact"
        assert len(lines) == 61 and lines[1].startswith("   0  move forward")
        assert "not implemented" not in out.stdout + out.stderr


def test_cli_on_files_and_errors(track, tmp_path):
    paths = _write_all_formats(track, tmp_path)
    out = _lap(str(paths["parquet"]), "--frame", "end_effector", "--window-steps", "3", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    texts = [line[6:] for line in out.stdout.splitlines()[1:]]  # "%4d  " prefix
    assert texts == ds.describe_track(track, frame="end_effector", num_steps=3)
    out = _lap(str(paths["npy"]), cwd=tmp_path)
    assert out.returncode == 2 and "ep.npy: no fps in the file; pass --fps or --window-steps" in out.stderr
    out = _lap(str(paths["npy"]), "--fps", "5", cwd=tmp_path)
    assert out.returncode == 0 and "window 5 steps" in out.stdout.splitlines()[0]
    np.savez(tmp_path / "bad.npz", ee_pos=track.ee_pos, gripper=track.gripper)
    out = _lap(str(tmp_path / "bad.npz"), cwd=tmp_path)
    assert out.returncode == 2 and "bad.npz: expected exactly one rotation key" in out.stderr
    out = _lap(cwd=tmp_path)
    assert out.returncode == 2 and "exactly one of EPISODE_FILE and --example" in out.stderr
