"""Arm kinematics for scripted demonstrators, on the gateway's own MuJoCo scene (same model
file, same joints): forward kinematics of a tool point and damped-least-squares IK that is
warm-started and stays inside the joint limits.

Demonstrator-only: the production path (codec, smoother) never imports this. Positions are in
the base frame (the scenes put the base at the world origin) and native joint order.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from tether_schemas import EmbodimentDescription

from tether_sim.gateway import build_scene

# Tool centre point per platform and arm: (body, offset in that body) = the point between the
# fingertips that a grasp centres on the object. UR5e: robosuite's grip site of the Panda hand.
TCP = {
    "robot_ur5e": {0: ("gripper0_eef", "gripper0_grip_site")},
    # ALOHA: the ViperX fingers span x = 0.064 .. 0.154 m in gripper_link; 0.13 grasps a 4 cm
    # cube with the fingertips' lower half, tips 2.4 cm below the TCP.
    "robot_aloha": {0: ("vx300s_left/gripper_link", (0.13, 0.0, 0.0)),
                    1: ("vx300s_right/gripper_link", (0.13, 0.0, 0.0))},
}
EMBODIMENT = {"robot_ur5e": "ur5e", "robot_aloha": "aloha"}


class IkError(RuntimeError):
    """No joint configuration within the limits reaches the target."""


@dataclass(frozen=True)
class ArmKin:
    index: int
    joints: np.ndarray        # native indices of the arm joints
    gripper: int              # native index of the gripper joint
    dofs: np.ndarray          # MuJoCo dof addresses of the arm joints
    qpos: np.ndarray          # MuJoCo qpos addresses of the arm joints
    body: int
    offset: np.ndarray        # TCP in the body frame


class Kinematics:
    """FK/IK of every arm of a described sim embodiment (one private MjData)."""

    def __init__(self, desc: EmbodimentDescription) -> None:
        if desc.platform not in EMBODIMENT:
            raise ValueError(f"no demonstrator kinematics for platform {desc.platform!r}")
        self.scene = build_scene(EMBODIMENT[desc.platform])
        m = self.model = self.scene.model
        self.data = mujoco.MjData(m)
        names = [j.name for j in desc.joints]
        self.lower = np.array([j.min_position for j in desc.joints])
        self.upper = np.array([j.max_position for j in desc.joints])
        self.arms: dict[int, ArmKin] = {}
        for arm in desc.arms:
            body, off = TCP[desc.platform][arm.arm_index]
            bid = m.body(body).id
            if isinstance(off, str):      # a site on the body: its local position
                sid = m.site(off).id
                if m.site_bodyid[sid] != bid:
                    raise ValueError(f"site {off!r} is not on body {body!r}")
                off = m.site_pos[sid]
            jids = [m.joint(j).id for j in arm.arm_joints]
            self.arms[arm.arm_index] = ArmKin(
                index=arm.arm_index, joints=np.array([names.index(j) for j in arm.arm_joints]),
                gripper=names.index(arm.gripper_joint), dofs=m.jnt_dofadr[jids].copy(),
                qpos=m.jnt_qposadr[jids].copy(), body=bid, offset=np.array(off, dtype=float))

    def _set(self, arm: ArmKin, q_arm: np.ndarray) -> None:
        self.data.qpos[arm.qpos] = q_arm
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)

    def _tcp(self, arm: ArmKin) -> tuple[np.ndarray, np.ndarray]:
        R = self.data.xmat[arm.body].reshape(3, 3)
        return self.data.xpos[arm.body] + R @ arm.offset, R.copy()

    def fk(self, arm_index: int, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP position [3] and body rotation [3, 3] in the base frame for native q."""
        arm = self.arms[arm_index]
        self._set(arm, q[arm.joints])
        return self._tcp(arm)

    def ik(self, arm_index: int, pos: np.ndarray, rot: np.ndarray, q_init: np.ndarray, *,
           iters: int = 300, damping: float = 0.02, tol_pos: float = 5e-4,
           tol_rot: float = 5e-3) -> np.ndarray:
        """Native q (a copy of q_init with this arm's joints solved) whose TCP reaches
        (pos, rot). Warm start from q_init keeps consecutive solutions on one branch."""
        arm = self.arms[arm_index]
        lo, hi = self.lower[arm.joints], self.upper[arm.joints]
        qa = np.clip(q_init[arm.joints].astype(float), lo, hi)
        jacp, jacr = np.zeros((3, self.model.nv)), np.zeros((3, self.model.nv))
        for _ in range(iters):
            self._set(arm, qa)
            p, R = self._tcp(arm)
            e_pos = pos - p
            # Small-angle rotation error in the base frame: 0.5 * sum_i R_i x Rd_i.
            e_rot = 0.5 * np.cross(R.T, rot.T).sum(axis=0)
            if np.linalg.norm(e_pos) < tol_pos and np.linalg.norm(e_rot) < tol_rot:
                out = q_init.copy()
                out[arm.joints] = qa
                return out
            mujoco.mj_jac(self.model, self.data, jacp, jacr, p, arm.body)
            J = np.vstack([jacp[:, arm.dofs], jacr[:, arm.dofs]])
            e = np.concatenate([e_pos, e_rot])
            dq = J.T @ np.linalg.solve(J @ J.T + damping ** 2 * np.eye(6), e)
            # A bounded step keeps the linearisation honest far from the solution.
            dq *= min(1.0, 0.3 / max(np.abs(dq).max(), 1e-12))
            qa = np.clip(qa + dq, lo, hi)
        raise IkError(f"arm {arm_index}: IK did not converge to {np.round(pos, 3)} (error "
                      f"{np.linalg.norm(e_pos) * 1e3:.1f} mm, {np.linalg.norm(e_rot):.3f} rad)")
