"""EmbodimentCodec: native joint vectors <-> the canonical 80-dim vector (MODEL.md sections 2, 3).

The robot side only sends an EmbodimentDescription; everything kinematic (FK, wrist-camera
extrinsics, camera-frame deltas, IK) happens here on the server, with Pinocchio.

Modes of an action chunk:
- "joint": joint slots 0-6 and the gripper slot are the command; end-effector slots are unused.
- "ee": the end-effector slots (camera-frame deltas from the observation-time pose) are the
  command and IK turns them into joints; the gripper slot is still absolute.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from tether_schemas.v1 import common_pb2, robot_pb2

from . import layout as L
from . import se3
from .errors import CodecError
from .kinematics import IkSettings, Kinematics
from .model_loading import infer_format, load_pinocchio_model, resolve_model_uri

logger = logging.getLogger(__name__)

MODES = ("joint", "ee")
# A proto Pose whose quaternion norm is further than this from 1 is a sender bug, not rounding.
_QUAT_NORM_TOLERANCE = 1e-3


@dataclass
class _Arm:
    index: int
    ee_type: int
    joints: np.ndarray  # native indices for canonical joint slots 0..len-1
    gripper: int | None  # native index of the gripper joint
    ee_fid: int | None  # Pinocchio frame of the end effector
    ee_frame: str
    reference_camera: str  # "" = base frame
    calibrated: bool  # reference camera present and calibrated -> camera-frame deltas


@dataclass
class _Camera:
    name: str
    calibrated: bool
    t_base_cam: np.ndarray | None = None  # fixed mounts
    link_fid: int | None = None  # attached mounts
    t_link_cam: np.ndarray | None = None
    link: str = ""


@dataclass
class DecodeReport:
    """IK diagnostics of the last ee-mode decode (worst waypoint per arm)."""
    position_error_m: list[float] = field(default_factory=list)
    rotation_error_rad: list[float] = field(default_factory=list)
    unconverged_waypoints: list[int] = field(default_factory=list)


def pose_to_matrix(pose: common_pb2.Pose, *, context: str) -> np.ndarray:
    """tether.v1.Pose -> 4x4; CodecError for a zero or clearly non-unit quaternion."""
    q = np.array([pose.rotation.w, pose.rotation.x, pose.rotation.y, pose.rotation.z])
    t = np.array([pose.translation.x, pose.translation.y, pose.translation.z])
    n = float(np.linalg.norm(q))
    if not np.all(np.isfinite(q)) or not np.all(np.isfinite(t)):
        raise CodecError(f"{context}: pose is not finite (t={t.tolist()}, q={q.tolist()})")
    if abs(n - 1.0) > _QUAT_NORM_TOLERANCE:
        raise CodecError(f"{context}: quaternion (w,x,y,z)={q.tolist()} has norm {n:.6f}, "
                         "expected a unit quaternion")
    return se3.make_transform(se3.quat_to_matrix(q), t)


class EmbodimentCodec:
    """Canonical state/action codec of one robot, built from its EmbodimentDescription."""

    def __init__(self, desc: robot_pb2.EmbodimentDescription,
                 ik: IkSettings | None = None) -> None:
        self.platform = desc.platform
        self.ik_settings = ik or IkSettings()
        self._parse_joints(desc)
        referenced = set(self.joint_names)
        referenced.update(a.ee_frame for a in desc.arms if a.ee_frame)
        referenced.update(c.mount.attached.link for c in desc.cameras
                          if c.mount.WhichOneof("mount") == "attached")
        if desc.base_frame:
            referenced.add(desc.base_frame)
        path = resolve_model_uri(desc.model_uri)
        fmt = infer_format(path, desc.model_format)
        model = load_pinocchio_model(path, fmt, referenced)
        self.model_path = path
        self.kin = Kinematics(model, self.joint_names, desc.base_frame)
        self._check_model_limits(model)
        self._cameras = self._parse_cameras(desc)
        self._arms = self._parse_arms(desc)
        self.ee_types = [a.ee_type for a in self._arms]
        self.mask, self.action_mask = self._build_masks()
        self.last_decode = DecodeReport()
        logger.info("codec %s: %d joints, %d arms, cameras %s, calibrated=%s", self.platform,
                    self.n_joints, len(self._arms), list(self._cameras), self.calibrated())

    # ---- construction ----------------------------------------------------------------------
    def _parse_joints(self, desc: robot_pb2.EmbodimentDescription) -> None:
        if not desc.joints:
            raise CodecError(f"platform {desc.platform!r}: EmbodimentDescription.joints is empty")
        names = [j.name for j in desc.joints]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup or "" in names:
            raise CodecError(f"platform {desc.platform!r}: joint names must be unique and "
                             f"non-empty (duplicates {dup})")
        lo = np.array([j.min_position for j in desc.joints], dtype=np.float64)
        hi = np.array([j.max_position for j in desc.joints], dtype=np.float64)
        bad = [n for n, a, b in zip(names, lo, hi) if not (np.isfinite(a) and np.isfinite(b) and a < b)]
        if bad:
            raise CodecError(f"platform {desc.platform!r}: joints {bad} need finite "
                             "min_position < max_position")
        self.joint_names: list[str] = names
        self.n_joints = len(names)
        self.lower = lo
        self.upper = hi

    def _check_model_limits(self, model) -> None:
        # The description is authoritative (the gateway clamps to it); a wider range than the
        # model file is suspicious but not fatal.
        for i, name in enumerate(self.joint_names):
            if not self.kin.in_model[i]:
                logger.info("joint %s is not in %s; kinematics ignore it", name, self.model_path)
                continue
            jid = model.getJointId(name)
            qi = model.joints[jid].idx_q
            m_lo, m_hi = model.lowerPositionLimit[qi], model.upperPositionLimit[qi]
            if np.isfinite(m_lo) and np.isfinite(m_hi) and m_lo < m_hi and (
                    self.lower[i] < m_lo - 1e-6 or self.upper[i] > m_hi + 1e-6):
                logger.warning("joint %s: description range [%g, %g] exceeds the model's [%g, %g]",
                               name, self.lower[i], self.upper[i], m_lo, m_hi)

    def _parse_cameras(self, desc: robot_pb2.EmbodimentDescription) -> dict[str, _Camera]:
        cams: dict[str, _Camera] = {}
        for c in desc.cameras:
            ctx = f"camera {c.name!r}"
            if not c.name or c.name in cams:
                raise CodecError(f"{ctx}: camera names must be unique and non-empty")
            kind = c.mount.WhichOneof("mount")
            cam = _Camera(name=c.name, calibrated=bool(c.calibrated))
            if kind == "fixed_in_base":
                cam.t_base_cam = self._mount_pose(c.mount.fixed_in_base, cam, f"{ctx} fixed_in_base")
            elif kind == "attached":
                link = c.mount.attached.link
                cam.link = link
                cam.link_fid = self.kin.frame_id(link, field=f"{ctx} attached.link")
                cam.t_link_cam = self._mount_pose(c.mount.attached.link_to_camera, cam,
                                                  f"{ctx} attached.link_to_camera")
            elif c.calibrated:
                raise CodecError(f"{ctx}: calibrated but has no mount (extrinsics)")
            else:
                cam.t_base_cam = np.eye(4)  # unknown extrinsics; only ever used as identity
            cams[c.name] = cam
        return cams

    @staticmethod
    def _mount_pose(p: common_pb2.Pose, cam: _Camera, context: str) -> np.ndarray:
        # An uncalibrated camera may leave its pose unset: its extrinsics never enter a delta,
        # so identity is a harmless placeholder there.
        if not cam.calibrated and not p.HasField("rotation"):
            return np.eye(4)
        return pose_to_matrix(p, context=context)

    def _parse_arms(self, desc: robot_pb2.EmbodimentDescription) -> list[_Arm]:
        if not desc.arms:
            raise CodecError(f"platform {desc.platform!r}: EmbodimentDescription.arms is empty")
        if len(desc.arms) > L.MAX_ARMS:
            raise CodecError(f"platform {desc.platform!r}: {len(desc.arms)} arms, at most "
                             f"{L.MAX_ARMS} fit the canonical vector")
        arms: dict[int, _Arm] = {}
        claimed: dict[int, str] = {}
        for slot in desc.arms:
            ctx = f"arms[arm_index={slot.arm_index}]"
            if slot.arm_index >= L.MAX_ARMS or slot.arm_index in arms:
                raise CodecError(f"{ctx}: arm_index must be unique and < {L.MAX_ARMS}")
            if slot.ee_type == robot_pb2.END_EFFECTOR_TYPE_UNSPECIFIED:
                raise CodecError(f"{ctx}: ee_type is unspecified")
            if len(slot.arm_joints) > L.MAX_ARM_JOINTS:
                raise CodecError(f"{ctx}: {len(slot.arm_joints)} arm_joints, at most "
                                 f"{L.MAX_ARM_JOINTS} canonical joint slots")
            joints = [self.kin.native_index(n, field=f"{ctx}.arm_joints") for n in slot.arm_joints]
            absent = [n for n, j in zip(slot.arm_joints, joints) if not self.kin.in_model[j]]
            if absent:
                raise CodecError(f"{ctx}.arm_joints: {absent} are not in the robot model "
                                 f"{desc.model_uri}; arm joints drive the end effector")
            gripper = (self.kin.native_index(slot.gripper_joint, field=f"{ctx}.gripper_joint")
                       if slot.gripper_joint else None)
            for j in joints + ([gripper] if gripper is not None else []):
                if j in claimed:
                    raise CodecError(f"{ctx}: joint {self.joint_names[j]!r} is already mapped by "
                                     f"{claimed[j]}")
                claimed[j] = ctx
            ee_fid = self.kin.frame_id(slot.ee_frame, field=f"{ctx}.ee_frame") if slot.ee_frame else None
            ref = slot.reference_camera
            if ref and ref not in self._cameras:
                raise CodecError(f"{ctx}.reference_camera {ref!r} is not among the cameras "
                                 f"{list(self._cameras)}")
            calibrated = bool(ref) and self._cameras[ref].calibrated
            arms[slot.arm_index] = _Arm(slot.arm_index, int(slot.ee_type),
                                        np.array(joints, dtype=np.int64), gripper, ee_fid,
                                        slot.ee_frame, ref, calibrated)
        return [arms[i] for i in sorted(arms)]

    def _build_masks(self) -> tuple[np.ndarray, np.ndarray]:
        state, action = L.empty_mask(), L.empty_mask()
        for a in self._arms:
            for m in (state, action):
                m[L.block(a.index, slice(0, len(a.joints)))] = True
                if a.gripper is not None:
                    m[L.block(a.index, L.GRIPPER)] = True
                if a.ee_fid is not None:
                    m[L.block(a.index, L.EE_POS)] = True
            if a.ee_fid is not None:
                state[L.block(a.index, L.EE_ROT6D)] = True
                action[L.block(a.index, L.EE_ROTVEC)] = True
        return state, action

    # ---- queries ---------------------------------------------------------------------------
    def calibrated(self) -> bool:
        """True when every arm has a calibrated reference camera (auxiliary flag = 1)."""
        return all(a.calibrated for a in self._arms)

    @property
    def arm_calibrated(self) -> list[bool]:
        """Per arm token: deltas in camera axes (True) or in the base frame (False)."""
        return [a.calibrated for a in self._arms]

    @property
    def arm_indices(self) -> list[int]:
        return [a.index for a in self._arms]

    @property
    def reference_cameras(self) -> list[str]:
        return [a.reference_camera for a in self._arms]

    def mask_for(self, mode: str) -> np.ndarray:
        """Action dims that encode_actions writes in `mode`; decode_chunk rejects NaN/inf in
        these (in "ee" mode the joint slots are not used by IK, but a NaN there still means a
        broken chunk)."""
        self._check_mode(mode)
        if mode == "ee":
            return self.action_mask.copy()
        m = self.action_mask.copy()
        for a in self._arms:
            m[L.block(a.index, L.EE_POS)] = False
            m[L.block(a.index, L.EE_ROTVEC)] = False
        return m

    # ---- argument checks -------------------------------------------------------------------
    @staticmethod
    def _check_mode(mode: str) -> None:
        if mode not in MODES:
            raise CodecError(f"mode {mode!r}: expected one of {MODES}")

    def _check_q(self, q, *, name: str) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (self.n_joints,):
            raise CodecError(f"{name}: shape {list(q.shape)}, expected [{self.n_joints}] "
                             f"(joints {self.joint_names})")
        if not np.all(np.isfinite(q)):
            bad = [self.joint_names[i] for i in np.flatnonzero(~np.isfinite(q))]
            raise CodecError(f"{name}: non-finite values for joints {bad}")
        return q

    # ---- kinematics ------------------------------------------------------------------------
    def ee_poses(self, q) -> list[np.ndarray]:
        """T_base_ee per arm (identity for arms without ee_frame)."""
        q = self._check_q(q, name="q")
        return self._ee_and_cams(q)[0]

    def _ee_and_cams(self, q: np.ndarray) -> tuple[list[np.ndarray], dict[str, np.ndarray]]:
        """One FK pass for every end effector and every attached camera link."""
        fids = [a.ee_fid for a in self._arms if a.ee_fid is not None]
        attached = [c for c in self._cameras.values() if c.link_fid is not None]
        poses = self.kin.forward(q, fids + [c.link_fid for c in attached])
        it = iter(poses[:len(fids)])
        ee = [next(it) if a.ee_fid is not None else np.eye(4) for a in self._arms]
        cams = {c.name: c.t_base_cam.copy() for c in self._cameras.values() if c.link_fid is None}
        for c, t_base_link in zip(attached, poses[len(fids):]):
            cams[c.name] = t_base_link @ c.t_link_cam
        return ee, cams

    def camera_poses(self, q) -> dict[str, np.ndarray]:
        """T_base_cam (OpenCV axes) of every camera at q; attached cameras go through FK."""
        q = self._check_q(q, name="q")
        return self._ee_and_cams(q)[1]

    def _reference_from(self, cams: Mapping[str, np.ndarray]) -> list[np.ndarray]:
        return [np.asarray(cams[a.reference_camera], dtype=np.float64) if a.calibrated
                else np.eye(4) for a in self._arms]

    def reference_camera_poses(self, q) -> list[np.ndarray]:
        """Per arm: T_base_refcam, identity where the arm has no calibrated reference camera."""
        return self._reference_from(self.camera_poses(q))

    def _resolve_cam_poses(self, cam_poses, cams_at_obs: dict[str, np.ndarray]) -> list[np.ndarray]:
        """Reference-camera rotations per arm: from the caller (extrinsics at frame time) or FK."""
        if cam_poses is None:
            refs = self._reference_from(cams_at_obs)
        elif isinstance(cam_poses, Mapping):
            missing = [a.reference_camera for a in self._arms
                       if a.calibrated and a.reference_camera not in cam_poses]
            if missing:
                raise CodecError(f"cam_poses lacks reference cameras {missing}")
            refs = self._reference_from(cam_poses)
        elif isinstance(cam_poses, Sequence) or isinstance(cam_poses, np.ndarray):
            if len(cam_poses) != len(self._arms):
                raise CodecError(f"cam_poses: {len(cam_poses)} poses for {len(self._arms)} arms")
            refs = [np.asarray(p, dtype=np.float64) for p in cam_poses]
        else:
            raise CodecError(f"cam_poses: expected a dict name->4x4 or a per-arm list, got "
                             f"{type(cam_poses).__name__}")
        for i, t in enumerate(refs):
            if t.shape != (4, 4) or not np.all(np.isfinite(t)):
                raise CodecError(f"cam_poses[arm {self._arms[i].index}]: expected a finite 4x4")
        return refs

    # ---- state -----------------------------------------------------------------------------
    def encode_state(self, q) -> np.ndarray:
        """float32[80]: joints absolute, ee position and 6D rotation in the base frame, gripper."""
        q = self._check_q(q, name="q")
        out = np.zeros(L.CANONICAL_DIM, dtype=np.float64)
        fids = [a.ee_fid for a in self._arms if a.ee_fid is not None]
        poses = iter(self.kin.forward(q, fids))
        for a in self._arms:
            out[L.block(a.index, slice(0, len(a.joints)))] = q[a.joints]
            if a.gripper is not None:
                out[L.block(a.index, L.GRIPPER)] = q[a.gripper]
            if a.ee_fid is not None:
                t = next(poses)
                out[L.block(a.index, L.EE_POS)] = t[:3, 3]
                out[L.block(a.index, L.EE_ROT6D)] = se3.matrix_to_rot6d(t[:3, :3])
        return out.astype(np.float32)

    # ---- actions ---------------------------------------------------------------------------
    def encode_actions(self, q_traj, q_obs, mode: str = "joint", cam_poses=None) -> np.ndarray:
        """float32[H, 80] of a native joint trajectory (the inverse of decode_chunk).

        Joint and gripper slots are absolute. In "ee" mode the ee slots hold camera-frame deltas
        of FK(q_traj[t]) relative to FK(q_obs), in the reference-camera axes at q_obs (or
        `cam_poses`); in "joint" mode they stay zero.
        """
        self._check_mode(mode)
        q_obs = self._check_q(q_obs, name="q_obs")
        q_traj = np.asarray(q_traj, dtype=np.float64)
        if q_traj.ndim != 2 or q_traj.shape[1] != self.n_joints or q_traj.shape[0] == 0:
            raise CodecError(f"q_traj: shape {list(q_traj.shape)}, expected [H>0, {self.n_joints}]")
        if not np.all(np.isfinite(q_traj)):
            raise CodecError("q_traj: contains non-finite values")
        h = q_traj.shape[0]
        out = np.zeros((h, L.CANONICAL_DIM), dtype=np.float64)
        for a in self._arms:
            out[:, L.block(a.index, slice(0, len(a.joints)))] = q_traj[:, a.joints]
            if a.gripper is not None:
                out[:, L.block(a.index, L.GRIPPER)] = q_traj[:, a.gripper]
        if mode == "ee":
            ee_obs, cams = self._ee_and_cams(q_obs)
            refs = self._resolve_cam_poses(cam_poses, cams)
            fids = [a.ee_fid for a in self._arms if a.ee_fid is not None]
            targets = np.array([self.kin.forward(qt, fids) for qt in q_traj])  # (H, n_ee, 4, 4)
            k = 0
            for i, a in enumerate(self._arms):
                if a.ee_fid is None:
                    continue
                rv, tr = se3.encode_camera_delta(ee_obs[i], targets[:, k], refs[i][:3, :3])
                out[:, L.block(a.index, L.EE_POS)] = tr
                out[:, L.block(a.index, L.EE_ROTVEC)] = rv
                k += 1
        return out.astype(np.float32)

    def decode_chunk(self, canonical, q_obs, mode: str = "joint", cam_poses=None) -> np.ndarray:
        """float64[H, n_joints] native waypoints of a canonical chunk, clipped to joint limits.

        "joint": joint and gripper slots; native joints without a slot keep q_obs.
        "ee": T_base_e* = T_base_e(q_obs) . T_e_e* from the camera-frame deltas (extrinsics at
        q_obs, or `cam_poses` = dict name->T_base_cam / per-arm list), then damped-least-squares
        IK warm-started from q_obs and then from the previous waypoint; gripper from slot 16.
        Unpopulated dims are ignored; NaN/inf in a dim the mode reads raises CodecError.
        """
        self._check_mode(mode)
        q_obs = self._check_q(q_obs, name="q_obs")
        c = np.asarray(canonical, dtype=np.float64)
        if c.ndim != 2 or c.shape[1] != L.CANONICAL_DIM or c.shape[0] == 0:
            raise CodecError(f"canonical chunk: shape {list(c.shape)}, expected [H>0, "
                             f"{L.CANONICAL_DIM}]")
        used = self.mask_for(mode)
        bad = ~np.isfinite(c[:, used])
        if bad.any():
            t, d = np.argwhere(bad)[0]
            raise CodecError(f"canonical chunk: non-finite value at step {t}, dim "
                             f"{np.flatnonzero(used)[d]} ({int(bad.sum())} in total)")
        h = c.shape[0]
        out = np.tile(q_obs, (h, 1))
        for a in self._arms:
            if a.gripper is not None:
                out[:, a.gripper] = c[:, L.block(a.index, L.GRIPPER)]
        if mode == "joint":
            for a in self._arms:
                out[:, a.joints] = c[:, L.block(a.index, slice(0, len(a.joints)))]
        else:
            self._decode_ee(c, q_obs, cam_poses, out)
        np.clip(out, self.lower, self.upper, out=out)
        return out

    def _decode_ee(self, c: np.ndarray, q_obs: np.ndarray, cam_poses, out: np.ndarray) -> None:
        missing = [a.index for a in self._arms if a.ee_fid is None or len(a.joints) == 0]
        if missing:
            raise CodecError(f"ee-mode decode: arms {missing} have no ee_frame or no arm_joints")
        ee_obs, cams = self._ee_and_cams(q_obs)
        refs = self._resolve_cam_poses(cam_poses, cams)
        h = c.shape[0]
        report = DecodeReport()
        s = self.ik_settings
        # IK starts inside the limits so that the projected steps stay meaningful.
        q_prev = np.clip(q_obs, self.lower, self.upper)
        targets = [se3.decode_camera_delta(ee_obs[i], c[:, L.block(a.index, L.EE_ROTVEC)],
                                           c[:, L.block(a.index, L.EE_POS)], refs[i][:3, :3])
                   for i, a in enumerate(self._arms)]
        ik_joints = np.concatenate([a.joints for a in self._arms])
        worst_p = [0.0] * len(self._arms)
        worst_r = [0.0] * len(self._arms)
        unconverged = [0] * len(self._arms)
        for t in range(h):
            q = q_prev.copy()
            for i, a in enumerate(self._arms):
                res = self.kin.solve_ik(a.ee_fid, targets[i][t], q, a.joints, self.lower,
                                        self.upper, s)
                q = res.q
                worst_p[i] = max(worst_p[i], res.position_error_m)
                worst_r[i] = max(worst_r[i], res.rotation_error_rad)
                unconverged[i] += int(not res.converged)
            out[t, ik_joints] = q[ik_joints]
            q_prev = np.clip(out[t], self.lower, self.upper)
        report.position_error_m, report.rotation_error_rad = worst_p, worst_r
        report.unconverged_waypoints = unconverged
        self.last_decode = report
        if (max(worst_p) > s.warn_position_m or max(worst_r) > s.warn_rotation_rad):
            logger.warning("ee decode %s: IK did not converge on %s of %d waypoints per arm "
                           "(worst errors %s m, %s rad)", self.platform, unconverged, h, worst_p,
                           worst_r)
