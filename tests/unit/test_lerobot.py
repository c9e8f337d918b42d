"""LeRobot v3.0 writer and v2.1/v3.0 reader: exact round trips, the on-disk layout, bad input."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from lap.data.errors import DatasetError
from lap.data.readers.lerobot import FeatureSpec, LeRobotDataset, read_lerobot
from lap.data.writers.lerobot import LeRobotWriter
from tests.helpers.lerobot import FEATURES, make_episode, psnr, write_v21

# Codec tolerance (AV1 at crf 30, yuv420p, 32x48 frames of the smooth test content): per-episode PSNR
# >= 30 dB and mean absolute error <= 5 levels of 255; and every decoded frame is closer to its own
# source frame than to either neighbour (a frame-timestamp error of one step shows as ~15 levels).
MIN_PSNR_DB, MAX_MEAN_ABS = 30.0, 5.0
LENGTHS = (7, 12, 5)
TASKS = ("pick up the red cube", "stack the blocks", "pick up the red cube")


def _write(root, lengths=LENGTHS, tasks=TASKS, **kw):
    episodes = [make_episode(n, seed) for seed, n in enumerate(lengths)]
    with LeRobotWriter(root, fps=10, robot_type="panda", features=FEATURES, **kw) as writer:
        for episode, task in zip(episodes, tasks, strict=True):
            writer.add_episode(episode, task=task)
    return episodes


def _assert_same(got: dict, want: dict, task: str) -> None:
    assert got["task"] == task
    for key, spec in FEATURES.items():
        if spec.is_video:
            assert got[key].shape == want[key].shape and got[key].dtype == np.uint8
            assert psnr(got[key], want[key]) >= MIN_PSNR_DB, key
            assert np.abs(got[key].astype(int) - want[key]).mean() <= MAX_MEAN_ABS, key
            err_TT = np.abs(got[key][:, None].astype(int) - want[key][None].astype(int)).mean(axis=(2, 3, 4))
            assert (err_TT.argmin(axis=1) == np.arange(len(err_TT))).all(), f"{key}: frames out of step"
        else:
            assert got[key].dtype == want[key].dtype, key
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot") / "ds"
    return root, _write(root)


def test_v30_round_trip_is_exact_and_videos_within_codec_tolerance(written):
    root, episodes = written
    dataset = LeRobotDataset(root)
    assert (dataset.version, dataset.fps, dataset.robot_type, dataset.num_episodes) == ("v3.0", 10, "panda", 3)
    assert dataset.tasks == ["pick up the red cube", "stack the blocks"]
    for i, (got, want) in enumerate(zip(read_lerobot(root), episodes, strict=True)):
        _assert_same(got, want, TASKS[i])
        np.testing.assert_allclose(got["timestamp"], np.arange(LENGTHS[i]) / 10, atol=1e-6)
        assert got["index"][0] == sum(LENGTHS[:i]) and list(got["frame_index"]) == list(range(LENGTHS[i]))


def test_episodes_read_in_any_order_decode_the_same_frames(written):
    root, episodes = written
    with LeRobotDataset(root) as dataset:  # one open decoder per camera: in order it decodes straight on
        forward = [dataset.episode(i)["observation.images.primary"] for i in range(3)]
    with LeRobotDataset(root) as dataset:  # out of order it seeks back to each episode's keyframe
        backward = {i: dataset.episode(i)["observation.images.primary"] for i in (2, 0, 1, 1)}
    for i in range(3):
        np.testing.assert_array_equal(forward[i], backward[i])
        assert psnr(forward[i], episodes[i]["observation.images.primary"]) >= MIN_PSNR_DB


def test_v30_layout_matches_the_lerobot_format(written):
    root, _ = written
    info = json.loads((root / "meta/info.json").read_text())
    for key in ("codebase_version", "total_episodes", "total_frames", "total_tasks", "chunks_size", "fps", "splits"):
        assert key in info
    assert info["total_frames"] == sum(LENGTHS) and info["splits"] == {"train": "0:3"}
    video = info["features"]["observation.images.primary"]
    assert video["info"]["video.codec"] == "av1" and video["info"]["video.pix_fmt"] == "yuv420p"
    assert {"timestamp", "frame_index", "episode_index", "index", "task_index"} <= set(info["features"])
    # Vectors are fixed-size lists, shape-(1,) features plain columns (LeRobot's Value / Sequence mapping).
    schema = pq.read_schema(root / "data/chunk-000/file-000.parquet")
    assert pa.types.is_fixed_size_list(schema.field("action").type) and schema.field("action").type.list_size == 7
    assert schema.field("observation.state.gripper").type == pa.float32()
    assert schema.field("timestamp").type == pa.float32() and schema.field("index").type == pa.int64()
    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["dataset_from_index"] for e in episodes] == [0, 7, 19]
    assert [e["length"] for e in episodes] == list(LENGTHS)
    starts = [e["videos/observation.images.wrist/from_timestamp"] for e in episodes]
    ends = [e["videos/observation.images.wrist/to_timestamp"] for e in episodes]
    assert starts == [0.0, 0.7, 1.9] and ends[:-1] == starts[1:]
    assert {"stats/action/mean", "stats/action/q99", "stats/observation.images.primary/std"} <= set(episodes[0])
    # The task string is the pandas index of tasks.parquet, as lerobot writes and reads it.
    tasks = pd.read_parquet(root / "meta/tasks.parquet")
    assert list(tasks.index) == ["pick up the red cube", "stack the blocks"] and list(tasks["task_index"]) == [0, 1]
    stats = json.loads((root / "meta/stats.json").read_text())
    assert np.array(stats["observation.images.primary"]["mean"]).shape == (3, 1, 1)
    assert stats["action"]["count"] == [sum(LENGTHS)]
    all_actions = np.concatenate([make_episode(n, s)["action"] for s, n in enumerate(LENGTHS)]).astype(np.float64)
    np.testing.assert_allclose(stats["action"]["mean"], all_actions.mean(0), rtol=1e-9)
    np.testing.assert_allclose(stats["action"]["std"], all_actions.std(0), rtol=1e-9)
    assert not list(root.rglob("*.partial"))


def test_files_roll_over_at_the_size_limits(tmp_path):
    root = tmp_path / "ds"
    episodes = _write(root, data_file_size_mb=1e-6, video_file_size_mb=1e-6)
    rows = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["data/file_index"] for r in rows] == [0, 1, 2]
    assert [r["videos/observation.images.primary/file_index"] for r in rows] == [0, 1, 2]
    assert [r["videos/observation.images.primary/from_timestamp"] for r in rows] == [0.0, 0.0, 0.0]
    for i, got in enumerate(LeRobotDataset(root)):
        _assert_same(got, episodes[i], TASKS[i])


def test_writer_rejects_inconsistent_episodes_with_clear_errors(tmp_path):
    writer = LeRobotWriter(tmp_path / "ds", fps=10, robot_type="panda", features=FEATURES)
    good = make_episode(4, 0)
    cases = {
        "disagree on the number of frames": {**good, "action": good["action"][:3]},
        "must be a numpy float32 array, got float64": {**good, "action": good["action"].astype(np.float64)},
        "has shape (4, 6), expected (T, 7)": {**good, "action": good["action"][:, :6]},
        "non-finite value at frame 2": {
            **good,
            "observation.state.ee_pos": np.where(np.arange(4)[:, None] == 2, np.nan, np.zeros((4, 3))),
        },
        "missing features ['action']": {k: v for k, v in good.items() if k != "action"},
        "unexpected features ['extra']": {**good, "extra": good["action"]},
        "zero frames": {k: v[:0] for k, v in good.items()},
    }
    for message, episode in cases.items():
        with pytest.raises(ValueError, match="episode 0: .*" + re.escape(message)):
            writer.add_episode(episode, task="task")
    with pytest.raises(ValueError, match="task must be a non-empty string"):
        writer.add_episode(good, task="  ")
    assert writer.add_episode(good, task="task") == 0  # rejected episodes left no state behind
    writer.finalize()
    (only,) = list(read_lerobot(tmp_path / "ds"))
    np.testing.assert_array_equal(only["action"], good["action"])


def test_feature_specs_are_validated():
    with pytest.raises(ValueError, match="even H and W"):
        FeatureSpec(dtype="video", shape=(31, 48, 3))
    with pytest.raises(ValueError, match="feature dtype must be"):
        FeatureSpec(dtype="float16", shape=(3,))
    with pytest.raises(ValueError, match="reserved"):
        LeRobotWriter("/tmp/unused-lap-ds", fps=10, robot_type=None, features={"index": FeatureSpec("int64", (1,))})


def test_unfinalized_dataset_is_incomplete_not_readable(tmp_path):
    root = tmp_path / "ds"
    writer = LeRobotWriter(root, fps=10, robot_type="panda", features=FEATURES)
    writer.add_episode(make_episode(30, 0), task="t")
    assert not (root / "meta/info.json").exists()
    assert not [p for p in root.rglob("*") if p.is_file() and not p.name.endswith(".partial")]
    with pytest.raises(ValueError, match="never finalized"):
        LeRobotDataset(root)
    writer.finalize()
    assert LeRobotDataset(root).num_episodes == 1
    with pytest.raises(ValueError, match="already holds a LeRobot dataset"):
        LeRobotWriter(root, fps=10, robot_type="panda", features=FEATURES)


def test_a_failure_while_writing_aborts_the_writer(tmp_path, monkeypatch):
    from lap.data import video

    root = tmp_path / "ds"
    writer = LeRobotWriter(root, fps=10, robot_type="panda", features=FEATURES)
    writer.add_episode(make_episode(4, 0), task="t")

    def disk_full(self, frames):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(video.VideoEncoder, "write", disk_full)
    with pytest.raises(OSError, match="No space left"):
        writer.add_episode(make_episode(4, 1), task="t")
    with pytest.raises(ValueError, match="aborted after a failure writing episode 1 .*No space left"):
        writer.add_episode(make_episode(4, 2), task="t")
    with pytest.raises(ValueError, match="never finalized"):
        LeRobotDataset(root)


def test_reads_lerobot_v21(tmp_path):
    episodes = [make_episode(n, seed) for seed, n in enumerate((6, 9))]
    write_v21(tmp_path / "v21", episodes, ["open the drawer", "close the drawer"])
    dataset = LeRobotDataset(tmp_path / "v21")
    assert dataset.version == "v2.1" and dataset.tasks == ["close the drawer", "open the drawer"]
    for i, got in enumerate(dataset):
        _assert_same(got, episodes[i], ["open the drawer", "close the drawer"][i])


def test_reader_errors_name_the_file_and_episode(written, tmp_path):
    root, _ = written
    broken = tmp_path / "broken"
    _write(broken, lengths=(3,), tasks=("t",))
    (broken / "videos/observation.images.wrist/chunk-000/file-000.mp4").unlink()
    with pytest.raises(
        DatasetError,
        match=r"broken: episode 0, camera 'observation.images.wrist': .*file-000.mp4: video file is missing",
    ):
        LeRobotDataset(broken).episode(0)
    with pytest.raises(IndexError, match="episode 3 out of range"):
        LeRobotDataset(root).episode(3)
    info = json.loads((broken / "meta/info.json").read_text())
    (broken / "meta/info.json").write_text(json.dumps({**info, "codebase_version": "v1.6"}))
    with pytest.raises(ValueError, match="codebase_version 'v1.6'"):
        LeRobotDataset(broken)


def test_real_lerobot_loads_what_we_write(repo_root):
    pytest.importorskip(
        "lerobot.datasets.lerobot_dataset",
        reason="lerobot cannot be installed here (it pins torch < 2.11 and pulls CUDA wheels); "
        "run scripts/check_lerobot_compat.py where it is installed",
    )
    script = repo_root / "scripts" / "check_lerobot_compat.py"
    result = subprocess.run([sys.executable, str(script), "--pyav-decode"], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
