"""sim.recording in the simulator: the same expert episode recorded in every native action convention stores
different `action` columns, and the `sim` table entry standardizes each back to the same canonical targets and the
same flow-matching chunks; a block recorded at its own rate says so in info.json, meta/lap.json and meta/episodes/;
a missing or undeclared convention is an error naming the episode and the field."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from lap.cli import main
from lap.data.conventions import ACTION_CONVENTION, ACTION_CONVENTIONS
from lap.data.readers.lerobot import LeRobotDataset
from lap.data.readers.standardize import EpisodeError, iter_episodes
from lap.data.readers.variety import episode_variety
from lap.data.shards.samples import episode_chunks
from lap.sim.embodiments import get_embodiment
from lap.sim.tasks import get_task

pytestmark = pytest.mark.sim

SIZE, SEED = 16, 1
EPISODES = "meta/episodes/chunk-000/file-000.parquet"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    from lap.sim.recorder import record_block

    out = tmp_path_factory.mktemp("conventions")
    panda, lift = get_embodiment("panda"), get_task("lift")
    for name in ACTION_CONVENTIONS:
        record_block(
            panda, lift, out / name, num_episodes=1, held_out=False, image_size=SIZE, seed=SEED, action_convention=name
        )
    return out


def _episode(root):
    (ep,) = iter_episodes(root, "sim", with_images=False)
    return ep


def test_every_convention_standardizes_to_the_same_targets_and_chunks(recorded):
    base = _episode(recorded / ACTION_CONVENTION)
    actions = {n: LeRobotDataset(recorded / n).episode(0, videos=False)["action"] for n in ACTION_CONVENTIONS}
    for name in ACTION_CONVENTIONS:
        assert episode_variety(LeRobotDataset(recorded / name))[0]["action_convention"] == name
        assert json.loads((recorded / name / "meta/lap.json").read_text())["action_convention"] == name
        ep = _episode(recorded / name)
        np.testing.assert_array_equal(ep.ee_pos, base.ee_pos)  # the same motion was recorded
        np.testing.assert_allclose(ep.target_pos, base.target_pos, atol=1e-6)
        np.testing.assert_allclose(ep.target_rot, base.target_rot, atol=1e-6)
        np.testing.assert_array_equal(ep.gripper, base.gripper)
        np.testing.assert_allclose(episode_chunks(ep, 16), episode_chunks(base, 16), atol=1e-5)
        if name != ACTION_CONVENTION:  # and it was stored differently
            assert not np.allclose(actions[name], actions[ACTION_CONVENTION], atol=1e-3)
    assert set(np.unique(actions["ee_absolute_base_grip01"][:, 6])) == {0.0, 1.0}
    assert set(np.unique(actions[ACTION_CONVENTION][:, 6])) == {-1.0, 1.0}
    assert 0 < base.gripper.min() < 1 or set(np.unique(base.gripper)) == {0.0, 1.0}


def test_a_missing_or_undeclared_convention_is_an_error_naming_episode_and_field(recorded, tmp_path):
    copy = tmp_path / "bad"
    shutil.copytree(recorded / "ee_delta_ee", copy)
    path = copy / EPISODES
    table = pq.read_table(path)
    i = table.column_names.index("lap/action_convention")
    pq.write_table(table.set_column(i, "lap/action_convention", pa.array(["ee_relative_joint"])), path)
    with pytest.raises(
        EpisodeError,
        match=r"bad:0 \(meta/episodes/\): field 'lap/action_convention': convention "
        r"'ee_relative_joint' is not declared by the table entry; declared: ee_absolute_base",
    ):
        _episode(copy)
    pq.write_table(table.remove_column(i), path)
    with pytest.raises(EpisodeError, match=r"bad:0 \(meta/episodes/\): field 'lap/action_convention': missing"):
        _episode(copy)


def test_a_block_at_its_own_rate_records_it(tmp_path):
    from lap.sim.recorder import record_block

    stats = record_block(
        get_embodiment("panda"),
        get_task("lift"),
        tmp_path / "fast",
        num_episodes=1,
        held_out=False,
        image_size=SIZE,
        seed=SEED,
        fps=20,
        action_convention="ee_delta_base",
    )
    ds = LeRobotDataset(tmp_path / "fast")
    assert ds.fps == 20 and json.loads((tmp_path / "fast/meta/lap.json").read_text())["fps"] == 20
    assert episode_variety(ds)[0]["fps"] == 20
    ep = _episode(tmp_path / "fast")
    assert ep.fps == 20.0 and len(ep) == stats.steps
    result = CliRunner().invoke(main, ["inspect", str(tmp_path / "fast")])
    assert result.exit_code == 0, result.output
    lines = {line.split()[0]: line for line in result.output.splitlines() if line.startswith("    ") and line.split()}
    assert lines["fps"].split()[1:] == ["20", "x1"] and "ee_delta_base x1" in lines["action"]
