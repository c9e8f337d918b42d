"""Bad datasets fail loudly and by name: an unfinished dataset inside a source, an fps that the timestamps or
videos contradict, corrupt videos (named by dataset, episode, camera and file, and skippable with
skip_invalid), and `lap inspect --verify`, which decodes every frame."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from lap.cli import main as cli
from lap.config import SourceConfig
from lap.data import video as video_mod
from lap.data.errors import DatasetError
from lap.data.readers.lerobot import LeRobotDataset
from lap.data.readers.sources import SkipCounter, SkipPolicy, lerobot_roots
from lap.data.readers.standardize import iter_episodes
from lap.data.shards.blocks import list_blocks, read_block
from lap.data.table import get_entry
from lap.data.writers.synthetic import write_sim_like_dataset

PRIMARY = "observation.images.primary"
VIDEO = f"videos/{PRIMARY}/chunk-000/file-000.mp4"


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> tuple[Path, list[int]]:
    """Two simulator-like datasets (3 episodes of 8-10 steps each, 10 fps) under one source directory."""
    src = tmp_path_factory.mktemp("reader_errors") / "src"
    lengths = []
    for seed, name in enumerate(("panda__lift", "sawyer__lift")):
        lengths += write_sim_like_dataset(src / name, embodiment=name[:5], num_episodes=3, steps=(8, 10), seed=seed)
    return src, lengths


@pytest.fixture
def src(pristine, tmp_path) -> Path:
    shutil.copytree(pristine[0], tmp_path / "src")
    return tmp_path / "src"


def _edit_info(root: Path, **changes) -> None:
    info = json.loads((root / "meta/info.json").read_text())
    (root / "meta/info.json").write_text(json.dumps(info | changes))


def _corrupt(path: Path, where: str) -> None:
    data = path.read_bytes()
    if where == "tail":  # the moov box (the index of the whole file) is at the end
        path.write_bytes(data[: len(data) * 6 // 10] + bytes(len(data) - len(data) * 6 // 10))
    else:  # the middle of the stream: an episode's packets
        path.write_bytes(data[: len(data) // 2] + b"\xff" * 200 + data[len(data) // 2 + 200 :])


# -- 1. a dataset without meta/info.json -----------------------------------------------------------


def test_a_dataset_without_info_json_in_a_source_is_an_error_naming_it(src):
    assert lerobot_roots(src) == [src / "panda__lift", src / "sawyer__lift"]
    (src / "sawyer__lift/meta/info.json").unlink()
    with pytest.raises(DatasetError, match=r"sawyer__lift: has a LeRobot layout .* but no meta/info.json"):
        lerobot_roots(src)
    with pytest.raises(DatasetError, match="sawyer__lift: has a LeRobot layout"):
        list(iter_episodes(src, "sim", with_images=False))  # what the stats stage reads
    with pytest.raises(DatasetError, match="sawyer__lift: has a LeRobot layout"):
        list_blocks(SourceConfig(name="s", path=str(src), entry="sim"), 2, get_entry("sim"))
    (src / "panda__lift/meta/info.json").unlink()  # nothing complete left: still named, not "no dataset"
    with pytest.raises(DatasetError, match=r"panda__lift: has a LeRobot layout .*\(2 such directories"):
        list(iter_episodes(src, "sim", with_images=False))


# -- 2. fps --------------------------------------------------------------------------------------------


def test_a_non_numeric_fps_is_a_clear_error_in_the_reader_and_the_cli(src):
    root = src / "panda__lift"
    _edit_info(root, fps="ten")
    with pytest.raises(DatasetError, match=r"panda__lift/meta/info.json: fps must be a positive number .*'ten'"):
        LeRobotDataset(root)
    result = CliRunner().invoke(cli, ["inspect", str(root)])
    assert result.exit_code == 2 and isinstance(result.exception, SystemExit)  # sys.exit(2), no traceback
    assert result.output.strip().endswith("got 'ten'") and "Traceback" not in result.output


@pytest.mark.parametrize("fps", [1000, 3])
def test_an_fps_that_timestamps_or_videos_contradict_is_an_error(src, fps):
    root = src / "panda__lift"
    info = json.loads((root / "meta/info.json").read_text())
    _edit_info(root, fps=fps)
    with pytest.raises(DatasetError, match=rf"features.{PRIMARY}: info video.fps is 10, but fps is {fps}"):
        LeRobotDataset(root)
    for feature in info["features"].values():  # a dataset whose writer recorded no video info
        feature.pop("info", None)
    _edit_info(root, fps=fps, features=info["features"])
    with pytest.raises(DatasetError, match=rf"episode 0: timestamps advance 0.1 s per frame \(10 fps\), .* fps {fps}"):
        LeRobotDataset(root).episode(0, videos=False)


def test_a_video_whose_frame_rate_contradicts_fps_is_an_error(src, monkeypatch):
    monkeypatch.setattr(video_mod.VideoReader, "fps", property(lambda self: 25.0))
    with pytest.raises(DatasetError, match=rf"camera '{PRIMARY}': .*file-000.mp4: video at 25 fps, but .* fps 10"):
        LeRobotDataset(src / "panda__lift").episode(0)


# -- 3. corrupt videos ---------------------------------------------------------------------------------


@pytest.mark.parametrize("where", ["tail", "middle"])
def test_video_decode_errors_name_dataset_episode_camera_and_file(src, where):
    root = src / "panda__lift"
    _corrupt(root / VIDEO, where)
    with pytest.raises(DatasetError) as err, LeRobotDataset(root) as dataset:
        for index in range(dataset.num_episodes):
            dataset.episode(index)
    message = str(err.value)
    assert message.startswith(f"{root}: episode ") and f"camera '{PRIMARY}': {root / VIDEO}: " in message


def test_skip_invalid_counts_episodes_whose_video_does_not_decode(src, pristine):
    root = src / "panda__lift"
    _corrupt(root / VIDEO, "tail")  # no episode of the file decodes
    (block,) = [
        b
        for b in list_blocks(SourceConfig(name="s", path=str(src), entry="sim"), 3, get_entry("sim"))
        if b.path == str(root)
    ]
    with pytest.raises(DatasetError, match="episode 0, camera"):
        list(read_block(block, SkipPolicy(), SkipCounter(), with_images=True))
    counter = SkipCounter()
    assert list(read_block(block, SkipPolicy(skip_invalid=True), counter, with_images=True)) == []
    lengths = pristine[1][:3]
    assert counter.skipped_episodes == {"unreadable": 3} and counter.skipped_steps == {"unreadable": sum(lengths)}
    assert (counter.episodes_seen, counter.steps_seen) == (3, sum(lengths))
    assert counter.examples["unreadable"] == f"{root}:0"


# -- lap inspect --verify ------------------------------------------------------------------------------


def test_lap_inspect_verify_decodes_every_frame(src, pristine):
    ok = CliRunner().invoke(cli, ["inspect", str(src), "--verify", "--actions", "1"])
    assert ok.exit_code == 0, ok.output
    assert f"verified: 6 episodes read, {2 * sum(pristine[1])} camera frames decoded, 0 errors" in ok.output
    _corrupt(src / "sawyer__lift" / VIDEO, "middle")  # what plain `lap inspect` cannot see
    assert CliRunner().invoke(cli, ["inspect", str(src), "--actions", "1"]).exit_code == 0
    bad = CliRunner().invoke(cli, ["inspect", str(src), "--verify", "--actions", "1"])
    assert bad.exit_code == 2
    errors = [line for line in bad.output.splitlines() if line.startswith("  error: ")]
    assert errors and all("sawyer__lift: episode " in e and "cannot decode the video" in e for e in errors)
    assert "episodes read, " in bad.output and f"{len(errors)} errors" in bad.output


def test_verify_reads_rlds_images(tmp_path):
    from lap.data.readers.verify import verify_source
    from lap.data.writers.rlds import write_rlds_dataset
    from tests.helpers.rlds import FLAT_FEATURES, flat_episode

    rng = np.random.default_rng(0)
    episodes = [[flat_episode(rng, 4, 0), flat_episode(rng, 5, 1)]]
    write_rlds_dataset(tmp_path / "ds", name="flat", features=FLAT_FEATURES, splits={"train": episodes})
    report = verify_source(tmp_path / "ds")
    assert (report.episodes, report.frames, report.errors) == (2, 3 * 9, [])
