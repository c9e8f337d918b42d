"""Standardization entries as data: the built-in file, user entries in params.yaml (by name or inline per source),
the schema's checks with errors that name the key path, and the entry fields beyond the built-in ones."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from lap import config
from lap.data.entry import FLIP_X, DatasetEntry, GripperSpec, PoseSpec, axes_names, parse_axes
from lap.data.readers.raw import RawEpisode
from lap.data.readers.sources import EXCLUDED, SkipCounter, SkipPolicy
from lap.data.readers.standardize import standardize_counted
from lap.data.table import TABLE, builtin_entries, get_entry, load_entries

FRANKA = {
    "format": "lerobot",
    "embodiment": "franka_flat",
    "primary_image": "observation.images.agentview",
    "pose": {"key": "observation.state", "rotation": "quat"},
    "gripper": {"key": "observation.state", "index": 7, "closed": 0.0, "open": 0.08},
    "instruction_keys": "task",
}


def _params(repo_root, **data):
    raw = yaml.safe_load((repo_root / "params.yaml").read_text())
    raw["data"] = {**raw["data"], **data}
    return raw


def test_builtin_entries_are_the_data_file_and_round_trip_through_yaml():
    assert len(TABLE) == 19 and set(TABLE) == set(builtin_entries())
    dumped = {name: e.model_dump(mode="json", exclude={"name"}) for name, e in TABLE.items()}
    again = load_entries(yaml.safe_load(yaml.safe_dump(dumped)), source="round trip")
    assert again == dict(TABLE)
    assert TABLE["bc_z"].base_axes == ((0.0, -1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 0.0, -1.0))
    assert TABLE["fractal20220817_data"].alignment == FLIP_X and TABLE["sim"].alignment == "meta/lap.json"
    assert TABLE["libero"].gripper_state.transform == (25.0, 0.0)


def test_params_entries_by_name_and_inline_validate_and_resolve(repo_root):
    inline = {**FRANKA, "embodiment": "other"}
    raw = _params(
        repo_root,
        entries={"franka_flat": FRANKA},
        mixtures={
            "sim": [{"name": "sim", "path": "data/sim", "entry": "sim"}],
            "mine": [
                {"name": "franka_flat", "path": "data/raw/franka", "entry": "franka_flat"},
                {"name": "inline_one", "path": "data/raw/other", "entry": inline},
            ],
        },
        mixture="mine",
    )
    params = config.validate_params(raw)
    by_name, written = (params.data.entry_for(s) for s in params.data.sources)
    assert by_name is params.data.entries["franka_flat"] and by_name.pose.rot == (3, 7)  # rot defaults after pos
    assert written.name == "inline_one" and written.embodiment == "other"
    assert params.data.entry_for(params.data.mixtures["sim"][0]) is TABLE["sim"]
    # Overrides (dvc exp run -S, lap --set) dump and re-validate the whole section: entries survive.
    again = config.apply_overrides(params, ["data.mixture=sim"])
    assert again.data.entries == params.data.entries and again.data.mixture == "sim"
    assert get_entry("franka_flat", params.data.entries) is by_name


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"mixtures": {"m": [{"name": "a", "path": "x", "entry": "nope"}]}, "mixture": "m"},
         r"data.mixtures.m\[0\].entry: \(a\) no standardization entry 'nope'; known: austin"),
        ({"entries": {"droid": FRANKA}}, r"entries \['droid'\] have the names of built-in entries"),
        ({"entries": {"x": {**FRANKA, "pose": {"key": "s", "rotation": "quat", "rot": [3, 6]}}}},
         r"data.entries.x.pose: .*rot: quat needs 4 columns, got \[3, 6\]"),
        ({"entries": {"x": {**FRANKA, "gripper": {"key": "s", "open": 1.0}}}},
         r"data.entries.x.gripper: .*give both `open` and `closed`"),
        ({"entries": {"x": {**FRANKA, "base_axes": ["-y", "x", "x"]}}},
         r"data.entries.x: .*base_axes: expected a proper rotation"),
        ({"entries": {"x": {**FRANKA, "base_axes": ["-y", "x", "w"]}}}, r"axis 'w': expected x, y or z"),
        ({"entries": {"x": {**FRANKA, "kinematics": {"model": "a.urdf", "keys": "q", "ee_body": "t"}}}},
         r"x: give exactly one of pose .* and kinematics"),
        ({"entries": {"x": {**FRANKA, "camera": "c"}}}, r"data.entries.x.camera: unknown key"),
        ({"entries": {"x": {**FRANKA, "name": "y"}}}, r"entry 'x' has name 'y'"),
    ],
)  # fmt: skip
def test_bad_entries_are_errors_naming_the_key_path(repo_root, change, message):
    with pytest.raises(config.ConfigError, match=message):
        config.validate_params(_params(repo_root, **change))


def test_finetune_mixture_must_be_a_mixture(repo_root):
    raw = _params(repo_root)
    raw["finetune"]["mixture"] = "mine"
    with pytest.raises(config.ConfigError, match=r"finetune.mixture: 'mine' is not one of data.mixtures"):
        config.validate_params(raw)


def test_signed_axes_by_name():
    assert parse_axes(["-y", "x", "z"]) == ((0.0, -1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    assert axes_names(parse_axes([" +Z", "-x", "y"])) == ["z", "-x", "y"]
    assert axes_names(((0.6, 0.8, 0.0), (-0.8, 0.6, 0.0), (0.0, 0.0, 1.0))) is None


def _episode(index: int) -> RawEpisode:
    T = 4
    state = np.hstack([np.linspace(0, 0.1, T)[:, None] * [1, 0, 0], np.tile([0, 0, 0, 1.0], (T, 1)), np.zeros((T, 1))])
    steps = {"observation.state": state, "observation.images.agentview": np.zeros((T, 2, 2, 3), np.uint8)}
    return RawEpisode(metadata={"task": "reach", "episode_index": index, "fps": 10}, steps=steps, source=f"/d:{index}")


def test_keep_episodes_excludes_without_counting_as_skips():
    entry = DatasetEntry.model_validate({"name": "f", **FRANKA, "keep_episodes": [[0, 1], [3, 5]]})
    counter = SkipCounter()
    kept = [e for i in range(6) for e in standardize_counted(entry, _episode(i), SkipPolicy(), counter)]
    assert [e.episode_id for e in kept] == ["d:0", "d:3", "d:4"]
    assert counter.skipped_episodes == {EXCLUDED: 3} and counter.skip_fraction == 0.0
    counter.check(0.0, "excluded on purpose")  # not a skip: no SkipLimitError
    with pytest.raises(ValueError, match=r"keep_episodes ranges overlap"):
        DatasetEntry.model_validate({"name": "f", **FRANKA, "keep_episodes": [[0, 3], [2, 5]]})
    with pytest.raises(ValueError, match=r"keep_episodes selects LeRobot episode indices"):
        DatasetEntry.model_validate({"name": "f", **FRANKA, "format": "rlds", "keep_episodes": [[0, 3]]})


def test_gripper_open_closed_is_the_affine_map_of_scale_and_offset():
    spec = GripperSpec(key="g", closed=0.08, open=0.0)
    scale, offset = spec.transform
    assert np.isclose(scale * 0.0 + offset, 1.0) and np.isclose(scale * 0.08 + offset, 0.0)
    assert PoseSpec(key="p", rot_key="r", rotation="rot6d").rot == (0, 6)
