"""Nothing read twice, nothing dropped, no instruction corrupted, one verdict per defect (issue 28, items 1-4).

Each test damages a generated LeRobot dataset the way a careless writer or an attacker would, and checks the
reader refuses it with a DatasetError naming the file, the row, the field and what was expected (or, where
the data is legal, reads it whole): repeated or missing episode rows, symlinked datasets, binary, null or
renumbered tasks, a 0-length episode, absurd shapes and lengths, deep JSON, bad path templates.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from lap.cli import main as cli
from lap.config import SourceConfig
from lap.data.errors import DatasetError
from lap.data.readers.lerobot import LeRobotDataset
from lap.data.readers.sources import SkipCounter, SkipPolicy, detect_format, lerobot_roots
from lap.data.readers.standardize import iter_episodes
from lap.data.readers.verify import verify_source
from lap.data.shards.blocks import check_skips, list_blocks, read_block
from lap.data.table import get_entry
from lap.data.writers.synthetic import write_sim_like_dataset
from tests.helpers.lerobot import make_episode, write_v21

EPISODES = "meta/episodes/chunk-000/file-000.parquet"
TASKS = "meta/tasks.parquet"
DATA = "data/chunk-000/file-000.parquet"


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> tuple[Path, list[int]]:
    """One simulator-like v3.0 dataset of 3 episodes (4-6 steps, 10 fps) in a source directory."""
    src = tmp_path_factory.mktemp("integrity") / "src"
    lengths = write_sim_like_dataset(src / "panda__lift", embodiment="panda", num_episodes=3, steps=(4, 6),
                                     image_size=(16, 16), seed=3)  # fmt: skip
    return src, lengths


@pytest.fixture
def src(pristine, tmp_path) -> Path:
    shutil.copytree(pristine[0], tmp_path / "src")
    return tmp_path / "src"


@pytest.fixture
def root(src) -> Path:
    return src / "panda__lift"


@pytest.fixture(scope="module")
def pristine_v21(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("integrity_v21") / "v21"
    write_v21(root, [make_episode(3, 0), make_episode(4, 1)], ["open the drawer", "close the drawer"])
    return root


@pytest.fixture
def v21(pristine_v21, tmp_path) -> Path:
    shutil.copytree(pristine_v21, tmp_path / "v21")
    return tmp_path / "v21"


def _edit_rows(path: Path, edit) -> None:
    table = pq.read_table(path)
    pq.write_table(pa.Table.from_pylist(edit(table.to_pylist()), schema=table.schema), path)


def _edit_info(root: Path, **changes) -> None:
    info = json.loads((root / "meta/info.json").read_text())
    (root / "meta/info.json").write_text(json.dumps(info | changes))


def _block(src: Path):
    (block,) = list_blocks(SourceConfig(name="s", path=str(src), entry="sim"), 10, get_entry("sim"))
    return block


# -- 1. an episode row twice, or one missing -----------------------------------------------------------


def test_a_repeated_v30_episode_row_is_an_error_and_verify_reports_it(src, root):
    _edit_rows(root / EPISODES, lambda rows: [rows[0], rows[0], rows[2]])
    file = root / EPISODES
    with pytest.raises(DatasetError, match=rf"{file}: row 1: episode_index 0 repeats {file} row 0; expected each"):
        LeRobotDataset(root)
    report = verify_source(src)
    assert report.episodes == 0 and len(report.errors) == 1 and "row 1: episode_index 0 repeats" in report.errors[0]
    result = CliRunner().invoke(cli, ["inspect", str(src), "--verify", "--actions", "1"])
    assert result.exit_code == 2 and "0 episodes read, 0 camera frames decoded, 1 errors" in result.output


@pytest.mark.parametrize(("keep", "gap"), [((0, 2), 1), ((0, 1), 2)])
def test_a_missing_v30_episode_row_is_an_error(root, keep, gap):
    _edit_rows(root / EPISODES, lambda rows: [rows[i] for i in keep])
    with pytest.raises(DatasetError, match=rf"{root / EPISODES}: no row with episode_index {gap}: expected episodes "
                       rf"0 \.\. 2 \(.*info.json's total_episodes 3\), found 2"):  # fmt: skip
        LeRobotDataset(root)


def test_an_episode_index_beyond_total_episodes_is_an_error(root):
    _edit_rows(root / EPISODES, lambda rows: [rows[0], rows[1], {**rows[2], "episode_index": 7}])
    with pytest.raises(DatasetError, match=r"file-000.parquet: row 2: episode_index 7, expected 0 \.\. 2"):
        LeRobotDataset(root)


def test_a_repeated_v21_episode_line_is_an_error(v21):
    path = v21 / "meta/episodes.jsonl"
    lines = path.read_text().splitlines()
    path.write_text(f"{lines[0]}\n{lines[0]}\n")
    with pytest.raises(DatasetError, match=rf"{path}: row 1: episode_index 0 repeats {path} row 0"):
        LeRobotDataset(v21)
    path.write_text(f"{lines[1]}\n")  # episode 0 gone, total_episodes still 2
    with pytest.raises(DatasetError, match=rf"{path}: no row with episode_index 0: expected episodes 0 \.\. 1"):
        LeRobotDataset(v21)


# -- 2. symlinked datasets ---------------------------------------------------------------------------


def test_a_symlinked_dataset_in_a_source_is_read(src, root, pristine, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    shutil.copytree(root, elsewhere / "sawyer__lift")
    (src / "linked").symlink_to(elsewhere / "sawyer__lift", target_is_directory=True)
    (src / "loop").symlink_to(src, target_is_directory=True)  # a link to an ancestor: visited once, no loop
    assert lerobot_roots(src) == [src / "linked", root]
    episodes = list(iter_episodes(src, "sim", with_images=False))
    assert sorted(ep.episode_id for ep in episodes)[:3] == ["linked:0", "linked:1", "linked:2"]
    assert len(episodes) == 6
    assert len(list_blocks(SourceConfig(name="s", path=str(src), entry="sim"), 3, get_entry("sim"))) == 2
    only = tmp_path / "only"
    only.mkdir()
    (only / "ds").symlink_to(elsewhere / "sawyer__lift", target_is_directory=True)
    assert detect_format(only) == "lerobot" and lerobot_roots(only) == [only / "ds"]


def test_two_links_to_one_dataset_or_a_dangling_link_are_errors(src, root, tmp_path):
    (src / "again").symlink_to(root, target_is_directory=True)
    either = "src/(again|panda__lift)"  # whichever path the walk meets second is named first
    with pytest.raises(DatasetError, match=rf"{either}: the same dataset as .*{either} .*read twice"):
        lerobot_roots(src)
    (src / "again").unlink()
    (src / "gone").symlink_to(tmp_path / "deleted_dataset", target_is_directory=True)
    with pytest.raises(DatasetError, match=rf"{src / 'gone'}: a symbolic link to .*deleted_dataset, which does not"):
        lerobot_roots(src)


# -- 3. tasks --------------------------------------------------------------------------------------------


def _write_tasks(root: Path, indices: list, texts: pa.Array) -> None:
    pq.write_table(pa.table({"task_index": pa.array(indices, pa.int64()), "task": texts}), root / TASKS)


def test_a_binary_or_null_task_is_an_error(root):
    tasks = LeRobotDataset(root).tasks
    _write_tasks(root, range(len(tasks)), pa.array([t.encode("utf-16") for t in tasks], pa.binary()))
    with pytest.raises(DatasetError, match=rf"{root / TASKS}: column 'task': expected task strings, got binary"):
        LeRobotDataset(root)
    _write_tasks(root, range(len(tasks)), pa.array([*tasks[:-1], None], pa.string()))
    last = len(tasks) - 1
    with pytest.raises(DatasetError, match=rf"{root / TASKS}: row {last}: task: expected the task text .*got None"):
        LeRobotDataset(root)


def test_invalid_utf8_in_a_task_column_names_the_file(root):
    bad = pa.array([b"\xff\xfe pick", b"lift", b"stack"], pa.binary()).view(pa.string())  # unchecked: not UTF-8
    _write_tasks(root, [0, 1, 2], bad)
    with pytest.raises(DatasetError, match=rf"{root / TASKS}: .*(UTF-8|utf-8|UTF8|utf8)"):
        LeRobotDataset(root)


def test_a_renumbered_task_index_is_an_error_not_another_tasks_text(root):
    tasks = LeRobotDataset(root).tasks
    _write_tasks(root, [1, 2, 0], pa.array(tasks, pa.string()))  # texts rotated against the data's task_index
    dataset = LeRobotDataset(root)
    with pytest.raises(DatasetError, match=r"episode 0: task_index \d is task .*but the episode metadata lists tasks"):
        [dataset.episode(i, videos=False) for i in range(dataset.num_episodes)]
    _write_tasks(root, [5, 7, 9], pa.array(tasks, pa.string()))
    with pytest.raises(DatasetError, match=rf"{root / TASKS}: row 0: task_index: expected an integer in 0 \.\. 2, got"):
        LeRobotDataset(root)
    _write_tasks(root, [0, 1, 0], pa.array(tasks, pa.string()))
    with pytest.raises(DatasetError, match=rf"{root / TASKS}: row 2: task_index 0 repeats"):
        LeRobotDataset(root)


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        ('{"task_index": 0, "task": null}', r"row 0: task: expected the task text \(a string\), got None"),
        ('{"task_index": 0, "task": "open \\ud800 drawer"}', r"line 1\.task: not valid Unicode text"),
        (b'{"task_index": 0, "task": "open \xff drawer"}', r"line 1: not valid JSON: 'utf-8' codec"),
        ('{"task_index": 3, "task": "open"}', r"row 0: task_index: expected an integer in 0 \.\. 1, got 3"),
    ],
)
def test_v21_task_errors_name_the_file_row_and_field(v21, line, expected):
    path = v21 / "meta/tasks.jsonl"
    rest = path.read_bytes().splitlines()[1]
    path.write_bytes((line.encode() if isinstance(line, str) else line) + b"\n" + rest + b"\n")
    with pytest.raises(DatasetError, match=rf"{path}: {expected}"):
        LeRobotDataset(v21)


# -- 4. one verdict, and named errors -------------------------------------------------------------------


def _empty_episode_1(root: Path) -> None:
    """Episode 1 becomes 0-length: no frames in the data file, length 0 in its metadata row."""
    table = pq.read_table(root / DATA)
    pq.write_table(table.filter(pc.not_equal(table["episode_index"], 1)), root / DATA)
    _edit_rows(root / EPISODES, lambda rows: [r | {"length": 0} if r["episode_index"] == 1 else r for r in rows])


def test_a_zero_length_episode_is_the_same_counted_skip_in_stats_and_shards(src, root):
    _empty_episode_1(root)
    counts = {}
    for with_images in (False, True):  # the stats stage reads without images, the shards stage with them
        counter = SkipCounter()
        episodes = list(read_block(_block(src), SkipPolicy(), counter, with_images=with_images))
        assert [ep.episode_id for ep in episodes] == ["panda__lift:0", "panda__lift:2"]
        counts[with_images] = counter.as_dict()
    assert counts[False] == counts[True] and counts[True]["skipped_episodes"] == {"zero_length": 1}
    with pytest.raises(ValueError, match=r"skipped 1 of 3 episodes .* max_skip_fraction 5\.0%"):
        check_skips("s", counts[True], 0.05)  # bounded by data.max_skip_fraction, in both stages alike
    check_skips("s", counts[True], 0.5)


@pytest.mark.parametrize("feature", ["observation.state.ee_pos", "observation.state.ee_quat"])
def test_an_overflowing_feature_shape_names_the_file_and_is_skippable(feature, src, root, pristine):
    """[2**62 + 1, 4] on a feature of 3 values a frame (ee_pos) and of 4 (ee_quat): np.prod would wrap the shape's
    size around to 4, so for ee_quat the cell count would agree and numpy's reshape fail with "cannot reshape" (no
    file named, not skippable); Python ints do not wrap."""
    info = json.loads((root / "meta/info.json").read_text())
    info["features"][feature]["shape"] = [2**62 + 1, 4]
    _edit_info(root, features=info["features"])
    with pytest.raises(DatasetError, match=rf"{root / DATA}: episode 0 feature '{feature}': cells do "
                       rf"not all have info.json's shape \[{2**62 + 1}, 4\]"):  # fmt: skip
        LeRobotDataset(root).episode(0, videos=False)
    counter = SkipCounter()
    assert list(read_block(_block(src), SkipPolicy(skip_invalid=True), counter, with_images=False)) == []
    assert counter.skipped_episodes == {"unreadable": 3} and counter.steps_seen == sum(pristine[1])


def test_deeply_nested_json_is_a_named_error(root, tmp_path):
    (root / "meta/info.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(DatasetError, match=rf"{root}/meta/info.json: nested deeper than 64 levels"):
        LeRobotDataset(root)
    for depth, where in ((2000, "info.json"), (100, r"info.json\.features\.x\.info\.info")):  # parser, then walk
        deep = '{"info": ' * depth + '{"dtype": "float32", "shape": [1]}' + "}" * depth  # json.dumps cannot
        (root / "meta/info.json").write_text(f'{{"codebase_version": "v3.0", "fps": 10, "features": {{"x": {deep}}}}}')
        with pytest.raises(DatasetError, match=rf"{where}.*: nested deeper than 64 levels"):
            LeRobotDataset(root)


def test_a_deep_rlds_features_json_is_a_named_error(tmp_path):
    import numpy as np

    from lap.data.readers import rlds
    from lap.data.writers.rlds import write_rlds_dataset
    from tests.helpers.rlds import FLAT_FEATURES, flat_episode

    write_rlds_dataset(tmp_path / "ds", name="flat", features=FLAT_FEATURES,
                       splits={"train": [[flat_episode(np.random.default_rng(0), 2, 0)]]})  # fmt: skip
    leaf = '{"tensor": {"shape": [], "dtype": "float32"}}'
    node = '{"featuresDict": {"features": {"x": ' * 2000 + leaf + "}}}" * 2000
    (tmp_path / "ds/features.json").write_text(node)
    with pytest.raises(DatasetError, match=r"ds/features.json: nested deeper than 64 levels"):
        rlds.load_builder(tmp_path / "ds")


@pytest.mark.parametrize(
    ("template", "expected"),
    [
        ("data/{chunk_index.nope}/file-{file_index:03d}.parquet", r"field 'chunk_index.nope', expected only"),
        ("data/{chunk_index[0]}/x.parquet", r"field 'chunk_index\[0\]', expected only"),
        ("data/{episode_index:06d}.parquet", r"field 'episode_index', expected only \('chunk_index', 'file_index'\)"),
        ("data/{chunk_index:zz}/{file_index}.parquet", r"does not format with integer indices"),
        ("data/{chunk_index:>{nope}}/{file_index}.parquet", r"does not format with integer indices: KeyError"),
        ("data/{chunk_index/x.parquet", r"not a format template"),
    ],
)
def test_a_bad_path_template_is_a_named_error(root, template, expected):
    _edit_info(root, data_path=template)
    with pytest.raises(DatasetError, match=rf"{root}/meta/info.json: data_path .*: {expected}"):
        LeRobotDataset(root)


def test_an_absurd_episode_length_is_not_added_to_the_accounting(src, root, pristine):
    lengths = pristine[1]
    _edit_rows(root / EPISODES, lambda rows: [r | {"length": 10**18} if r["episode_index"] == 1 else r for r in rows])
    claimed = rf"{root / DATA}: episode 1 has {lengths[1]} frames, metadata says 1(0{{18}})"
    with pytest.raises(DatasetError, match=claimed):
        LeRobotDataset(root).episode(1, videos=False)
    counter = SkipCounter()
    assert len(list(read_block(_block(src), SkipPolicy(skip_invalid=True), counter, with_images=False))) == 2
    assert counter.steps_seen == sum(lengths) and counter.skipped_steps == {"unreadable": lengths[1]}


def test_the_episodes_of_a_missing_data_file_count_no_steps(src, root):
    os.remove(root / DATA)
    counter = SkipCounter()
    assert list(read_block(_block(src), SkipPolicy(skip_invalid=True), counter, with_images=False)) == []
    assert counter.skipped_episodes == {"unreadable": 3} and counter.steps_seen == 0


def test_an_overflowing_rlds_tensor_shape_is_counted_without_wrapping(tmp_path):
    """np.prod wrapped [2**62 + 1, 4] around to 4 values per step: the error claimed 8 were expected."""
    import numpy as np

    from lap.data.readers.sources import iter_raw
    from lap.data.writers.rlds import write_rlds_dataset
    from tests.helpers.rlds import FLAT_FEATURES, flat_episode

    write_rlds_dataset(tmp_path / "ds", name="flat", features=FLAT_FEATURES,
                       splits={"train": [[flat_episode(np.random.default_rng(0), 2, 0)]]})  # fmt: skip
    path = tmp_path / "ds/features.json"
    doc = json.loads(path.read_text())
    state = doc["featuresDict"]["features"]["steps"]["sequence"]["feature"]["featuresDict"]["features"]
    state["observation"]["featuresDict"]["features"]["state"]["tensor"]["shape"] = {"dimensions": [str(2**62 + 1), "4"]}
    path.write_text(json.dumps(doc))
    with pytest.raises(DatasetError, match=rf"{tmp_path / 'ds'}.*state: 48 values, expected {2 * 4 * (2**62 + 1)} "):
        list(iter_raw(tmp_path / "ds", "rlds"))


def test_invalid_utf8_in_the_episode_rows_tasks_names_the_file(root):
    table = pq.read_table(root / EPISODES)
    texts = pa.array([b"\xff\xfe"] * table.num_rows, pa.binary()).view(pa.string())  # unchecked: not UTF-8
    tasks = pa.ListArray.from_arrays(pa.array(range(table.num_rows + 1), pa.int32()), texts)
    pq.write_table(table.set_column(table.schema.get_field_index("tasks"), "tasks", tasks), root / EPISODES)
    with pytest.raises(DatasetError, match=rf"{root / EPISODES}: not valid UTF-8 text"):
        LeRobotDataset(root)


# -- gaps found by reverting each fix (each fails when its fix is reverted) ----------------


def test_an_rlds_filepath_template_with_an_attribute_is_a_named_error(tmp_path):
    """`{SPLIT.nope}` in a split's filepathTemplate: an AttributeError from str.format, named like the others."""
    import numpy as np

    from lap.data.readers import rlds
    from lap.data.writers.rlds import write_rlds_dataset
    from tests.helpers.rlds import FLAT_FEATURES, flat_episode

    write_rlds_dataset(tmp_path / "ds", name="flat", features=FLAT_FEATURES,
                       splits={"train": [[flat_episode(np.random.default_rng(0), 2, 0)]]})  # fmt: skip
    path = tmp_path / "ds/dataset_info.json"
    doc = json.loads(path.read_text())
    for split in doc["splits"]:
        split["filepathTemplate"] = "{DATASET}-{SPLIT.nope}.{FILEFORMAT}-{SHARD_X_OF_Y}"
    path.write_text(json.dumps(doc))
    where = rf"{tmp_path / 'ds'}/dataset_info.json: split 'train'"
    with pytest.raises(DatasetError, match=rf"{where}: filepathTemplate .*AttributeError"):
        rlds.list_shards(tmp_path / "ds", "train")
