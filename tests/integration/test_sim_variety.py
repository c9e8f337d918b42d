"""sim.variety in the simulator: episodes drawn with variety carry different grippers, wrist camera poses, link
colours and mount heights, and the dataset's meta/episodes/ says which (checked against the compiled model); the
camera and colour draws change the images only; variety off records the nominal robot and its values; `lap inspect`
shows it."""

from __future__ import annotations

import json
import shutil

import mujoco
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from lap.data.errors import DatasetError
from lap.data.readers.lerobot import LeRobotDataset
from lap.data.readers.variety import ACTION_CONVENTION, episode_variety
from lap.language_action.geometry import quat_to_matrix
from lap.sim.config import VarietyConfig
from lap.sim.embodiments import get_embodiment
from lap.sim.tasks import get_task

pytestmark = pytest.mark.sim

VARIETY = VarietyConfig(
    grippers={"panda": ("PandaGripper", "RethinkGripper", "Robotiq140Gripper")},
    camera_offset_m=0.01,
    camera_tilt_deg=5.0,
    link_colours=True,
    mount_height_m=0.03,
)
SIZE = 16


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    from lap.sim.recorder import record_block

    out = tmp_path_factory.mktemp("variety")
    panda, lift = get_embodiment("panda"), get_task("lift")
    # seed 1 draws a different gripper for each of the first three attempts
    record_block(panda, lift, out / "on", num_episodes=3, held_out=False, image_size=SIZE, seed=1, variety=VARIETY)
    record_block(panda, lift, out / "off", num_episodes=1, held_out=False, image_size=SIZE, seed=1)
    return out


def test_variety_on_draws_per_episode_and_the_metadata_is_what_the_model_holds(recorded):
    from lap.sim.recorder import _GripperEnvs
    from lap.sim.variety import draw_variety

    ds = LeRobotDataset(recorded / "on")
    rows = episode_variety(ds)
    seeds = json.loads((recorded / "on/meta/lap.json").read_text())["episode_seeds"]
    assert len({r["gripper"] for r in rows}) == 3
    assert len({tuple(r["wrist_camera_offset_m"]) for r in rows}) == 3
    assert all(r["fps"] == 10 and r["action_convention"] == ACTION_CONVENTION for r in rows)
    panda = get_embodiment("panda")
    envs = _GripperEnvs(panda, get_task("lift"), image_size=SIZE, fps=10)
    try:
        nominal = envs.get(draw_variety(None, panda, 0))
        cam = nominal._m.camera(panda.wrist_camera.name).id
        pos0, quat0 = nominal._m.cam_pos[cam].copy(), nominal._m.cam_quat[cam].copy()
        nominal.reset(0)
        base0 = nominal.base_pose()[0]
        for row, seed in zip(rows, seeds, strict=True):
            draw = draw_variety(VARIETY, panda, seed)
            assert draw.gripper == row["gripper"] and list(draw.camera_offset_m) == row["wrist_camera_offset_m"]
            env = envs.get(draw)
            m = env._m
            bodies = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or "" for b in range(m.nbody)]
            gripper = env.embodiment.gripper
            assert gripper.model == row["gripper"] and m.joint(f"gripper0_right_{gripper.joint}").id >= 0
            assert any(name.startswith("gripper0_") for name in bodies)
            np.testing.assert_allclose(m.cam_pos[cam] - pos0, row["wrist_camera_offset_m"], atol=1e-12)
            assert np.all(np.abs(row["wrist_camera_offset_m"]) <= 0.01)
            turn = quat_to_matrix(quat0, layout="wxyz").T @ quat_to_matrix(m.cam_quat[cam], layout="wxyz")
            tx, ty = np.radians(row["wrist_camera_tilt_deg"])
            Rx = np.array([[1, 0, 0], [0, np.cos(tx), -np.sin(tx)], [0, np.sin(tx), np.cos(tx)]])
            Ry = np.array([[np.cos(ty), 0, np.sin(ty)], [0, 1, 0], [-np.sin(ty), 0, np.cos(ty)]])
            np.testing.assert_allclose(turn, Rx @ Ry, atol=1e-6)
            np.testing.assert_allclose(env.link_rgba_mean(), row["link_rgba_mean"], atol=1e-6)
            assert row["link_colour_seed"] is not None
            env.reset(seed)  # the base moves at the next forward pass
            np.testing.assert_allclose(env.base_pose()[0] - base0, [0.0, 0.0, row["mount_height_m"]], atol=1e-12)
            assert 0 < abs(row["mount_height_m"]) <= 0.03
    finally:
        envs.close()
    side = json.loads((recorded / "on/meta/lap.json").read_text())
    assert side["variety"]["camera_offset_m"] == 0.01 and side["gripper"] == "PandaGripper"


def test_variety_off_records_the_nominal_robot(recorded):
    (row,) = episode_variety(LeRobotDataset(recorded / "off"))
    assert row["gripper"] == "PandaGripper" and row["link_colour_seed"] is None
    assert row["wrist_camera_offset_m"] == [0.0] * 3 and row["wrist_camera_tilt_deg"] == [0.0] * 2
    assert row["mount_height_m"] == 0.0
    side = json.loads((recorded / "off/meta/lap.json").read_text())
    assert side["variety"] == VarietyConfig().model_dump(mode="json") and side["fps"] == 10


def test_camera_and_colour_draws_change_the_images_only_and_nominal_restores_the_model():
    from lap.sim.env import SimEnv
    from lap.sim.recorder import record_episode

    with SimEnv(get_embodiment("panda"), get_task("lift"), image_size=SIZE) as env:
        plain, _, _ = record_episode(env, 5)
        env.apply_variety((0.01, -0.01, 0.005), (4.0, -3.0), 123)
        varied, _, _ = record_episode(env, 5)
        env.apply_variety()
        again, _, _ = record_episode(env, 5)
    for key in plain:
        np.testing.assert_array_equal(plain[key], again[key], err_msg=key)
        if "images" in key:
            assert not np.array_equal(plain[key], varied[key]), key
        else:  # the expert plans from the privileged state: the camera and colours do not move the arm
            np.testing.assert_array_equal(plain[key], varied[key], err_msg=key)


def test_inspect_shows_the_variety(recorded):
    from lap.cli import main

    result = CliRunner().invoke(main, ["inspect", str(recorded / "on")])
    assert result.exit_code == 0, result.output
    lines = {line.split()[0]: line for line in result.output.splitlines() if line.startswith("    ") and line.split()}
    assert "training variety (3 episodes" in result.output
    for model in VARIETY.grippers["panda"]:
        assert f"{model} x1" in lines["gripper"]
    rows = episode_variety(LeRobotDataset(recorded / "on"))
    lo = min(r["wrist_camera_offset_m"][0] for r in rows)
    assert f"x [{lo:+.4f}," in result.output and "jittered x3" in result.output
    mount = [r["mount_height_m"] for r in rows]
    assert f"mount height change    [{min(mount):+.4f}, {max(mount):+.4f}] m" in result.output
    assert f"{ACTION_CONVENTION} x3" in result.output


def test_a_bad_variety_value_is_an_error_naming_file_episode_and_field(recorded, tmp_path):
    copy = tmp_path / "bad"
    shutil.copytree(recorded / "on", copy)
    path = copy / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    i = table.column_names.index("lap/fps")
    pq.write_table(table.set_column(i, "lap/fps", pa.array([10, -1, 10])), path)
    with pytest.raises(DatasetError, match=r"meta/episodes: episode 1: field 'lap/fps': expected a positive integer"):
        episode_variety(LeRobotDataset(copy))
