"""sim.variety: off by default, and the validator refuses what would leak a held-out robot into training (its
gripper), an arm that is not trained on, and grippers the catalogue lacks, naming the key path."""

from __future__ import annotations

import pytest

from lap import config
from lap.sim.config import SimConfig, VarietyConfig
from lap.sim.embodiments import GRIPPERS, get_embodiment


def _params(**variety) -> config.Params:
    return config.validate_params({"sim": {"variety": variety}})


def test_default_is_off_and_every_field_at_its_none_value():
    v = SimConfig().variety
    assert v == VarietyConfig() and not v.enabled
    assert v.grippers == {} and v.camera_offset_m == 0 and v.camera_tilt_deg == 0 and v.link_colours is False
    assert config.load_params("params.yaml").sim.variety == VarietyConfig()  # params.yaml spells the default


def test_a_valid_variety_validates_and_is_on():
    v = _params(grippers={"panda": ["PandaGripper", "RethinkGripper"]}, camera_offset_m=0.01).sim.variety
    assert v.enabled and v.grippers == {"panda": ("PandaGripper", "RethinkGripper")}
    assert VarietyConfig(link_colours=True).enabled and VarietyConfig(camera_tilt_deg=3).enabled


def test_a_held_out_robots_gripper_is_refused_naming_the_key_and_the_robot():
    assert get_embodiment("ur5e").gripper.model == "Robotiq85Gripper"
    with pytest.raises(config.ConfigError) as info:
        _params(grippers={"panda": ["PandaGripper", "Robotiq85Gripper"]})
    message = str(info.value)
    assert (
        "sim.variety.grippers.panda" in message and "Robotiq85Gripper" in message and "['ur5e', 'kinova3']" in message
    )


def test_unknown_gripper_untrained_arm_and_empty_list_are_refused():
    with pytest.raises(config.ConfigError, match=r"sim.variety.grippers.panda: .*unknown gripper 'Nope'"):
        _params(grippers={"panda": ["Nope"]})
    with pytest.raises(config.ConfigError, match=r"sim.variety.grippers.ur5e: 'ur5e' is not a training embodiment"):
        _params(grippers={"ur5e": ["PandaGripper"]})
    with pytest.raises(config.ConfigError, match=r"sim.variety.grippers.sawyer: expected at least one gripper"):
        _params(grippers={"sawyer": []})
    with pytest.raises(config.ConfigError, match=r"sim.variety.camera_offset_m"):
        _params(camera_offset_m=-0.01)
    with pytest.raises(config.ConfigError, match=r"sim.variety.camera_tilt_deg"):
        _params(camera_tilt_deg=90)


def test_a_gripper_no_held_out_robot_carries_is_allowed_once_that_robot_is_trained_on():
    sim = {"held_out_embodiments": ["xarm7"], "variety": {"grippers": {"panda": ["Robotiq85Gripper"]}}}
    assert config.validate_params({"sim": sim}).sim.variety.grippers["panda"] == ("Robotiq85Gripper",)
    assert set(GRIPPERS) >= {"PandaGripper", "RethinkGripper", "Robotiq85Gripper", "Robotiq140Gripper"}


def test_the_stage_gives_the_variety_to_the_training_arms_blocks_only():
    from pipelines.sim import list_jobs

    sim = config.validate_params({"sim": {"variety": {"camera_tilt_deg": 3.0}}}).sim
    jobs = list_jobs(sim)
    assert {j.embodiment for j in jobs if j.variety} == set(sim.training_embodiments)
    assert all(j.variety is None for j in jobs if j.held_out)
    assert VarietyConfig(**next(j.variety for j in jobs if j.variety)) == sim.variety
