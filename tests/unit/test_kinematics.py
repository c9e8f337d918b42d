"""Forward kinematics from model files: by hand, against mujoco.mj_kinematics, through a standardization entry
(units, joint order, signs, offsets), and the errors a wrong model or entry gets."""

from __future__ import annotations

import numpy as np
import pytest

from lap.data.entry import DatasetEntry, GripperSpec, KinematicsSpec, PoseSpec
from lap.data.readers.kinematics import KinematicsError, build_chain, chain_for, load_model, model_positions
from lap.data.readers.raw import RawEpisode
from lap.data.readers.standardize import EpisodeError, standardize_episode
from lap.language_action.geometry import euler_to_matrix, quat_to_matrix
from tests.helpers.robot_models import ARM6_JOINTS, ARM6_TOOL, write_arm6

mujoco = pytest.importorskip("mujoco")

# Off-centre anchors, a reference position (qpos0), a slide, two hinges in one body, rotated bodies and site.
MJCF = """<mujoco>
  <compiler boundmass="0.001" boundinertia="0.000001"/>
  <worldbody>
    <body name="stand" pos="0.3 0 0.2" quat="0.9238795 0 0 0.3826834">
      <body name="base" pos="0 0 0.1">
        <body name="l1" pos="0 0 0.2"><joint name="j1" type="hinge" axis="0 0 1" pos="0.05 0 0" ref="0.3"/>
          <body name="l2" pos="0.3 0 0" euler="0.1 0.2 0.3"><joint name="j2" type="slide" axis="1 1 0"/>
            <body name="l3" pos="0 0.2 0"><joint name="j3" type="hinge" axis="0 1 0" pos="0 0 0.1"/>
              <joint name="j4" type="hinge" axis="1 0 0"/>
              <site name="tip" pos="0.1 0.02 -0.05" quat="0.7071068 0.7071068 0 0"/>
              <body name="finger"><joint name="f" type="slide" axis="0 1 0"/></body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    root = tmp_path_factory.mktemp("models")
    (root / "chain.xml").write_text(MJCF)
    return {"mjcf": root / "chain.xml", "urdf": write_arm6(root / "arm6.urdf")}


def _mujoco_pose(path, joints, q, ee_site=None, ee_body=None, base="base"):
    """The same pose from MuJoCo itself, one step at a time (a URDF through load_model: MuJoCo's own URDF import
    would fuse the fixed tool link into its parent)."""
    m = mujoco.MjModel.from_xml_path(str(path)) if path.suffix == ".xml" else load_model(path)
    d = mujoco.MjData(m)
    out_p, out_R = [], []
    for q_t in q:
        for name, value in zip(joints, q_t, strict=True):
            d.qpos[m.joint(name).qposadr[0]] = value
        mujoco.mj_kinematics(m, d)
        b = m.body(base).id
        if ee_site:
            wp, wR = d.site_xpos[m.site(ee_site).id], d.site_xmat[m.site(ee_site).id].reshape(3, 3)
        else:
            wp, wR = d.xpos[m.body(ee_body).id], d.xmat[m.body(ee_body).id].reshape(3, 3)
        bp, bR = d.xpos[b], d.xmat[b].reshape(3, 3)
        out_p.append(bR.T @ (wp - bp))
        out_R.append(bR.T @ wR)
    return np.array(out_p), np.array(out_R)


def test_one_hinge_by_hand(tmp_path):
    path = tmp_path / "one.xml"
    path.write_text(
        '<mujoco><worldbody><body name="b"><body name="arm" pos="0 0 0.5"><joint name="j" axis="0 0 1"/>'
        '<site name="s" pos="1 0 0"/></body></body></worldbody></mujoco>'
    )
    chain = build_chain(load_model(path), KinematicsSpec(model=str(path), keys=("q",), ee_site="s"))
    assert chain.base == "b" and [j.name for j in chain.joints] == ["j"]
    p, R = chain.forward(np.array([[0.0], [np.pi / 2]]))
    np.testing.assert_allclose(p, [[1, 0, 0.5], [0, 1, 0.5]], atol=1e-12)
    np.testing.assert_allclose(R[1], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)


@pytest.mark.parametrize("which", ["mjcf", "urdf"])
def test_vectorized_chain_equals_mujoco(models, which):
    if which == "mjcf":
        spec = KinematicsSpec(model=str(models["mjcf"]), keys=("q",), ee_site="tip", base_body="base")
        joints, site, body, base = ("j1", "j2", "j3", "j4"), "tip", None, "base"
    else:
        spec = KinematicsSpec(model=str(models["urdf"]), keys=("q",), ee_body=ARM6_TOOL)
        joints, site, body, base = ARM6_JOINTS, None, ARM6_TOOL, "base_link"
    chain = chain_for(spec)
    assert tuple(j.name for j in chain.joints) == joints and chain.base == base
    q = np.random.default_rng(0).uniform(-2.5, 2.5, (64, len(joints)))
    p, R = chain.forward(q)
    p_ref, R_ref = _mujoco_pose(models[which], joints, q, site, body, base)
    np.testing.assert_allclose(p, p_ref, atol=1e-12)
    np.testing.assert_allclose(R, R_ref, atol=1e-12)


def _entry(model, arm=None, **kinematics) -> DatasetEntry:
    return DatasetEntry(
        arm=arm,
        name="arm6_test",
        format="lerobot",
        embodiment="arm6",
        primary_image=("observation.images.front",),
        kinematics=KinematicsSpec(model=str(model), keys=("observation.state",), ee_body=ARM6_TOOL, **kinematics),
        gripper=GripperSpec(key="observation.state", index=-1, closed=0.0, open=0.04),
        instruction_keys=("task",),
    )


def _raw(state, names=None):
    T = len(state)
    steps = {"observation.state": state, "observation.images.front": np.zeros((T, 4, 4, 3), np.uint8)}
    metadata = {"task": "reach", "episode_index": 0, "fps": 10}
    if names is not None:
        metadata["feature_names"] = {"observation.state": names}
    return RawEpisode(metadata=metadata, steps=steps, source="/data/arm6:0")


def test_entry_units_joint_order_signs_and_offsets(models):
    rng = np.random.default_rng(1)
    q = rng.uniform(-1.5, 1.5, (12, 6))
    gripper = np.linspace(0.0, 0.04, 12)[:, None]
    plain = standardize_episode(_entry(models["urdf"], columns=(0, 6)), _raw(np.hstack([q, gripper])))
    p_ref, R_ref = chain_for(KinematicsSpec(model=str(models["urdf"]), keys=("q",), ee_body=ARM6_TOOL)).forward(q)
    np.testing.assert_allclose(plain.ee_pos, p_ref, atol=1e-12)
    np.testing.assert_allclose(plain.gripper, np.linspace(0, 1, 12), atol=1e-12)
    # The same motion stored in degrees, in another joint order, two joints mirrored and one zero moved.
    order = [3, 0, 5, 1, 2, 4]
    sign = np.array([1.0, -1.0, 1.0, 1.0, -1.0, 1.0])
    offset = np.array([0.0, 0.0, 0.2, 0.0, 0.0, 0.0])
    stored = np.degrees((q[:, order] - offset) * sign)
    entry = _entry(
        models["urdf"], columns=(0, 6), joints=tuple(ARM6_JOINTS[i] for i in order), unit="deg",
        sign=tuple(sign), offset=tuple(offset),
    )  # fmt: skip
    moved = standardize_episode(entry, _raw(np.hstack([stored, gripper])))
    np.testing.assert_allclose(moved.ee_pos, p_ref, atol=1e-9)
    np.testing.assert_allclose(moved.ee_rot, R_ref, atol=1e-9)
    chain = chain_for(entry.kinematics)
    np.testing.assert_allclose(model_positions(entry.kinematics, chain, stored), q, atol=1e-12)


def test_tcp_offset_moves_along_the_tool_axis(models):
    q = np.zeros((1, 6))
    flange = chain_for(KinematicsSpec(model=str(models["urdf"]), keys=("q",), ee_body=ARM6_TOOL)).forward(q)
    tcp = chain_for(
        KinematicsSpec(model=str(models["urdf"]), keys=("q",), ee_body=ARM6_TOOL, tcp_offset=(0.0, 0.0, 0.1))
    ).forward(q)
    np.testing.assert_allclose(tcp[0] - flange[0], 0.1 * flange[1][:, :, 2], atol=1e-12)  # 10 cm along tool z
    np.testing.assert_allclose(tcp[1], flange[1])


def test_errors_name_the_file_and_what_is_expected(models, tmp_path):
    urdf = str(models["urdf"])
    with pytest.raises(KinematicsError, match=r"arm6.urdf: no body 'hand'; bodies: world, base_link"):
        chain_for(KinematicsSpec(model=urdf, keys=("q",), ee_body="hand"))
    with pytest.raises(KinematicsError, match=r"base body 'tool0' is not above the end effector \(forearm <- "):
        chain_for(KinematicsSpec(model=urdf, keys=("q",), ee_body="forearm", base_body="tool0"))
    with pytest.raises(KinematicsError, match=r"missing \['wrist_3'\], not in the chain \['gripper'\]"):
        spec = KinematicsSpec(model=urdf, keys=("q",), ee_body=ARM6_TOOL, joints=(*ARM6_JOINTS[:5], "gripper"))
        model_positions(spec, chain_for(spec), np.zeros((1, 6)))
    with pytest.raises(KinematicsError, match=r"nope.urdf: no such model file"):
        chain_for(KinematicsSpec(model=str(tmp_path / "nope.urdf"), keys=("q",), ee_body="x"))
    free = tmp_path / "free.xml"
    free.write_text('<mujoco><worldbody><body name="b"><freejoint/><site name="s"/></body></worldbody></mujoco>')
    with pytest.raises(KinematicsError, match=r"is a free or ball joint"):
        chain_for(KinematicsSpec(model=str(free), keys=("q",), ee_site="s"))
    with pytest.raises(ValueError, match=r"exactly one of ee_site and ee_body"):
        KinematicsSpec(model=urdf, keys=("q",))
    with pytest.raises(ValueError, match=r"joint counts disagree"):
        KinematicsSpec(model=urdf, keys=("q",), ee_body=ARM6_TOOL, columns=(0, 6), sign=(1.0, -1.0))
    # Seven columns for a six-joint chain: the episode error names both counts and the joints.
    with pytest.raises(EpisodeError, match=r"7 joint columns, but .*arm6.urdf has 6 joints from 'base_link' to 'tool0"):
        standardize_episode(_entry(models["urdf"]), _raw(np.zeros((3, 7))))


def test_two_arm_features_need_an_arm_and_only_its_columns(models):
    names = [f"{side}_{j}" for side in ("left", "right") for j in (*ARM6_JOINTS, "gripper")]
    state = np.zeros((4, 14))
    with pytest.raises(EpisodeError, match=r"observation.state holds the columns of 2 arms \(left, right: left_"):
        standardize_episode(_entry(models["urdf"], columns=(0, 6)), _raw(state, names))
    right = _entry(models["urdf"], arm="right", columns=(7, 13))
    with pytest.raises(EpisodeError, match=r"reads arm 'right', but columns \['7 left_shoulder_pan', '8 left_should"):
        standardize_episode(right, _raw(state, names[7:] + names[:7]))
    ep = standardize_episode(right, _raw(state, names))
    np.testing.assert_allclose(ep.ee_pos, chain_for(right.kinematics).forward(np.zeros((4, 6)))[0])


def test_quaternion_layouts_and_units_of_stored_poses():
    R = euler_to_matrix(np.array([[0.1, -0.4, 1.2], [2.0, 0.3, -0.2]]))
    wxyz = np.array([[0.5, 0.5, 0.5, 0.5], [0.0, 1.0, 0.0, 0.0]])
    for rotation, fields, stored, expected in (
        ("euler", {"angle_unit": "deg"}, np.degrees([[0.1, -0.4, 1.2], [2.0, 0.3, -0.2]]), R),
        ("rot6d", {}, np.concatenate([R[:, :, 0], R[:, :, 1]], -1), R),
        ("rot6d_rows", {}, np.concatenate([R[:, 0], R[:, 1]], -1), R),
        ("quat", {"quat_layout": "wxyz"}, wxyz, quat_to_matrix(wxyz, "wxyz")),
    ):
        spec = PoseSpec(key="s", rotation=rotation, pos_unit="mm", **fields)
        entry = DatasetEntry(
            name="t", format="lerobot", embodiment="e", primary_image=("img",), pose=spec,
            gripper=GripperSpec(key="s", index=0), instruction_keys=("task",),
        )  # fmt: skip
        state = np.hstack([[[100.0, 200.0, 300.0], [0.0, 0.0, 10.0]], stored])
        steps = {"s": state, "img": np.zeros((2, 2, 2, 3), np.uint8)}
        raw = RawEpisode(metadata={"task": "t", "fps": 5}, steps=steps, source="/d:0")
        ep = standardize_episode(entry, raw, with_images=False)
        np.testing.assert_allclose(ep.ee_pos, [[0.1, 0.2, 0.3], [0, 0, 0.01]], atol=1e-12)
        np.testing.assert_allclose(ep.ee_rot, expected, atol=1e-9, err_msg=rotation)
