"""A simulated embodiment: compiled scene + native joint table + arms + cameras + tasks.

`SimScene` is what the gateway runs; `describe_scene` turns it into the EmbodimentDescription
the server decodes with (limits from the model, intrinsics from fovy, OpenCV extrinsics).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import mujoco
import numpy as np
from tether_schemas import (
    ArmSlot, CameraInfo, CameraIntrinsics, EmbodimentDescription, JointLimit, ModelFormat,
    ObjectPose, Pose,
)

# MuJoCo cameras look along -z with y up; OpenCV cameras along +z with y down: a rotation of pi
# about x, i.e. R_mjcam_cv = diag(1, -1, -1), quaternion (w, x, y, z) = (0, 1, 0, 0).
Q_MJCAM_CV = np.array([0.0, 1.0, 0.0, 0.0])


class SceneError(ValueError):
    """A scene is inconsistent (a named joint/body/camera/actuator is missing)."""


@dataclass(frozen=True)
class SimJoint:
    """One commanded native joint; `mimic` joints follow it (factor * position)."""

    name: str
    max_velocity: float
    max_acceleration: float
    max_jerk: float
    mimic: tuple[tuple[str, float], ...] = ()


@dataclass(frozen=True)
class SimCamera:
    name: str                 # camera name in the MJCF model and on the bus
    link: str = ""            # body in the robot model file; "" = fixed in the base frame
    view_direction: str = ""  # prompt field, MODEL.md section 4


class Task(ABC):
    """A scene task: seeded object placement, instruction text and success predicate."""

    name: str

    @abstractmethod
    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Place the task's objects (data is at the home pose; mj_forward follows)."""

    @abstractmethod
    def instruction(self) -> str: ...

    @abstractmethod
    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool: ...

    @abstractmethod
    def goal_placement(self, model: mujoco.MjModel, data: mujoco.MjData) -> tuple[str, np.ndarray]:
        """(free joint of the object, a qpos[7] that satisfies the task): privileged, tests."""

    @abstractmethod
    def objects(self, model: mujoco.MjModel, data: mujoco.MjData) -> list[ObjectPose]:
        """Every task object and target zone, T_base_object (privileged: demonstrators and
        evaluations, never a policy input). The scenes put the robot base frame at the world
        origin (`base_frame = "world"`), so world poses are base poses."""


def body_object(data: mujoco.MjData, body: str, half_extents, name: str = "") -> ObjectPose:
    """ObjectPose of a body's frame (its current xpos/xquat)."""
    b = data.body(body)
    return object_pose(name or body, b.xpos, b.xquat, half_extents)


def object_pose(name: str, pos, quat, half_extents) -> ObjectPose:
    o = ObjectPose(name=name, pose=_pose(pos, quat))
    o.half_extents.x, o.half_extents.y, o.half_extents.z = (float(v) for v in half_extents)
    return o


def free_joint_qpos(model: mujoco.MjModel, data: mujoco.MjData, joint: str) -> np.ndarray:
    adr = model.joint(joint).qposadr[0]
    return data.qpos[adr:adr + 7]


@dataclass
class SimScene:
    model: mujoco.MjModel
    platform: str
    model_uri: str
    joints: tuple[SimJoint, ...]
    arms: tuple[ArmSlot, ...]
    cameras: tuple[SimCamera, ...]
    home: np.ndarray                      # native joint positions at reset
    tasks: dict[str, Task]
    default_task: str
    # Derived by `__post_init__`: indices into qpos/qvel/ctrl.
    qpos_adr: np.ndarray = field(init=False)
    dof_adr: np.ndarray = field(init=False)
    effort_act: np.ndarray = field(init=False)
    act_source: np.ndarray = field(init=False)   # per actuator: native joint index
    act_factor: np.ndarray = field(init=False)   # per actuator: ctrl = factor * setpoint
    lower: np.ndarray = field(init=False)
    upper: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        m = self.model
        joint_act = {}
        for a in range(m.nu):
            if m.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT:
                joint_act[int(m.actuator_trnid[a, 0])] = a
        src = np.full(m.nu, -1)
        fac = np.ones(m.nu)
        qadr, dadr, eff, lo, hi = [], [], [], [], []
        for i, j in enumerate(self.joints):
            jid = self._joint_id(j.name)
            if jid not in joint_act:
                raise SceneError(f"{self.platform}: joint {j.name!r} has no actuator")
            qadr.append(m.jnt_qposadr[jid])
            dadr.append(m.jnt_dofadr[jid])
            eff.append(joint_act[jid])
            lo.append(m.jnt_range[jid, 0])
            hi.append(m.jnt_range[jid, 1])
            src[joint_act[jid]] = i
            for name, factor in j.mimic:
                a = joint_act.get(self._joint_id(name))
                if a is None:
                    raise SceneError(f"{self.platform}: mimic joint {name!r} has no actuator")
                src[a], fac[a] = i, factor
        if (src < 0).any():
            orphans = [m.actuator(int(a)).name or str(a) for a in np.flatnonzero(src < 0)]
            raise SceneError(f"{self.platform}: actuators {orphans} follow no native joint")
        self.qpos_adr, self.dof_adr = np.array(qadr), np.array(dadr)
        self.effort_act, self.act_source, self.act_factor = np.array(eff), src, fac
        self.lower, self.upper = np.array(lo), np.array(hi)
        if self.default_task not in self.tasks:
            raise SceneError(f"default task {self.default_task!r} not in {sorted(self.tasks)}")
        for c in self.cameras:
            if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, c.name) < 0:
                raise SceneError(f"{self.platform}: no camera {c.name!r}")

    def _joint_id(self, name: str) -> int:
        jid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid < 0:
            raise SceneError(f"{self.platform}: no joint {name!r} in the scene")
        return jid

    def ctrl_for(self, setpoint: np.ndarray) -> np.ndarray:
        return setpoint[self.act_source] * self.act_factor

    def set_joints(self, data: mujoco.MjData, q: np.ndarray) -> None:
        """Teleport the robot to native positions q (mimic joints follow), zero velocity."""
        m = self.model
        for i, j in enumerate(self.joints):
            data.qpos[self.qpos_adr[i]] = q[i]
            for name, factor in j.mimic:
                data.qpos[m.jnt_qposadr[self._joint_id(name)]] = factor * q[i]
        data.qvel[:] = 0.0
        data.ctrl[:] = self.ctrl_for(q)


def _pose(pos, quat) -> Pose:
    p = Pose()
    p.translation.x, p.translation.y, p.translation.z = (float(v) for v in pos)
    p.rotation.w, p.rotation.x, p.rotation.y, p.rotation.z = (float(v) for v in quat)
    return p


def intrinsics(fovy_deg: float, width: int, height: int) -> CameraIntrinsics:
    """Pinhole intrinsics of a MuJoCo camera (fovy is vertical; pixels are square).

    OpenCV puts pixel centres at integer coordinates, so the optical axis is at (w-1)/2.
    """
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2.0)
    return CameraIntrinsics(width=width, height=height, fx=f, fy=f, cx=(width - 1) / 2.0,
                            cy=(height - 1) / 2.0)


def camera_info(scene: SimScene, cam: SimCamera, width: int, height: int,
                rate_hz: float) -> CameraInfo:
    m = scene.model
    cid = m.camera(cam.name).id
    if m.cam_mode[cid] != mujoco.mjtCamLight.mjCAMLIGHT_FIXED:
        raise SceneError(f"camera {cam.name!r} is not fixed to its body; its mount would lie")
    q_cv = np.zeros(4)
    mujoco.mju_mulQuat(q_cv, m.cam_quat[cid], Q_MJCAM_CV)
    info = CameraInfo(name=cam.name, intrinsics=intrinsics(float(m.cam_fovy[cid]), width, height),
                      view_direction=cam.view_direction, calibrated=True, rate_hz=rate_hz)
    body = m.body(int(m.cam_bodyid[cid])).name
    if cam.link:
        if body != cam.link:
            raise SceneError(f"camera {cam.name!r} sits on {body!r}, not {cam.link!r}")
        info.mount.attached.link = cam.link
        info.mount.attached.link_to_camera.CopyFrom(_pose(m.cam_pos[cid], q_cv))
    else:
        if m.cam_bodyid[cid] != 0:
            raise SceneError(f"fixed camera {cam.name!r} must sit on the world body, not {body!r}")
        info.mount.fixed_in_base.CopyFrom(_pose(m.cam_pos[cid], q_cv))
    return info


def describe_scene(scene: SimScene, *, width: int, height: int, camera_rate_hz: float,
                   control_rate_hz: float, policy_rate_hz: float = 30.0,
                   with_cameras: bool = True) -> EmbodimentDescription:
    d = EmbodimentDescription(platform=scene.platform, model_format=ModelFormat.MODEL_FORMAT_MJCF,
                              model_uri=scene.model_uri, base_frame="world",
                              control_rate_hz=control_rate_hz, policy_rate_hz=policy_rate_hz)
    for i, j in enumerate(scene.joints):
        d.joints.append(JointLimit(name=j.name, min_position=float(scene.lower[i]),
                                   max_position=float(scene.upper[i]),
                                   max_velocity=j.max_velocity,
                                   max_acceleration=j.max_acceleration, max_jerk=j.max_jerk))
    # Arms refer to the fixed camera: deltas in a frame that does not move with the action.
    d.arms.extend(scene.arms)
    if with_cameras:
        d.cameras.extend(camera_info(scene, c, width, height, camera_rate_hz)
                         for c in scene.cameras)
    else:
        # Without cameras an arm cannot refer to one: deltas fall back to the base frame.
        for a in d.arms:
            a.reference_camera = ""
    return d
