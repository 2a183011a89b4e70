"""Target-anchored translation (`ExpertConfig.anchor_target`): while an arm's gripper is open and
the VLM has named a target, that arm's ee translation slots are modelled relative to the point
above the target, not relative to the hand.

An ee-mode action's translation is the hand's displacement from its observation-time position,
in the reference camera's axes (`codec.se3.encode_camera_delta`): t_k = R_c^T (p_k - p_obs).
Every reach then ends at a value that differs per scene (the whole offset to the object), and
the policies of sessions 16-18 fell short of it by a few centimetres on every close: a learned
copy of a scene-dependent offset shrinks towards the average one. Anchored, the modelled value
is t_k - A with A = R_c^T (x_t - x_obs, y_t - y_obs, 0): the hand's position relative to the
target's (x, y) at the hand's height. A reach then ends at the same value (0 horizontally) in
every scene, and the VLM's estimate of the target enters the chunk exactly, not through a
learned copy.

It is a fixed, invertible shift of the normalised actions per chunk, like the relative joint
slots: training subtracts it from the demonstrated chunk, sampling adds it to the sampled one
(and subtracts it from an RTC prefix), so nothing outside the expert sees anchored values. It
depends only on what the expert has at inference: the state (hand position, gripper opening),
the reference camera and the target it is sent. With the gripper closed (carrying) or no
target, the shift is zero, unless `ExpertConfig.anchor_carry` anchors a closed arm at the
base frame's origin: the hand's horizontal position in the base frame, so that a carry to a
place that does not move (the UR5e's bin) also ends at one value in every scene.

`ExpertConfig.anchor_height` anchors an anchored arm's height too, at the base frame's z = 0:
A's third component becomes -z_obs, so the modelled value is the hand's height, not its
height change. A descent ends at the grasp height and a lift at the carry height, the same
in every scene, where a displacement depends on the height the hand started the chunk at
(session 19: hands that hovered 1-3 cm above the cube for 30 s).

`ExpertConfig.anchor_receiver` ("left" or "right") is for a dual-arm hand-off. Without it every
open arm is anchored at the target. In ALOHA's transfer the left arm waits at home while the
right one picks the cube, so its "stay" would be modelled as its whole offset to the cube, a
different value in every scene; and it then grasps the cube where the right arm set it down,
a fixed point, while the target stays where the cube started (the auxiliary target is the
object's initial pose). Which open hand is nearer the target does not tell the two apart:
on the demonstrator's plans (session 23), the left hand at the hand-off point is nearer the
cube's starting point than the right hand at home in some scenes and not in others. So the
receiving side is named: that arm is always in the carry frame (with anchor_carry; else
unshifted), and its wait, its reach to the hand-off point and its carry end at one value in
every scene. The other arms, and single arms, are anchored as without it.

`ExpertConfig.anchor_yaw` anchors a reaching arm's rotation at the target's yaw, as the
translation is anchored at its position. An ee action's rotation is the turn from the
observation-time orientation, in camera axes: r_k = R_c^T rotvec(R_k R_obs^T). A grasp turns
the hand about the base z axis until its fingers are square to the cube's faces, so a reach
ends at a turn by D, the turn still needed at the observation, a different one in every scene.
The shipped ALOHA expert's first closes were a median 31 deg off the cube's faces in its
failures and 8 in its successes (session 41, seeds 1016-1031): a learned copy of a
scene-dependent turn shrinks towards the average one, as the translation's did. Anchored, the
modelled rotation is Rz(-D) R_k R_obs^T (in camera axes): the same at a reach's end in every
scene, and the served yaw enters the chunk exactly.

A carrying arm (closed, under `ExpertConfig.anchor_carry`) is turned the same way towards yaw 0
of the base frame: the demonstrators carry a cube, and ALOHA's right arm sets it down for the
left one, with its faces square to the base, so a carry ends at one modelled rotation in every
scene too, not at the turn back from the yaw the cube was picked at (the left arm then grasps
the cube where it was set down, at its own home yaw).

D = wrap(psi_t - psi_hand): psi_t = atan2(sin 4psi, cos 4psi) / 4 from the target's yaw
features, psi_hand the yaw of the hand's horizontal axes (`hand_yaw`), wrapped to the least
turn (the cube's faces repeat every quarter turn; as the demonstrator's `grasp_yaw`). A hand
that grasps from above has its approach axis vertical and the two others horizontal, so at
least one of its x and y axes reads the turn (ALOHA's x axis points forward at home and down at
the grasp; UR5e's z axis points down throughout). The twist about z, atan2(R10 - R01,
R00 + R11), needs no axis but is undefined for a hand turned half a turn about a horizontal
axis: UR5e's home.

It is a composition, not a shift (rotation vectors do not add), so it is applied to the
unnormalised chunk (`turn_chunk`): training turns the demonstrated chunk by -D, sampling turns
the sampled one by +D and an RTC prefix by -D. It assumes the hand grasps a cube at yaw 0 with
psi_hand a multiple of a quarter turn, as ALOHA's and UR5e's demonstrators do
(tests/test_anchor_yaw.py).
"""

from __future__ import annotations

import numpy as np

from tether_expert.model.packing import ARM_DIMS, GRIPPER_DIMS

EE_POS = slice(7, 10)   # codec.layout.EE_POS (the codec loads Pinocchio; sampling must not)
EE_ROTVEC = slice(10, 13)  # codec.layout.EE_ROTVEC: an action's turn (rotation vector)
EE_ROT6D = slice(10, 16)   # codec.layout.EE_ROT6D: the state's R, x column then y column
QUARTER = np.pi / 2
SQUARE_TO_BASE = np.array([0.0, 0.0, 1.0, 0.0])   # a target's features at yaw 0 (carry's turn)
# An arm counts as open when its normalised gripper state (quantiles [q01, q99] -> [-1, 1]) is at
# least this: the top eighth of its range. UR5e (0 .. 0.04 m per finger): >= 0.035, where a 5 cm
# cube holds the fingers at about 0.025. Both sides use the same rule on the same state.
OPEN_GRIPPER_NORM = 0.75


def gripper_open(state_norm: np.ndarray, block: int) -> bool:
    """Whether arm block `block`'s gripper is open in a normalised state [80]."""
    return bool(np.asarray(state_norm, np.float64).reshape(-1)[GRIPPER_DIMS[block]]
                >= OPEN_GRIPPER_NORM)


REACH, CARRY = "reach", "carry"
# EndEffectorType (schemas/proto/tether/v1/robot.proto) of each dual-arm side
RECEIVER_EE_TYPES = {"left": 2, "right": 3}


def anchor_roles(state_norm: np.ndarray, target: np.ndarray | None, blocks, ee_types=(), *,
                 reach: bool = True, carry: bool = False, receiver: str = ""
                 ) -> list[str | None]:
    """Per arm block in `blocks`: REACH (anchored at the target), CARRY (at the base frame's
    origin) or None (not anchored). `ee_types`: EndEffectorType per block (needed with a
    `receiver`); see `anchor_offset` for the rest. `receiver`
    (ExpertConfig.anchor_receiver): the arm of that dual-arm side never reaches; it is in the
    carry frame under `carry`, open or closed."""
    if receiver and len(ee_types) != len(blocks):
        raise ValueError(f"anchor receiver {receiver!r} needs one end-effector type per arm "
                         f"block, got {len(ee_types)} for {len(blocks)}")
    recv = RECEIVER_EE_TYPES[receiver] if receiver else None
    roles: list[str | None] = []
    for i, b in enumerate(blocks):
        is_open = gripper_open(state_norm, b)
        if recv is not None and int(ee_types[i]) == recv:
            roles.append(CARRY if carry else None)
        elif is_open:
            roles.append(REACH if reach and target is not None else None)
        else:
            roles.append(CARRY if carry else None)
    return roles


def target_yaw(target: np.ndarray) -> float:
    """The yaw (rad, within an eighth turn of 0) that a target's (cos 4psi, sin 4psi) features
    say; 0 where both are 0."""
    t = np.asarray(target, np.float64).reshape(-1)
    return float(np.arctan2(t[3], t[2]) / 4.0)


def axes_yaw(x_axis: np.ndarray, y_axis: np.ndarray) -> float:
    """A frame's turn about the base z axis (rad, modulo a quarter turn, in [-pi/4, pi/4))
    from its x and y axes in the base frame: their yaws in the horizontal plane, averaged
    modulo a quarter turn (as 4x angles) with weights their horizontal length squared, so an
    axis that points up or down counts for nothing. Turning the frame by Rz(d) adds d to both,
    whatever its tilt."""
    c = s = 0.0
    for v in (np.asarray(x_axis, np.float64), np.asarray(y_axis, np.float64)):
        w, a = v[0] ** 2 + v[1] ** 2, np.arctan2(v[1], v[0])
        c, s = c + w * np.cos(4 * a), s + w * np.sin(4 * a)
    return float(np.arctan2(s, c) / 4.0)


def hand_yaw(state_block: np.ndarray) -> float:
    """`axes_yaw` of a hand from its canonical state block [ARM_DIMS] (rot6D: R's x column,
    then its y column)."""
    r6 = np.asarray(state_block, np.float64)[EE_ROT6D]
    return axes_yaw(r6[:3], r6[3:])


def yaw_turn(state_block: np.ndarray, target: np.ndarray) -> float:
    """The least turn (rad) about the base z axis that squares a hand to the target's faces,
    in [-pi/4, pi/4)."""
    return float((target_yaw(target) - hand_yaw(state_block) + QUARTER / 2) % QUARTER
                 - QUARTER / 2)


def yaw_turns(state: np.ndarray, state_norm: np.ndarray, target: np.ndarray | None, blocks,
              ee_types=(), *, carry: bool = False, receiver: str = "") -> list[float]:
    """Per arm block in `blocks`: the turn D that anchor_yaw models its rotation from. A REACH
    arm: the turn that squares the hand to the target (`yaw_turn`). A CARRY arm (`carry`,
    ExpertConfig.anchor_carry): the turn that squares it to the base frame (yaw 0), where the
    demonstrator carries and sets a cube down, faces square to the base, whatever yaw it was
    picked at. Others: 0."""
    state = np.asarray(state, np.float64).reshape(-1)
    roles = anchor_roles(state_norm, target, blocks, ee_types, carry=carry, receiver=receiver)
    out = []
    for b, role in zip(blocks, roles):
        block = state[b * ARM_DIMS:(b + 1) * ARM_DIMS]
        out.append(yaw_turn(block, target) if role == REACH
                   else yaw_turn(block, SQUARE_TO_BASE) if role == CARRY else 0.0)
    return out


def turn_chunk(chunk: np.ndarray, turns, reference_poses: np.ndarray, calibrated: bool, blocks,
               sign: float) -> np.ndarray:
    """A canonical chunk [H, 80] with each block's rotation slots turned by Rz(sign * D) in
    the base frame, D from `turns` (per block; 0 leaves it): r' = R_c^T rotvec(Rz(sign D)
    exp(R_c r)). sign -1 is the modelled frame (training, an RTC prefix), +1 back."""
    from scipy.spatial.transform import Rotation

    out = np.array(chunk, np.float64, copy=True)
    refs = np.asarray(reference_poses, np.float64)
    for i, (b, d) in enumerate(zip(blocks, turns)):
        if d == 0.0:
            continue
        rv = slice(b * ARM_DIMS + EE_ROTVEC.start, b * ARM_DIMS + EE_ROTVEC.stop)
        rot = refs[i][:3, :3] if calibrated else np.eye(3)
        turned = Rotation.from_rotvec([0.0, 0.0, sign * d]) * Rotation.from_rotvec(
            out[:, rv] @ rot.T)
        out[:, rv] = turned.as_rotvec() @ rot
    return out


def anchor_offset(state: np.ndarray, state_norm: np.ndarray, target: np.ndarray | None,
                  reference_poses: np.ndarray, calibrated: bool, blocks, action_q01: np.ndarray,
                  action_q99: np.ndarray, *, reach: bool = True, carry: bool = False,
                  height: bool = False, ee_types=(), receiver: str = "") -> np.ndarray:
    """The normalised shift [80] that anchored modelling subtracts from a chunk's rows.

    state: canonical [80] (absolute ee position in the base frame at slots 7-9 of each block);
    state_norm: the same, normalised (for the gripper test); target: [4] (x, y, yaw features)
    or None; reference_poses: [N_ee, 4, 4] T_base_cam per block in `blocks` order (identity
    axes when not calibrated, as the codec encodes base-frame deltas then); action_q01/q99:
    the action quantiles the chunk is normalised with.

    `reach` (ExpertConfig.anchor_target): an open arm is anchored at the target (none without
    a target). `carry` (ExpertConfig.anchor_carry): a closed arm is anchored at the base
    frame's origin, so a carry to a fixed place ends at the same value in every scene. Arms
    that neither applies to get 0. `height` (ExpertConfig.anchor_height): anchored arms are
    also anchored at z = 0 of the base frame. `receiver` (ExpertConfig.anchor_receiver) with
    `ee_types` (per block): the dual-arm side that is always in the carry frame
    (`anchor_roles`)."""
    state = np.asarray(state, np.float64).reshape(-1)
    out = np.zeros(len(state), np.float64)
    refs = np.asarray(reference_poses, np.float64)
    half = np.maximum(np.asarray(action_q99, np.float64) - np.asarray(action_q01, np.float64),
                      1e-6) / 2.0
    roles = anchor_roles(state_norm, target, blocks, ee_types, reach=reach, carry=carry,
                         receiver=receiver)
    for i, (b, role) in enumerate(zip(blocks, roles)):
        if role is None:
            continue
        point = (np.asarray(target, np.float64).reshape(-1)[:2] if role == REACH
                 else np.zeros(2))
        pos = slice(b * ARM_DIMS + EE_POS.start, b * ARM_DIMS + EE_POS.stop)
        hand = state[pos]
        d = np.array([point[0] - hand[0], point[1] - hand[1], -hand[2] if height else 0.0])
        rot = refs[i][:3, :3] if calibrated else np.eye(3)
        out[pos] = (rot.T @ d) / half[pos]
    return out
