"""The recorder: a short scripted episode written as LeRobot v3.0, read back through lap/data, standardized,
replayed in a fresh simulator, and described as language-actions that match the replayed motion."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lap.config import LanguageActionConfig
from lap.data.readers.lerobot import LeRobotDataset
from lap.data.readers.sources import lerobot_raw
from lap.data.readers.standardize import standardize_episode
from lap.data.table import get_entry
from lap.language_action import motion_to_text, parse_motion, window_motion, window_steps_for
from lap.language_action.geometry import quat_to_matrix
from lap.sim.embodiments import get_embodiment
from lap.sim.tasks import get_task

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    from lap.sim.recorder import record_block

    root = tmp_path_factory.mktemp("sim") / "panda__lift"
    stats = record_block(get_embodiment("panda"), get_task("lift"), root, num_episodes=1, held_out=True, seed=7)
    return root, stats


def test_dataset_layout_and_side_file(recorded):
    root, stats = recorded
    assert stats.episodes == 1 and stats.failures == 0 and stats.attempts == 1
    ds = LeRobotDataset(root)
    assert ds.version == "v3.0" and ds.fps == 10 and ds.robot_type == "panda"
    ep = ds.episode(0)
    T = len(ep["action"])
    assert T == stats.steps > 30
    assert ep["observation.images.primary"].shape == (T, 64, 64, 3)
    assert ep["observation.images.wrist"].shape == (T, 64, 64, 3)
    assert ep["observation.state.ee_pos"].dtype == np.float64 and ep["observation.state.ee_quat"].shape == (T, 4)
    assert ep["observation.state.joint_position"].shape == (T, 7)
    assert ep["observation.state.gripper"].dtype == np.float32
    assert ep["task"] in get_task("lift").instructions
    side = json.loads((root / "meta/lap.json").read_text())
    assert side["embodiment"] == "panda" and side["task"] == "lift" and side["held_out"] is True
    assert side["source"] == "robosuite" and side["seed"] == 7 and len(side["episode_seeds"]) == 1
    assert np.array_equal(side["alignment"], get_embodiment("panda").alignment_matrix)
    assert set(side["cameras"]) == {"primary", "wrist"}
    # The gripper opens during the approach, closes on the cube and the command says so.
    grip, command = ep["observation.state.gripper"][:, 0], ep["action"][:, 6]
    assert grip.max() > 0.95 and 0.2 < grip[-1] < 0.8  # holding a 4 cm cube in 8 cm fingers
    assert command[0] == -1 and command[-1] == 1


def test_standardized_replay_matches_and_language_actions_describe_it(recorded):
    from lap.sim.env import SimEnv

    root, _ = recorded
    ds = LeRobotDataset(root)
    episode = standardize_episode(get_entry("sim"), lerobot_raw(ds, 0))
    assert episode.embodiment == "panda" and episode.metadata["held_out"] is True
    raw = ds.episode(0, videos=False)
    np.testing.assert_allclose(episode.ee_rot, quat_to_matrix(raw["observation.state.ee_quat"]), atol=1e-12)
    assert episode.gripper[0] == 1.0 and episode.gripper[-1] == 0.0  # from the command: 1 = open

    # Replay the recorded commands from the recorded seed: the poses come back (base frame, same controller).
    seed = json.loads((root / "meta/lap.json").read_text())["episode_seeds"][0]
    pos, rot = [], []
    with SimEnv(get_embodiment("panda"), get_task("lift"), render=False) as env:
        obs = env.reset(seed)
        for command in raw["action"]:
            pos.append(obs.ee_pos)
            rot.append(obs.ee_rot)
            env.step_command(command)
            obs = env.observe()
        assert env.success()
    pos, rot = np.array(pos), np.array(rot)
    np.testing.assert_allclose(pos, episode.ee_pos, atol=2e-4)
    np.testing.assert_allclose(rot, episode.ee_rot, atol=2e-3)

    # Language-actions over 1 s windows state the replayed motion, to the text's resolution.
    cfg = LanguageActionConfig()
    n = window_steps_for(episode.fps, cfg)
    texts = motion_to_text(window_motion(episode.ee_pos, episode.ee_rot, episode.gripper, n), cfg)
    end = np.minimum(np.arange(len(pos)) + n, len(pos) - 1)
    replayed_dp = pos[end] - pos
    for t, text in enumerate(texts[:-1]):
        dp, _, grip = parse_motion(text, cfg=cfg)
        np.testing.assert_allclose(dp, replayed_dp[t], atol=0.006, err_msg=f"step {t}: {text!r}")
        assert grip in episode.gripper[t : end[t] + 1], f"step {t}: {text!r} states no command of its window"
    lift_t = int(np.argmax(replayed_dp[:, 2]))  # the window with the most upward motion
    assert "up" in texts[lift_t] and "close gripper" in texts[lift_t]


def test_end_effector_frame_matches_base_frame_at_the_start(recorded):
    root, _ = recorded
    episode = standardize_episode(get_entry("sim"), lerobot_raw(LeRobotDataset(root), 0))
    base = window_motion(episode.ee_pos, episode.ee_rot, episode.gripper, 5)[0]
    ee = window_motion(episode.ee_pos, episode.ee_rot, episode.gripper, 5, "end_effector", episode.alignment)[0]
    # A = nearest axis permutation to R_start^T: the two frames agree up to the start pose's tilt (Panda's
    # start pose is tilted ~7 degrees, plus the joint noise).
    cos = ee[:3] @ base[:3] / (np.linalg.norm(ee[:3]) * np.linalg.norm(base[:3]))
    assert np.linalg.norm(base[:3]) > 0.02 and cos > np.cos(np.radians(15.0))


def test_same_seed_same_episode_and_initial_state():
    from lap.sim.env import SimEnv
    from lap.sim.recorder import record_episode

    with SimEnv(get_embodiment("panda"), get_task("stack"), render=False) as env:
        a, b, c = env.reset(11), env.reset(11), env.reset(12)
        np.testing.assert_array_equal(a.joints, b.joints)
        np.testing.assert_array_equal(a.objects["cube"].pos, b.objects["cube"].pos)
        assert not np.allclose(a.objects["cube"].pos, c.objects["cube"].pos)
    with SimEnv(get_embodiment("sawyer"), get_task("lift")) as env:
        first, text1, ok1 = record_episode(env, 5)
        second, text2, ok2 = record_episode(env, 5)
    assert ok1 and ok2 and text1 == text2
    for key in first:
        np.testing.assert_array_equal(first[key], second[key], err_msg=key)
