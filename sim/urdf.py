"""URDF text for one JAKA Zu 5 arm with its tool, generated from the controller's robot model.

No number is typed twice: joint frames, limits and speeds come from `controller.robot_model`,
capsules from `controller.geometry`.
"""

from __future__ import annotations

from controller.geometry import Capsule, link_capsules, segment_axis_rpy
from controller.robot_model import DualArmModel

LINK_NAMES = ["base", "link1", "link2", "link3", "link4", "link5", "link6", "tool"]


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in v)


def _capsule_xml(c: Capsule, rgba: str, material: str) -> str:
    mid, length, rpy = segment_axis_rpy(c.a, c.b)
    geom = f'<capsule radius="{c.radius:.6g}" length="{max(length, 1e-4):.6g}"/>'
    origin = f'<origin xyz="{_fmt(mid)}" rpy="{_fmt(rpy)}"/>'
    return (
        f"<visual>{origin}<geometry>{geom}</geometry>"
        f'<material name="{material}"><color rgba="{rgba}"/></material></visual>'
        f"<collision>{origin}<geometry>{geom}</geometry></collision>"
    )


def arm_urdf(model: DualArmModel, rgba: str = "0.85 0.85 0.88 1") -> str:
    """The URDF of one arm: links named as in LINK_NAMES, joints j1..j6 and a fixed tool joint."""
    caps = link_capsules(model)
    parts = ['<?xml version="1.0"?>', '<robot name="jaka_zu5">']
    inertial = (
        '<inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="1.0"/>'
        '<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>'
    )
    for name, link_caps in zip(LINK_NAMES, caps):
        color = "0.9 0.5 0.1 1" if name == "tool" else rgba
        body = "".join(_capsule_xml(c, color, f"{name}_{k}") for k, c in enumerate(link_caps))
        parts.append(f'<link name="{name}">{inertial}{body}</link>')
    arm = model.arm
    for i, jf in enumerate(arm.joints):
        parts.append(
            f'<joint name="j{i + 1}" type="revolute">'
            f'<parent link="{LINK_NAMES[i]}"/><child link="{LINK_NAMES[i + 1]}"/>'
            f'<origin xyz="{_fmt(jf.xyz)}" rpy="{_fmt(jf.rpy)}"/><axis xyz="0 0 1"/>'
            f'<limit lower="{jf.lower:.9g}" upper="{jf.upper:.9g}" effort="100" '
            f'velocity="{arm.max_joint_speed:.9g}"/></joint>'
        )
    parts.append(
        '<joint name="tool_joint" type="fixed"><parent link="link6"/><child link="tool"/>'
        '<origin xyz="0 0 0" rpy="0 0 0"/></joint>'
    )
    parts.append("</robot>")
    return "\n".join(parts)
