"""Test helper: EmbodimentDescriptions of the ALOHA and UR5e sim robots, built from their MJCF.

This stands in for the sim gateway's `describe` answer so that the codec can be tested on its
own. Camera extrinsics are read from MuJoCo (converted to OpenCV axes), so the tests can compare
the codec's camera poses with MuJoCo's own.
"""

from __future__ import annotations

import importlib.util
import os

import mujoco
import numpy as np

from tether_expert.codec import se3
from tether_schemas.v1 import common_pb2, robot_pb2

ALOHA_URI = "pkg://gym_aloha/assets/bimanual_viperx_transfer_cube.xml"
UR5E_URI = "pkg://robosuite/models/assets/robots/ur5e/robot.xml"

ALOHA_ARM_JOINTS = ["waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate"]
ALOHA_SIDES = ("left", "right")
UR5E_JOINTS = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint",
               "wrist_2_joint", "wrist_3_joint"]
UR5E_EE_FRAME = "right_hand"

# MuJoCo camera -> OpenCV camera axes: MuJoCo cameras look along -z with y up.
MJ_TO_OPENCV = np.diag([1.0, -1.0, -1.0])

# Description camera name -> MuJoCo camera name, per platform.
ALOHA_CAMERAS = {"top": "top", "left_wrist": "left_wrist", "right_wrist": "right_wrist"}
UR5E_CAMERAS = {"front": "robotview", "wrist": "eye_in_hand"}


def resolve(uri: str) -> str:
    package, _, inner = uri[len("pkg://"):].partition("/")
    return os.path.join(importlib.util.find_spec(package).submodule_search_locations[0], inner)


def rigid_camera_model(path: str, cameras: list[str]) -> mujoco.MjModel:
    """The model with `cameras` turned into fixed mounts (their pose at keyframe 0 / q=0).

    gym-aloha's wrist cameras use mode="targetbody", which keeps their roll aligned with world z,
    so they are not rigidly attached to the gripper; a real wrist camera (and a LinkMount) is.
    """
    spec = mujoco.MjSpec.from_file(path)
    m = spec.compile()
    d = mujoco.MjData(m)
    if m.nkey:
        mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    for name in cameras:
        cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name)
        body = m.cam_bodyid[cid]
        r_body_cam = d.xmat[body].reshape(3, 3).T @ d.cam_xmat[cid].reshape(3, 3)
        cam = spec.camera(name)
        cam.mode = mujoco.mjtCamLight.mjCAMLIGHT_FIXED
        cam.targetbody = ""
        cam.quat = se3.matrix_to_quat(r_body_cam)
    return spec.compile()


def aloha_joint_names() -> list[str]:
    """Native order = MuJoCo qpos order of the two arms (what the sim gateway publishes)."""
    names = []
    for side in ALOHA_SIDES:
        names += [f"vx300s_{side}/{j}" for j in ALOHA_ARM_JOINTS]
        names += [f"vx300s_{side}/left_finger", f"vx300s_{side}/right_finger"]
    return names


def _pose(t: np.ndarray) -> common_pb2.Pose:
    q = se3.matrix_to_quat(t[:3, :3])
    return common_pb2.Pose(translation=common_pb2.Vec3(x=t[0, 3], y=t[1, 3], z=t[2, 3]),
                           rotation=common_pb2.Quaternion(w=q[0], x=q[1], y=q[2], z=q[3]))


def mj_body_pose(m: mujoco.MjModel, d: mujoco.MjData, name: str) -> np.ndarray:
    bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
    if bid < 0:
        sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, name)
        return se3.make_transform(d.site_xmat[sid].reshape(3, 3), d.site_xpos[sid])
    return se3.make_transform(d.xmat[bid].reshape(3, 3), d.xpos[bid])


def mj_camera_pose_opencv(m: mujoco.MjModel, d: mujoco.MjData, name: str) -> np.ndarray:
    cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name)
    assert cid >= 0, name
    return se3.make_transform(d.cam_xmat[cid].reshape(3, 3) @ MJ_TO_OPENCV, d.cam_xpos[cid])


def mj_set_native(m: mujoco.MjModel, d: mujoco.MjData, names: list[str], q: np.ndarray) -> None:
    """Write a native joint vector into qpos and run kinematics incl. camera orientation."""
    for n, v in zip(names, q):
        d.qpos[m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)]] = v
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)  # targetbody cameras aim at subtree centres of mass
    mujoco.mj_camlight(m, d)


def _joint_limits(m: mujoco.MjModel, names: list[str]) -> list[robot_pb2.JointLimit]:
    out = []
    for n in names:
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)
        lo, hi = m.jnt_range[jid]
        out.append(robot_pb2.JointLimit(name=n, min_position=lo, max_position=hi,
                                        max_velocity=3.0, max_acceleration=20.0, max_jerk=400.0))
    return out


def _cameras(m, d, mapping: dict[str, str], attach: dict[str, str], calibrated: bool):
    """Fixed cameras from their world pose; attached ones relative to their link at this q."""
    cams = []
    for name, mj_name in mapping.items():
        t_world_cam = mj_camera_pose_opencv(m, d, mj_name)
        if name in attach:
            t_link = mj_body_pose(m, d, attach[name])
            mount = robot_pb2.CameraMount(attached=robot_pb2.LinkMount(
                link=attach[name], link_to_camera=_pose(se3.invert_transform(t_link) @ t_world_cam)))
            direction = "arm side"
        else:
            mount = robot_pb2.CameraMount(fixed_in_base=_pose(t_world_cam))
            direction = "opposite side"
        fovy = np.deg2rad(m.cam_fovy[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, mj_name)])
        f = 112.0 / np.tan(fovy / 2)
        cams.append(robot_pb2.CameraInfo(
            name=name, intrinsics=robot_pb2.CameraIntrinsics(width=224, height=224, fx=f, fy=f,
                                                             cx=112.0, cy=112.0),
            mount=mount, view_direction=direction, calibrated=calibrated, rate_hz=30.0))
    return cams


def aloha_description(reference: str | tuple[str, str] = "top",
                      calibrated: bool = True) -> robot_pb2.EmbodimentDescription:
    """Bimanual ViperX. `reference`: one camera for both arms, or (left, right), "" = base frame."""
    m = rigid_camera_model(resolve(ALOHA_URI), ["left_wrist", "right_wrist"])
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    names = aloha_joint_names()
    refs = (reference, reference) if isinstance(reference, str) else reference
    arms = []
    for i, side in enumerate(ALOHA_SIDES):
        arms.append(robot_pb2.ArmSlot(
            arm_index=i,
            ee_type=(robot_pb2.END_EFFECTOR_TYPE_DUAL_ARM_LEFT if i == 0
                     else robot_pb2.END_EFFECTOR_TYPE_DUAL_ARM_RIGHT),
            arm_joints=[f"vx300s_{side}/{j}" for j in ALOHA_ARM_JOINTS],
            gripper_joint=f"vx300s_{side}/left_finger",
            ee_frame=f"vx300s_{side}/gripper_link",
            reference_camera=refs[i]))
    attach = {f"{s}_wrist": f"vx300s_{s}/gripper_link" for s in ALOHA_SIDES}
    return robot_pb2.EmbodimentDescription(
        platform="robot_aloha", model_format=robot_pb2.MODEL_FORMAT_MJCF, model_uri=ALOHA_URI,
        joints=_joint_limits(m, names), arms=arms,
        cameras=_cameras(m, d, ALOHA_CAMERAS, attach, calibrated),
        control_rate_hz=500.0, policy_rate_hz=50.0, base_frame="world")


def ur5e_description(reference: str = "front",
                     calibrated: bool = True) -> robot_pb2.EmbodimentDescription:
    """robosuite UR5e arm (no gripper in its robot.xml)."""
    path = resolve(UR5E_URI)
    m = mujoco.MjModel.from_xml_path(path)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    arm = robot_pb2.ArmSlot(arm_index=0, ee_type=robot_pb2.END_EFFECTOR_TYPE_SINGLE_ARM,
                            arm_joints=UR5E_JOINTS, ee_frame=UR5E_EE_FRAME,
                            reference_camera=reference)
    return robot_pb2.EmbodimentDescription(
        platform="robot_ur5e", model_format=robot_pb2.MODEL_FORMAT_MJCF, model_uri=UR5E_URI,
        joints=_joint_limits(m, UR5E_JOINTS), arms=[arm],
        cameras=_cameras(m, d, UR5E_CAMERAS, {"wrist": UR5E_EE_FRAME}, calibrated),
        control_rate_hz=500.0, policy_rate_hz=30.0, base_frame="world")


def mujoco_model(desc: robot_pb2.EmbodimentDescription) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """The MuJoCo model the description was made from (ALOHA: wrist cameras made rigid)."""
    if desc.platform == "robot_aloha":
        m = rigid_camera_model(resolve(desc.model_uri), ["left_wrist", "right_wrist"])
    else:
        m = mujoco.MjModel.from_xml_path(resolve(desc.model_uri))
    return m, mujoco.MjData(m)


def camera_map(desc: robot_pb2.EmbodimentDescription) -> dict[str, str]:
    return ALOHA_CAMERAS if desc.platform == "robot_aloha" else UR5E_CAMERAS


def random_q(desc: robot_pb2.EmbodimentDescription, rng: np.random.Generator,
             margin: float = 0.05) -> np.ndarray:
    """Uniform in-limit configuration (UR5e's +-2pi joints sampled in +-pi to stay sensible)."""
    lo = np.array([j.min_position for j in desc.joints])
    hi = np.array([j.max_position for j in desc.joints])
    lo, hi = np.maximum(lo, -np.pi), np.minimum(hi, np.pi)
    span = hi - lo
    return rng.uniform(lo + margin * span, hi - margin * span)
