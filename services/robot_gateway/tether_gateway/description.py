"""Checks that an EmbodimentDescription is complete and self-consistent.

The server decodes chunks into native joints from this message alone, so a gateway refuses to
start with a description that would make it guess (missing limits, an arm naming an unknown
joint, a camera without a mount).
"""

from __future__ import annotations

import math

from tether_schemas import EmbodimentDescription, EndEffectorType, ModelFormat

from tether_gateway.errors import GatewayError


class DescriptionError(GatewayError):
    """The description is incomplete or inconsistent; the message lists every problem."""

    def __init__(self, problems: list[str]) -> None:
        self.problems = problems
        super().__init__("invalid EmbodimentDescription: " + "; ".join(problems))


def description_problems(desc: EmbodimentDescription) -> list[str]:
    """Every problem found (empty list = valid)."""
    p: list[str] = []
    if not desc.platform:
        p.append("platform is empty")
    if desc.model_format == ModelFormat.MODEL_FORMAT_UNSPECIFIED:
        p.append("model_format is unspecified")
    if not desc.model_uri:
        p.append("model_uri is empty")
    if not desc.base_frame:
        p.append("base_frame is empty")
    for name in ("control_rate_hz", "policy_rate_hz"):
        v = getattr(desc, name)
        if not (math.isfinite(v) and v > 0):
            p.append(f"{name}={v} must be > 0")
    if not desc.joints:
        p.append("no joints")
    names = [j.name for j in desc.joints]
    if len(set(names)) != len(names):
        p.append(f"duplicate joint names in {names}")
    for j in desc.joints:
        if not j.name:
            p.append("a joint has an empty name")
        if not (math.isfinite(j.min_position) and math.isfinite(j.max_position)
                and j.min_position < j.max_position):
            p.append(f"joint {j.name}: position limits [{j.min_position}, {j.max_position}]")
        for f in ("max_velocity", "max_acceleration", "max_jerk"):
            v = getattr(j, f)
            if not (math.isfinite(v) and v > 0):
                p.append(f"joint {j.name}: {f}={v} must be > 0")
    known = set(names)
    cams = {c.name for c in desc.cameras}
    indices = [a.arm_index for a in desc.arms]
    if len(set(indices)) != len(indices):
        p.append(f"duplicate arm_index in {indices}")
    for a in desc.arms:
        tag = f"arm {a.arm_index}"
        if a.arm_index > 1:
            p.append(f"{tag}: arm_index must be 0 or 1")
        if a.ee_type == EndEffectorType.END_EFFECTOR_TYPE_UNSPECIFIED:
            p.append(f"{tag}: ee_type unspecified")
        if not 1 <= len(a.arm_joints) <= 7:
            p.append(f"{tag}: {len(a.arm_joints)} arm_joints (1..7 allowed)")
        for jn in a.arm_joints:
            if jn not in known:
                p.append(f"{tag}: arm joint {jn!r} is not in joints")
        if a.gripper_joint and a.gripper_joint not in known:
            p.append(f"{tag}: gripper_joint {a.gripper_joint!r} is not in joints")
        if not a.ee_frame:
            p.append(f"{tag}: ee_frame is empty")
        if a.reference_camera and a.reference_camera not in cams:
            p.append(f"{tag}: reference_camera {a.reference_camera!r} is not a camera")
    for c in desc.cameras:
        i = c.intrinsics
        if not c.name:
            p.append("a camera has an empty name")
        if i.width == 0 or i.height == 0 or not (i.fx > 0 and i.fy > 0):
            p.append(f"camera {c.name}: intrinsics {i.width}x{i.height} fx={i.fx} fy={i.fy}")
        which = c.mount.WhichOneof("mount")
        if which is None:
            p.append(f"camera {c.name}: no mount")
        elif which == "attached" and not c.mount.attached.link:
            p.append(f"camera {c.name}: attached mount without a link")
        pose = c.mount.fixed_in_base if which == "fixed_in_base" else c.mount.attached.link_to_camera
        q = pose.rotation
        if abs(q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z - 1.0) > 1e-6:
            p.append(f"camera {c.name}: mount rotation is not a unit quaternion")
        if not c.rate_hz > 0:
            p.append(f"camera {c.name}: rate_hz={c.rate_hz}")
    return p


def check_description(desc: EmbodimentDescription) -> None:
    problems = description_problems(desc)
    if problems:
        raise DescriptionError(problems)
