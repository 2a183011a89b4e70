"""Forward kinematics and damped-least-squares IK on a Pinocchio model, in native joint order.

The codec speaks native joint vectors (EmbodimentDescription.joints order); Pinocchio has its
own configuration layout (and may hold joints the description does not list, e.g. the second
finger of a mimic gripper). This class owns that mapping so that the codec never touches a
Pinocchio index.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from .errors import CodecError

logger = logging.getLogger(__name__)

WORLD_FRAME_NAMES = ("", "world", "universe")


@dataclass(frozen=True)
class IkSettings:
    """Damped least squares (Levenberg-Marquardt) on the SE(3) log error of one frame."""
    max_iterations: int = 60
    position_tolerance_m: float = 1e-5
    rotation_tolerance_rad: float = 1e-4
    # Damping keeps the step bounded near singularities (wrist aligned with the forearm);
    # it grows with the error so that far targets take cautious steps.
    damping: float = 1e-4
    damping_per_error: float = 1e-2
    # Cap on one Newton step (rad or m, inf-norm): a wrong-branch jump of several rad between
    # two waypoints 33 ms apart is worse than a slower convergence.
    max_step: float = 0.4
    # The codec logs a warning only above these residuals; below them an unconverged solve is
    # a tolerance artefact (micrometres), not a reachability problem.
    warn_position_m: float = 1e-3
    warn_rotation_rad: float = 1e-2


@dataclass
class IkResult:
    q: np.ndarray  # native joint vector
    position_error_m: float
    rotation_error_rad: float
    iterations: int
    converged: bool


class Kinematics:
    """FK/IK of named frames as functions of the native joint vector."""

    def __init__(self, model: pin.Model, joint_names: list[str], base_frame: str) -> None:
        self.model = model
        self.data = model.createData()
        self.joint_names = list(joint_names)
        # Joints the model file lacks (e.g. a gripper the gateway attached to a bare arm file)
        # cannot affect any frame of the model, so they are carried but ignored by FK/IK.
        self.in_model = np.array([model.existJointName(n) for n in joint_names], dtype=bool)
        if not self.in_model.any():
            raise CodecError(f"none of the description's joints {joint_names} is in the robot "
                             f"model (model joints: {list(model.names)[1:]})")
        self._q_index = np.full(len(joint_names), -1, dtype=np.int64)
        self._v_index = np.full(len(joint_names), -1, dtype=np.int64)
        for i, name in enumerate(joint_names):
            if not self.in_model[i]:
                continue
            jmodel = model.joints[model.getJointId(name)]
            if jmodel.nq != 1 or jmodel.nv != 1:
                raise CodecError(f"joint {name!r}: only 1-DoF joints are supported "
                                 f"(nq={jmodel.nq}, nv={jmodel.nv})")
            self._q_index[i] = jmodel.idx_q
            self._v_index[i] = jmodel.idx_v
        # Model joints the description does not list stay at the model's neutral configuration.
        self._q_full = pin.neutral(model)
        self._frame_ids: dict[str, int] = {}
        if base_frame in WORLD_FRAME_NAMES:
            self._base_fid = None
            self._t_world_base_inv = np.eye(4)
        else:
            fid = self.frame_id(base_frame, field="base_frame")
            if model.frames[fid].parentJoint != 0:
                raise CodecError(f"base_frame {base_frame!r} moves with joint "
                                 f"{model.names[model.frames[fid].parentJoint]!r}; it must be fixed")
            self._base_fid = fid
            pin.framesForwardKinematics(model, self.data, self._q_full)
            self._t_world_base_inv = self.data.oMf[fid].inverse().homogeneous

    # ---- names -----------------------------------------------------------------------------
    def frame_id(self, name: str, *, field: str) -> int:
        """Pinocchio frame of an MJCF body/site (or URDF link), with a CodecError naming `field`."""
        fid = self._frame_ids.get(name)
        if fid is not None:
            return fid
        if not self.model.existFrame(name):
            bodies = [f.name for f in self.model.frames
                      if f.type in (pin.FrameType.BODY, pin.FrameType.OP_FRAME)]
            raise CodecError(f"{field}: frame {name!r} is not a body/site of the robot model "
                             f"(known: {bodies})")
        fid = self.model.getFrameId(name)
        self._frame_ids[name] = fid
        return fid

    def native_index(self, name: str, *, field: str) -> int:
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise CodecError(f"{field}: joint {name!r} is not among the description's joints "
                             f"{self.joint_names}") from None

    # ---- forward kinematics ----------------------------------------------------------------
    def _full(self, q: np.ndarray) -> np.ndarray:
        qf = self._q_full.copy()
        qf[self._q_index[self.in_model]] = np.asarray(q)[self.in_model]
        return qf

    def forward(self, q: np.ndarray, frame_ids: list[int]) -> list[np.ndarray]:
        """T_base_frame (4x4) of each frame at native configuration q."""
        pin.forwardKinematics(self.model, self.data, self._full(q))
        out = []
        for fid in frame_ids:
            t_world = pin.updateFramePlacement(self.model, self.data, fid).homogeneous
            out.append(self._t_world_base_inv @ t_world if self._base_fid is not None else t_world)
        return out

    # ---- inverse kinematics ----------------------------------------------------------------
    def solve_ik(self, frame_id: int, t_base_target: np.ndarray, q_start: np.ndarray,
                 joints: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                 settings: IkSettings) -> IkResult:
        """Move native joints `joints` (indices) so that `frame_id` reaches T_base_target.

        Error e = log6(T_target^-1 T(q)) (frame-local twist); its Jacobian is
        Jlog6(T_target^-1 T(q)) J_local(q). Joints are projected onto their limits after every
        step, and the best iterate is returned when the target is out of reach.
        """
        model, data = self.model, self.data
        t_world_target = (np.linalg.inv(self._t_world_base_inv) @ t_base_target
                          if self._base_fid is not None else t_base_target)
        target_inv = pin.SE3(t_world_target).inverse()
        q = np.array(q_start, dtype=np.float64)
        qf = self._full(q)
        missing = [self.joint_names[j] for j in joints if not self.in_model[j]]
        if missing:
            raise CodecError(f"IK joints {missing} are not in the robot model")
        q_idx = self._q_index[joints]
        v_idx = self._v_index[joints]
        lo, hi = lower[joints], upper[joints]
        best = (np.inf, q.copy(), np.inf, np.inf)
        n = len(joints)
        for it in range(settings.max_iterations + 1):
            pin.computeJointJacobians(model, data, qf)  # includes forward kinematics
            t_cur = pin.updateFramePlacement(model, data, frame_id)
            err_t = target_inv * t_cur
            err = pin.log6(err_t).vector
            pos_err = float(np.linalg.norm(err_t.translation))
            rot_err = float(np.linalg.norm(err[3:]))
            score = pos_err + 0.1 * rot_err
            if score < best[0]:
                best = (score, qf[q_idx].copy(), pos_err, rot_err)
            if pos_err < settings.position_tolerance_m and rot_err < settings.rotation_tolerance_rad:
                q[joints] = qf[q_idx]
                return IkResult(q, pos_err, rot_err, it, True)
            if it == settings.max_iterations:
                break
            jac = pin.getFrameJacobian(model, data, frame_id, pin.LOCAL)[:, v_idx]
            jac = pin.Jlog6(err_t) @ jac
            lam = settings.damping + settings.damping_per_error * float(err @ err)
            if n >= 6:
                dq = -jac.T @ np.linalg.solve(jac @ jac.T + lam * np.eye(6), err)
            else:  # fewer joints than task dims: solve the n x n normal equations instead
                dq = -np.linalg.solve(jac.T @ jac + lam * np.eye(n), jac.T @ err)
            step = float(np.max(np.abs(dq)))
            if step > settings.max_step:
                dq *= settings.max_step / step
            qf[q_idx] = np.clip(qf[q_idx] + dq, lo, hi)
        q[joints] = best[1]
        return IkResult(q, best[2], best[3], settings.max_iterations, False)
