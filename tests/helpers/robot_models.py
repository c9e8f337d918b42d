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
