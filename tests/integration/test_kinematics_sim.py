"""The simulator's own recordings come back from their joint positions: forward kinematics of robosuite's
bundled models (arm, gripper and mount composed as the simulator composes them, the grip site being on the
gripper) reproduces the recorded end-effector poses within 1 mm and 0.5 degrees, for two arms.

The recorded pose is read from MuJoCo's site_xpos after robosuite's last physics substep, which integrates
the joints after computing the kinematics: it lags the recorded joint positions by one substep (2 ms at
500 Hz), a few tenths of a millimetre while the arm moves. With the kinematics refreshed the models agree
with the simulator to 1e-9 mm (the second test)."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from lap.data.entry import DatasetEntry, GripperSpec, KinematicsSpec
from lap.data.readers.lerobot import LeRobotDataset
from lap.data.readers.sources import lerobot_raw
from lap.data.readers.standardize import standardize_episode
from lap.language_action.geometry import quat_to_matrix
from lap.sim.embodiments import get_embodiment
from lap.sim.tasks import get_task

pytestmark = pytest.mark.sim
logger = logging.getLogger(__name__)

GRIP_SITE = "gripper0_right_grip_site"


def write_robosuite_model(embodiment: str, path) -> None:
    """The MJCF of one catalog embodiment's robot as robosuite's Robot.load_model builds it: the arm, its
    default mount (base), the catalog's gripper on the arm's hand (lap/sim/embodiments.py)."""
    from robosuite.models.bases import robot_base_factory
    from robosuite.models.grippers import gripper_factory
    from robosuite.models.robots import create_robot
    from robosuite.utils.mjcf_utils import array_to_string

    e = get_embodiment(embodiment)
    robot = create_robot(e.arm, idn=0)
    robot.add_base(base=robot_base_factory(robot.default_base, idn=0))
    robot.update_joints()
    gripper = gripper_factory(e.gripper.model, idn="0_right")
    for offset, attribute in ((robot.gripper_mount_pos_offset, "pos"), (robot.gripper_mount_quat_offset, "quat")):
        if offset.get("right") is not None:
            gripper.worldbody.find("body").attrib[attribute] = array_to_string(offset["right"])
    robot.add_gripper(gripper, robot.eef_name["right"])
    path.write_text(robot.get_xml())


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    from lap.sim.recorder import record_block

    root = tmp_path_factory.mktemp("fk")
    out = {}
    for name in ("panda", "ur5e"):
        record_block(get_embodiment(name), get_task("lift"), root / name, num_episodes=1, held_out=False,
                     image_size=16, seed=3)  # fmt: skip
        write_robosuite_model(name, root / f"{name}.xml")
        out[name] = (root / name, root / f"{name}.xml")
    return out


@pytest.mark.parametrize("arm", ["panda", "ur5e"])
def test_forward_kinematics_recovers_the_recorded_poses(recordings, arm):
    data, model = recordings[arm]
    entry = DatasetEntry(
        name=f"{arm}_joints",
        format="lerobot",
        embodiment=arm,
        primary_image=("observation.images.primary",),
        kinematics=KinematicsSpec(model=str(model), keys=("observation.state.joint_position",), ee_site=GRIP_SITE),
        gripper=GripperSpec(key="action", index=6, scale=-0.5, offset=0.5),
        instruction_keys=("task",),
    )
    ds = LeRobotDataset(data)
    worst_mm, worst_deg, steps = 0.0, 0.0, 0
    for i in range(ds.num_episodes):
        raw = lerobot_raw(ds, i, videos=False)
        ep = standardize_episode(entry, raw, with_images=False)
        recorded_R = quat_to_matrix(raw.steps["observation.state.ee_quat"])
        error_mm = 1000 * np.linalg.norm(ep.ee_pos - raw.steps["observation.state.ee_pos"], axis=-1)
        cos = (np.einsum("tij,tij->t", ep.ee_rot, recorded_R) - 1) / 2
        error_deg = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        worst_mm, worst_deg, steps = max(worst_mm, error_mm.max()), max(worst_deg, error_deg.max()), steps + len(ep)
    logger.info("%s: %d steps, worst position error %.2e mm, rotation %.2e deg", arm, steps, worst_mm, worst_deg)
    assert steps > 30
    assert worst_mm < 1.0 and worst_deg < 0.5


@pytest.mark.parametrize("arm", ["panda", "ur5e"])
def test_composed_model_is_the_simulators_kinematics(recordings, arm):
    from lap.data.readers.kinematics import chain_for
    from lap.sim.env import SimEnv

    _, model = recordings[arm]
    chain = chain_for(KinematicsSpec(model=str(model), keys=("q",), ee_site=GRIP_SITE))
    rng = np.random.default_rng(0)
    with SimEnv(get_embodiment(arm), get_task("lift"), render=False) as env:
        obs = env.reset(11)
        for _ in range(12):
            env.step(obs.ee_pos + rng.uniform(-0.05, 0.05, 3), obs.ee_rot, True)
            env.raw.sim.forward()  # refresh the kinematics after the last substep's integration
            p, R = env.ee_pose()
            fk_p, fk_R = chain.forward(env.joints()[None])
            np.testing.assert_allclose(fk_p[0], p, atol=1e-12)
            np.testing.assert_allclose(fk_R[0], R, atol=1e-12)
