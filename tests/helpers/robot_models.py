"""Small robot model files written by the tests (never downloaded): a 6-DoF arm as URDF, with mesh visuals
whose files do not exist (forward kinematics must not need them)."""

from __future__ import annotations

from pathlib import Path

ARM6_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
# (parent link, child link, origin xyz, origin rpy, axis): a UR-like arm, ~0.85 m reach.
_ARM6 = (
    ("base_link", "shoulder", (0.0, 0.0, 0.1), (0.0, 0.0, 0.0), (0, 0, 1)),
    ("shoulder", "upper_arm", (0.0, 0.1, 0.05), (0.0, 0.0, 0.0), (0, 1, 0)),
    ("upper_arm", "forearm", (0.0, -0.08, 0.35), (0.0, 0.0, 0.0), (0, 1, 0)),
    ("forearm", "wrist_1_link", (0.0, 0.0, 0.3), (0.0, 0.0, 0.0), (0, 1, 0)),
    ("wrist_1_link", "wrist_2_link", (0.0, 0.08, 0.05), (0.0, 0.0, 0.3), (0, 0, 1)),
    ("wrist_2_link", "wrist_3_link", (0.0, 0.0, 0.08), (0.2, 0.0, 0.0), (0, 1, 0)),
)
ARM6_TOOL = "tool0"
"""The flange frame: wrist_3_link plus a fixed joint (z along the tool, pointing out of the flange)."""


_INERTIAL = '<inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>'


def _link(name: str, mesh: bool) -> str:
    if not mesh:
        return f'  <link name="{name}"/>'
    visual = f'<visual><geometry><mesh filename="package://arm6/meshes/{name}.stl"/></geometry></visual>'
    return f'  <link name="{name}">{_INERTIAL}{visual}</link>'


def arm6_urdf(prefix: str = "") -> str:
    """The arm's URDF text; `prefix` names a second copy (a bimanual rig's left_/right_ arm)."""
    links = [_link(prefix + "base_link", True)]
    joints = []
    for name, (parent, child, xyz, rpy, axis) in zip(ARM6_JOINTS, _ARM6, strict=True):
        links.append(_link(prefix + child, True))
        joints.append(
            f'  <joint name="{prefix}{name}" type="revolute"><parent link="{prefix}{parent}"/>'
            f'<child link="{prefix}{child}"/><origin xyz="{" ".join(map(str, xyz))}" rpy="{" ".join(map(str, rpy))}"/>'
            f'<axis xyz="{" ".join(map(str, axis))}"/>'
            '<limit lower="-6.28" upper="6.28" effort="10" velocity="3"/></joint>'
        )
    links.append(_link(prefix + ARM6_TOOL, False))
    joints.append(
        f'  <joint name="{prefix}tool_fixed" type="fixed"><parent link="{prefix}wrist_3_link"/>'
        f'<child link="{prefix}{ARM6_TOOL}"/><origin xyz="0 0.08 0" rpy="-1.5707963267948966 0 0"/></joint>'
    )
    return f'<?xml version="1.0"?>\n<robot name="{prefix}arm6">\n' + "\n".join(links + joints) + "\n</robot>\n"


def write_arm6(path: Path, prefix: str = "") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(arm6_urdf(prefix))
    return path


SO101_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll")
"""The arm joints of an SO-101-like 5-DoF arm (its sixth joint, `gripper`, opens the jaw and is not IK's)."""
SO101_TOOL = "gripper_frame"
"""A fixed frame between the jaws: the tool point the policy moves."""
# (name, parent link, child link, origin xyz, axis, lower, upper): ~0.35 m reach, SO-101-like ranges (rad).
_SO101 = (
    ("shoulder_pan", "base", "shoulder", (0.0, 0.0, 0.06), (0, 0, 1), -1.92, 1.92),
    ("shoulder_lift", "shoulder", "upper_arm", (0.0, 0.0, 0.05), (0, 1, 0), -1.75, 1.75),
    ("elbow_flex", "upper_arm", "lower_arm", (0.03, 0.0, 0.11), (0, 1, 0), -1.69, 1.69),
    ("wrist_flex", "lower_arm", "wrist", (0.13, 0.0, 0.0), (0, 1, 0), -1.66, 1.66),
    ("wrist_roll", "wrist", "gripper_link", (0.05, 0.0, 0.0), (1, 0, 0), -2.74, 2.84),
    ("gripper", "gripper_link", "jaw", (0.02, 0.0, -0.02), (0, 1, 0), -0.17, 1.75),
)


def so101_urdf(mounted: bool = False) -> str:
    """An SO-101-like arm as URDF (mesh visuals whose files do not exist), with a fixed tool frame. mounted: its
    base sits on a `table` link, shifted and turned, so the base frame is not the world frame."""
    links = [_link("base", True)] + [_link(child, True) for _, _, child, *_ in _SO101]
    if mounted:
        links.insert(0, _link("table", False))
    joints = [
        f'  <joint name="{name}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{" ".join(map(str, xyz))}" rpy="0 0 0"/><axis xyz="{" ".join(map(str, axis))}"/>'
        f'<limit lower="{lo}" upper="{hi}" effort="3" velocity="5"/></joint>'
        for name, parent, child, xyz, axis, lo, hi in _SO101
    ]
    if mounted:
        joints.insert(0, '  <joint name="mount" type="fixed"><parent link="table"/><child link="base"/>'
                         '<origin xyz="0.3 -0.2 0.75" rpy="0.1 -0.2 2.0"/></joint>')  # fmt: skip
    links.append(_link(SO101_TOOL, False))
    joints.append(
        f'  <joint name="gripper_frame_joint" type="fixed"><parent link="gripper_link"/><child link="{SO101_TOOL}"/>'
        '<origin xyz="0.07 0 0" rpy="0 0 0"/></joint>'
    )
    return '<?xml version="1.0"?>\n<robot name="so101_like">\n' + "\n".join(links + joints) + "\n</robot>\n"


def write_so101(path: Path, mounted: bool = False) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(so101_urdf(mounted))
    return path
