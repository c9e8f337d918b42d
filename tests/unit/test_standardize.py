"""Per-dataset standardization: each table entry turns its dataset's own layout into the same canonical
motion, gripper and language-actions; iteration over real on-disk sources counts every skip."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lap.data.readers.lerobot import FeatureSpec
from lap.data.readers.raw import RawEpisode
from lap.data.readers.sources import SkipCounter, SkipLimitError, SkipPolicy
from lap.data.readers.standardize import EpisodeError, iter_episodes, primary_image_key, rel2abs, standardize_counted
from lap.data.table import OXE_MIXTURE, TABLE
from lap.data.writers import rlds as w
from lap.data.writers.lerobot import LeRobotWriter
from lap.language_action.geometry import make_pose
from lap.language_action.text import describe_motion
from tests.helpers import std_layouts as L

# The reference rotates these wrist cameras by 180 degrees (`datasets/registry.py`, rotation_applied).
WRIST_ROTATED = {
    "droid", "droid_lerobot", "furniture_bench_dataset_converted_externally_to_rlds", "berkeley_fanuc_manipulation",
    "berkeley_autolab_ur5", "fmb",
}  # fmt: skip


# Control frequencies the reference uses (lap-reference-code.md section 5.2); sim: its info.json.
FPS = {
    "fractal20220817_data": 3, "bridge_v2_oxe": 5, "bc_z": 30, "taco_play": 15, "jaco_play": 10,
    "furniture_bench_dataset_converted_externally_to_rlds": 10, "utaustin_mutex": 20, "berkeley_fanuc_manipulation": 10,
    "fmb": 10, "berkeley_autolab_ur5": 5, "austin_buds_dataset_converted_externally_to_rlds": 20,
    "austin_sailor_dataset_converted_externally_to_rlds": 20, "austin_sirius_dataset_converted_externally_to_rlds": 20,
    "viola": 20, "droid": 15, "droid_lerobot": 15, "molmoact_dataset": 15, "libero": 15, "sim": 20,
}  # fmt: skip


def _standardize(name: str, raw: RawEpisode, policy: SkipPolicy | None = None):
    counter = SkipCounter()
    episodes = list(standardize_counted(TABLE[name], raw, policy or SkipPolicy(), counter))
    return episodes, counter


def _text(ep, frame="base"):
    start, end = make_pose(ep.ee_pos[0], ep.ee_rot[0]), make_pose(ep.ee_pos[-1], ep.ee_rot[-1])
    return describe_motion(start, end, ep.gripper[-1], frame=frame, alignment=ep.alignment)


def test_every_table_entry_has_a_layout_test():
    assert set(L.BUILDERS) == set(TABLE)
    assert len(OXE_MIXTURE) == 15 and set(OXE_MIXTURE) <= set(TABLE)


@pytest.mark.parametrize("name", sorted(L.BUILDERS))
def test_entry_standardizes_its_layout_to_the_canonical_motion(name):
    entry = TABLE[name]
    (ep,), counter = _standardize(name, L.BUILDERS[name]())
    assert counter.episodes_kept == 1 and not counter.skipped_episodes
    np.testing.assert_allclose(ep.ee_pos, L.POS, atol=1e-6)
    np.testing.assert_allclose(ep.ee_rot, L.ROT.as_matrix(), atol=1e-6)
    np.testing.assert_array_equal(ep.gripper, L.GRIPPER)
    if entry.gripper_state is not None:
        np.testing.assert_allclose(ep.gripper_state, L.GRIPPER, atol=1e-6)
    assert _text(ep) == L.EXPECTED_BASE
    assert _text(ep, "end_effector") == L.EXPECTED_EE.get(name, L.EXPECTED_BASE)
    assert ep.dataset == name and ep.fps == FPS[name] and ep.instruction
    if name not in ("droid", "droid_lerobot"):  # one of two exterior cameras: tested below
        assert (ep.image_primary == 10).all()
    if entry.wrist_image is not None:
        marker = (-1, -1) if name in WRIST_ROTATED else (0, 0)
        assert (ep.image_wrist[:, marker[0], marker[1]] == 255).all() and ep.image_wrist.sum() == 255 * 3 * L.T
    else:
        assert ep.image_wrist is None


def test_instructions_follow_the_key_order_and_fallbacks():
    (ep,), _ = _standardize("droid", L.droid())
    assert ep.instruction == "put the marker in the cup" and ep.instructions == ("place the marker into the mug",)
    (ep,), _ = _standardize(
        "austin_buds_dataset_converted_externally_to_rlds", L.austin_buds_dataset_converted_externally_to_rlds()
    )
    assert ep.instruction == "Do something useful."
    (ep,), _ = _standardize("sim", L.sim())
    assert (ep.embodiment, ep.instruction, ep.metadata["task"]) == ("panda", "pick up the red cube", "lift")


def test_droid_picks_one_exterior_camera_per_episode_deterministically():
    raw = L.droid()
    key = primary_image_key(TABLE["droid"], raw)
    (ep,), _ = _standardize("droid", raw)
    np.testing.assert_array_equal(ep.image_primary, raw.steps[key])
    picks = {
        primary_image_key(TABLE["droid"], RawEpisode(metadata={}, steps={}, source=f"/x/s:{i}")) for i in range(40)
    }
    assert picks == set(TABLE["droid"].primary_image)


def test_rel2abs_by_hand():
    np.testing.assert_array_equal(rel2abs(np.array([0, 0, 1, 0, -1, 0.0])), [1, 1, 0, 0, 1, 1])
    np.testing.assert_array_equal(rel2abs(np.array([0, -1, 0, 1.0])), [0, 1, 1, 0])  # opening first: it was closed
    np.testing.assert_array_equal(rel2abs(np.zeros(3)), [1, 1, 1])


def test_bad_values_are_errors_naming_dataset_episode_and_key():
    raw = L.fractal20220817_data()
    raw.steps["observation/base_pose_tool_reached"][2, 1] = np.nan
    with pytest.raises(
        EpisodeError, match=r"fractal20220817_data episode .*:0: observation/base_pose_tool_reached.*\[2, 1\]"
    ):
        _standardize("fractal20220817_data", raw)
    episodes, counter = _standardize("fractal20220817_data", raw, SkipPolicy(skip_invalid=True, max_skip_fraction=1))
    assert not episodes and counter.skipped_episodes == {"invalid": 1}
    raw = L.fractal20220817_data()
    raw.steps["observation/base_pose_tool_reached"][:, 3:] *= 1.5
    with pytest.raises(EpisodeError, match=r"expected a unit quaternion"):
        _standardize("fractal20220817_data", raw)
    raw = L.fractal20220817_data()
    del raw.steps["action/gripper_closedness_action"]
    with pytest.raises(EpisodeError, match=r"missing key 'action/gripper_closedness_action' .*has \["):
        _standardize("fractal20220817_data", raw)
    raw = L.sim()
    raw.metadata["lap"]["alignment"] = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]
    with pytest.raises(EpisodeError, match=r"sim episode /data/sim:0: alignment.*expected a rotation matrix"):
        _standardize("sim", raw)


def test_skips_are_counted_by_reason():
    policy = SkipPolicy()
    counter = SkipCounter()
    empty = L.droid()
    for key in ("language_instruction", "language_instruction_2", "language_instruction_3"):
        empty.steps[key] = L.texts(" ")
    failed = L.droid()
    failed.metadata["episode_metadata/file_path"] = failed.metadata["episode_metadata/file_path"].replace(
        "success", "failure"
    )
    zero = RawEpisode(metadata=empty.metadata, steps={k: v[:0] for k, v in empty.steps.items()}, source="/x/z:0")
    for raw in (L.droid(), empty, failed, zero):
        list(standardize_counted(TABLE["droid"], raw, policy, counter))
    assert counter.skipped_episodes == {"no_instruction": 1, "not_successful": 1, "zero_length": 1}
    assert (counter.episodes_seen, counter.episodes_kept, counter.steps_seen, counter.steps_kept) == (4, 1, 18, 6)
    with pytest.raises(SkipLimitError, match=r"skipped 3 of 4 episodes .*no_instruction"):
        counter.check(0.5, "droid")
    kept, _ = _standardize("droid", failed, SkipPolicy(success_only=False))
    assert len(kept) == 1


def test_dropped_first_steps_are_counted():
    (ep,), counter = _standardize("bridge_v2_oxe", L.bridge_v2_oxe())
    assert (counter.steps_seen, counter.steps_kept, dict(counter.skipped_steps)) == (7, 6, {"first_steps_dropped": 1})


def test_keep_ranges_split_episodes_and_count_the_dropped_steps():
    raw = L.droid()
    key = "--".join(raw.metadata[k] for k in TABLE["droid"].keep_ranges_keys)
    episodes, counter = _standardize("droid", raw, SkipPolicy(keep_ranges={key: [(0, 2), (3, 6)]}))
    assert [len(e) for e in episodes] == [2, 3] and episodes[1].episode_id.endswith("#3-6")
    assert counter.skipped_steps == {"outside_keep_ranges": 1} and not counter.skipped_episodes
    assert counter.steps_seen == counter.steps_kept + sum(counter.skipped_steps.values())  # every step accounted for
    with pytest.raises(ValueError, match="expected disjoint"):
        _standardize("droid", raw, SkipPolicy(keep_ranges={key: [(0, 4), (3, 6)]}))
    episodes, counter = _standardize("droid", raw, SkipPolicy(keep_ranges={}, max_skip_fraction=1))
    assert not episodes and counter.skipped_episodes == {"outside_keep_ranges": 1}


# -- whole sources on disk ----------------------------------------------------------------------------


def _rlds_features(steps: dict, metadata: dict) -> dict:
    def spec(value):
        value = np.asarray(value)
        if value.dtype == object:
            return w.text()
        if value.dtype == np.uint8 and value.ndim == 4:
            return w.image(value.shape[1:], "png")
        return w.tensor(value.shape[1:], str(value.dtype))

    nested: dict = {}
    for key, value in steps.items():
        *parents, leaf = key.split("/")
        node = nested
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = spec(value)

    def build(node):
        return {
            k: w.features_dict(build(v)) if isinstance(v, dict) and "pythonClassName" not in v else v
            for k, v in node.items()
        }

    episode = {"episode_metadata": w.features_dict({k.split("/")[1]: w.text() for k in metadata})} if metadata else None
    return w.rlds_features(build(nested), episode)


def test_iter_episodes_over_an_rlds_source_on_disk(tmp_path):
    raw = L.droid()
    failed = L.droid()
    failed.metadata["episode_metadata/file_path"] = "gs://droid/failure/trajectory.h5"
    features = _rlds_features(raw.steps, raw.metadata)
    shards = [[(raw.metadata, raw.steps), (failed.metadata, failed.steps)], [(raw.metadata, raw.steps)]]
    root = tmp_path / "droid" / "1.0.1"
    w.write_rlds_dataset(root, name="droid", features=features, splits={"train": shards})
    counter = SkipCounter()
    episodes = list(iter_episodes(root, "droid", counter=counter, skip_policy=SkipPolicy(max_skip_fraction=0.5)))
    assert [e.episode_id for e in episodes] == [
        "droid-train.tfrecord-00000-of-00002:0",
        "droid-train.tfrecord-00001-of-00002:0",
    ]
    assert counter.as_dict()["skipped_episodes"] == {"not_successful": 1}
    np.testing.assert_allclose(episodes[1].ee_pos, L.POS, atol=1e-6)
    assert _text(episodes[0]) == L.EXPECTED_BASE
    with pytest.raises(SkipLimitError, match="skipped 1 of 3"):
        list(iter_episodes(root, "droid", skip_policy=SkipPolicy(max_skip_fraction=0.2)))
    poses_only = list(iter_episodes(root, "droid", with_images=False, skip_policy=SkipPolicy(max_skip_fraction=0.5)))
    assert poses_only[0].image_primary is None and len(poses_only) == 2


def _write_sim(root, embodiment: str, alignment, episodes: int = 2):
    raw = L.sim()
    features = {
        "observation.images.primary": FeatureSpec("video", (8, 10, 3)),
        "observation.images.wrist": FeatureSpec("video", (8, 10, 3)),
        "observation.state.ee_pos": FeatureSpec("float64", (3,)),
        "observation.state.ee_quat": FeatureSpec("float64", (4,)),
        "observation.state.gripper": FeatureSpec("float32", (1,)),
        "observation.state.joint_position": FeatureSpec("float32", (7,)),
        "action": FeatureSpec("float32", (7,)),
    }
    with LeRobotWriter(root, fps=20, robot_type=embodiment, features=features) as writer:
        for _ in range(episodes):
            writer.add_episode({k: raw.steps[k] for k in features}, task="pick up the red cube")
    side = {"embodiment": embodiment, "task": "lift", "alignment": alignment, "held_out": embodiment == "ur5e"}
    (root / "meta/lap.json").write_text(json.dumps({**side, "source": "robosuite"}))


def test_iter_episodes_over_simulator_datasets(tmp_path):
    # ur5e's A: 90 degrees about z after the flip (a different wrist mount).
    a_ur5e = [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]
    _write_sim(tmp_path / "sim" / "panda_lift", "panda", L.SIM_ALIGNMENT)
    _write_sim(tmp_path / "sim" / "ur5e_lift", "ur5e", a_ur5e, episodes=1)
    counter = SkipCounter()
    episodes = list(iter_episodes(tmp_path / "sim", "sim", counter=counter))
    assert [(e.episode_id, e.embodiment, e.metadata["held_out"]) for e in episodes] == [
        ("panda_lift:0", "panda", False), ("panda_lift:1", "panda", False), ("ur5e_lift:0", "ur5e", True),
    ]  # fmt: skip
    assert counter.episodes_kept == 3 and counter.steps_kept == 3 * L.T
    for ep in episodes:
        np.testing.assert_allclose(ep.ee_pos, L.POS)
        np.testing.assert_array_equal(ep.gripper, L.GRIPPER)
        assert ep.fps == 20 and _text(ep) == L.EXPECTED_BASE
    assert _text(episodes[2], "end_effector") == L.EXPECTED_EE["berkeley_autolab_ur5"]  # same A as the UR5 entry
    sharded = [[e.episode_id for e in iter_episodes(tmp_path / "sim", "sim", worker=(r, 2))] for r in range(2)]
    assert sharded == [["panda_lift:0", "ur5e_lift:0"], ["panda_lift:1"]]


def test_lap_inspect_prints_schema_instructions_and_language_actions(tmp_path):
    from click.testing import CliRunner

    from lap.cli import main

    _write_sim(tmp_path / "sim" / "panda_lift", "panda", L.SIM_ALIGNMENT)
    result = CliRunner().invoke(main, ["inspect", str(tmp_path / "sim"), "--actions", "2"])
    assert result.exit_code == 0, result.output
    out = result.output
    assert "LeRobot v3.0 dataset" in out and "2 episodes, 12 frames, 20 fps, robot_type panda" in out
    assert "observation.state.ee_quat" in out and "standardization entry: sim" in out and "pick up the red cube" in out
    # 20-step window cut at the episode's last step: the whole motion.
    assert f"base         t=0   {L.EXPECTED_BASE}" in out and f"end_effector t=0   {L.EXPECTED_BASE}" in out
    bad = CliRunner().invoke(main, ["inspect", str(tmp_path / "sim"), "--entry", "nope"])
    assert bad.exit_code == 2 and "no standardization entry 'nope'" in bad.output


def test_nested_lerobot_datasets_keep_distinct_episode_ids(tmp_path):
    # MolmoAct's layout: <subset>/train/ datasets side by side under one source directory.
    _write_sim(tmp_path / "src" / "household" / "train", "panda", L.SIM_ALIGNMENT, episodes=1)
    _write_sim(tmp_path / "src" / "tabletop" / "train", "panda", L.SIM_ALIGNMENT, episodes=1)
    ids = [e.episode_id for e in iter_episodes(tmp_path / "src", "sim", with_images=False)]
    assert ids == ["household/train:0", "tabletop/train:0"]


def test_reference_keep_ranges_keep_the_episode_whole_and_mark_the_kept_steps():
    """language_action.convention: reference (DROID): windows and chunks on the whole trajectory, frames filtered
    afterwards; every step is accounted for, the kept ones in metadata["keep_steps"]."""
    from lap.data.readers.standardize import keep_mask, kept_steps

    raw = L.droid()
    key = "--".join(raw.metadata[k] for k in TABLE["droid"].keep_ranges_keys)
    policy = SkipPolicy(keep_ranges={key: [(0, 2), (3, 6)]}, keep_after_windows=True)
    (ep,), counter = _standardize("droid", raw, policy)
    assert len(ep) == len(raw) and kept_steps(ep) == 5
    assert keep_mask(ep).tolist() == [True, True, False, True, True, True] + [False] * (len(raw) - 6)
    assert counter.steps_kept == 5 and counter.steps_seen == counter.steps_kept + sum(counter.skipped_steps.values())


def test_libero_keeps_its_own_per_step_deltas_for_the_reference_chunks():
    raw = L.libero()
    (ep,), _ = _standardize("libero", raw)
    np.testing.assert_allclose(ep.delta_actions, np.asarray(raw.steps["action"], dtype=np.float64)[:, :6])
