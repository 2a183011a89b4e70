"""Scripted demonstrators: plan a task from privileged object poses (EpisodeStatus.objects) as
end-effector keyframes, turn them into native joint waypoints at the policy rate by IK, and
execute them as ActionChunks through the real smoother and gateway.

Kept apart from the production data path: only `python -m tether_sim.scripted --pattern pick`
(demonstrations for training, tests) uses it. The planner needs the sim's own scene for IK
(`tether_sim.ik`); execution needs only a `ChunkSink` (the scripted source).

A plan is a list of `Segment`s sampled into waypoints [N, n_joints]. Some segments end at a
*gate* (close the gripper): execution holds there until the gripper joint has stopped on the
object, then continues, so a slow grasp never makes the arm lift an empty hand.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Protocol

import mujoco
import numpy as np
from tether_schemas import EmbodimentDescription, EpisodeStatus

from tether_sim.ik import IkError, Kinematics

log = logging.getLogger("tether.demonstrator")


class DemoError(RuntimeError):
    """The scene cannot be demonstrated (object missing, target unreachable)."""


# -- geometry ------------------------------------------------------------------------------
def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def quat_yaw(w: float, x: float, y: float, z: float) -> float:
    """Yaw of a rotation about (mostly) z, from a (w, x, y, z) quaternion."""
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


@dataclass(frozen=True)
class Obj:
    name: str
    pos: np.ndarray
    yaw: float
    half: np.ndarray


def objects(status: EpisodeStatus) -> dict[str, Obj]:
    out = {}
    for o in status.objects:
        t, r, h = o.pose.translation, o.pose.rotation, o.half_extents
        out[o.name] = Obj(o.name, np.array([t.x, t.y, t.z]), quat_yaw(r.w, r.x, r.y, r.z),
                          np.array([h.x, h.y, h.z]))
    return out


def slerp_rot(R0: np.ndarray, R1: np.ndarray, s: float) -> np.ndarray:
    """Rotation a fraction s of the way from R0 to R1 (about the fixed axis of R1 R0^T)."""
    q0, q1 = np.zeros(4), np.zeros(4)
    mujoco.mju_mat2Quat(q0, R0.ravel())
    mujoco.mju_mat2Quat(q1, R1.ravel())
    if q0 @ q1 < 0:
        q1 = -q1
    ang = math.acos(min(1.0, float(q0 @ q1)))
    if ang < 1e-9:
        q = q1
    else:
        q = (math.sin((1 - s) * ang) * q0 + math.sin(s * ang) * q1) / math.sin(ang)
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, q / np.linalg.norm(q))
    return out.reshape(3, 3)


def min_jerk(n: int) -> np.ndarray:
    """s(t) on n samples of (0, 1]: zero velocity and acceleration at both ends."""
    t = np.arange(1, n + 1) / n
    return t ** 3 * (10 - 15 * t + 6 * t * t)


# -- plans ---------------------------------------------------------------------------------
@dataclass
class Segment:
    """Move to per-arm TCP targets (pos, yaw) and gripper targets over `duration_s`; arms not
    named hold. `joints` instead moves in joint space (home). `gate`: hold at the end until
    these arms' grippers have closed on an object."""

    name: str
    duration_s: float                 # at least; Cartesian moves take distance / speed
    speed: float = math.inf           # m/s of the TCP along a straight line
    ee: dict[int, tuple[np.ndarray, float]] = field(default_factory=dict)
    grip: dict[int, float] = field(default_factory=dict)
    joints: np.ndarray | None = None
    gate: tuple[int, ...] = ()
    free: bool = False                # joint-space path to the IK solution of the target
    home_arms: tuple[int, ...] = ()   # free segments only: these arms go home meanwhile


@dataclass
class Plan:
    waypoints: np.ndarray                  # [N, n_joints], waypoints[0] = start
    gates: list[tuple[int, tuple[int, ...]]]   # (waypoint index, arms) in order
    names: list[str]                       # segment name per waypoint (logs)
    # waypoints before this index are a deliberate perturbation (a correction's off-target
    # approach): their chunks carry PERTURBATION_MODEL_ID, and training does not imitate them
    perturbed_until: int = 0


# ActionChunk.model_id of the chunks that execute a deliberate perturbation; training drops
# the samples observed before the last of them (tether_training.dataset)
PERTURBATION_MODEL_ID = "scripted-perturbation"


class Planner:
    """Samples segments into joint waypoints by warm-started IK, slowing any segment whose
    joint speed would exceed `speed_fraction` of the limits."""

    def __init__(self, desc: EmbodimentDescription, kin: Kinematics,
                 speed_fraction: float = 0.5, rot0: dict[int, np.ndarray] | None = None
                 ) -> None:
        self.desc, self.kin = desc, kin
        self.dt = 1.0 / desc.policy_rate_hz
        self.vmax = speed_fraction * np.array([j.max_velocity for j in desc.joints])
        # The smoother rejects a chunk with a waypoint even 1e-9 outside the limits, and the
        # measured start (an open gripper pressed on its stop) can be that far out.
        lo = np.array([j.min_position for j in desc.joints])
        hi = np.array([j.max_position for j in desc.joints])
        margin = 1e-5 * np.maximum(hi - lo, 1.0)
        self.lo, self.hi = lo + margin, hi - margin
        # R_ee(yaw) = Rz(yaw) @ R0: each arm's grasp orientation (default: as at home).
        self.rot0 = rot0 or {i: kin.fk(i, kin.scene.home)[1] for i in kin.arms}

    def tcp(self, arm: int, q: np.ndarray) -> tuple[np.ndarray, float]:
        """TCP position and yaw about the base z axis relative to the home orientation."""
        p, R = self.kin.fk(arm, q)
        rel = R @ self.rot0[arm].T
        return p, math.atan2(rel[1, 0], rel[0, 0])

    def build(self, q_start: np.ndarray, segments: list[Segment]) -> Plan:
        wps, names, gates = [np.clip(q_start, self.lo, self.hi)], ["start"], []
        for seg in segments:
            for attempt in range(5):
                dur = seg.duration_s * 1.5 ** attempt
                rows = np.clip(self._sample(wps[-1], seg, dur), self.lo, self.hi)
                v = np.abs(np.diff(np.vstack([wps[-1], rows]), axis=0)).max(axis=0) / self.dt
                if np.all(v <= self.vmax):
                    break
                log.debug("segment %s: joint speed %.2fx its budget, %.1f s -> %.1f s",
                         seg.name, float((v / self.vmax).max()), dur, dur * 1.5)
            else:
                raise DemoError(f"segment {seg.name}: too fast even at {dur:.1f} s")
            wps.extend(list(rows))
            names.extend([seg.name] * len(rows))
            if seg.gate:
                gates.append((len(wps) - 1, seg.gate))
        return Plan(np.array(wps), gates, names)

    def _sample(self, q0: np.ndarray, seg: Segment, dur: float) -> list[np.ndarray]:
        start = {i: self.kin.fk(i, q0) for i in seg.ee}
        dist = max((float(np.linalg.norm(p - start[i][0])) for i, (p, _) in seg.ee.items()),
                   default=0.0)
        # Min-jerk peaks at 1.875x the mean speed: the mean is what `speed` bounds.
        dur = max(dur, dist / seg.speed * (dur / seg.duration_s))
        s = min_jerk(max(2, math.ceil(dur / self.dt)))
        rows: list[np.ndarray] = []
        if seg.free:
            # In free space the straight joint path is safe and avoids IK through awkward
            # intermediate orientations (a reorientation from home to top-down).
            goal = q0.copy()
            for i, (pos, yaw) in seg.ee.items():
                goal = self.kin.ik(i, pos, rot_z(yaw) @ self.rot0[i], goal, iters=1000)
            for i, g in seg.grip.items():
                goal[self.kin.arms[i].gripper] = g
            for i in seg.home_arms:
                idx = [*self.kin.arms[i].joints, self.kin.arms[i].gripper]
                goal[idx] = self.kin.scene.home[idx]
            return [q0 + si * (goal - q0) for si in s]
        if seg.joints is not None:
            return [q0 + si * (seg.joints - q0) for si in s]
        grip0 = {i: q0[self.kin.arms[i].gripper] for i in seg.grip}
        q = q0.copy()
        for si in s:
            for i, (pos, yaw) in seg.ee.items():
                p0, r0 = start[i]
                rot = slerp_rot(r0, rot_z(yaw) @ self.rot0[i], float(si))
                q = self.kin.ik(i, p0 + si * (pos - p0), rot, q)
            for i, g in seg.grip.items():
                q[self.kin.arms[i].gripper] = grip0[i] + si * (g - grip0[i])
            rows.append(q.copy())
        return rows


def grasp_yaw(cube_yaw: float) -> float:
    """Yaw of a grasp across two faces of a cube nearest zero (the wrist turns least): the
    cube is symmetric under quarter turns."""
    return (cube_yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4


def pick_place_segments(cube: Obj, target: Obj, rng: np.random.Generator, *, arm: int,
                        open_grip: float, closed_grip: float, home: np.ndarray,
                        lift: float = 0.15, grasp_dz: float = 0.0, clearance: float = 0.1,
                        close_s: float = 1.6, open_s: float = 1.6, release_grip: float | None = None,
                        go_home: bool = True, home_arms: tuple[int, ...] = (),
                        settle_s: float = 0.0, off: np.ndarray | None = None,
                        low: np.ndarray | None = None,
                        place_off: np.ndarray | None = None) -> list[Segment]:
    """Approach above the cube, descend, close, lift, carry above the target, lower, open,
    retreat, return home. Seeded variety: approach height, speed, grasp offsets, drop point.
    `clearance`: carry height above the drop point, and the retreat. `release_grip`: the
    gripper target of the release (default `open_grip`). `go_home=False` ends
    after the retreat; `home_arms` go home during the approach (another arm's hand-off).
    `settle_s`: hold still at the grasp point this long before the close. `off`: a horizontal
    offset [2] of the approach point; the arm then corrects, at the approach height, to above
    the grasp before it descends (`correction_offset`). `low`: [3] offset (x, y, z) of the
    descent's end from the grasp point; the hand then re-centres there, low over the table,
    and descends the rest before it closes (`recentre_offset`). `place_off`: a horizontal
    offset [2] of where the carry and the lowering end from the drop point; the hand then
    moves over, at the release height, to the drop point before it opens
    (`handoff_offset`)."""
    speed = rng.uniform(0.15, 0.3)                 # m/s, free Cartesian moves
    slow = 0.5 * speed                             # near the cube and the target
    approach = rng.uniform(0.06, 0.12)             # m above the grasp point
    grasp = cube.pos + np.array([*rng.uniform(-0.004, 0.004, 2),
                                 grasp_dz + rng.uniform(-0.004, 0.006)])
    yaw = grasp_yaw(cube.yaw) + rng.uniform(-0.08, 0.08)
    room = target.half[:2] - cube.half[:2] - 0.015
    drop_xy = target.pos[:2] + rng.uniform(-1, 1, 2) * np.maximum(room, 0.0)
    # Release with the cube's bottom a little above the target's floor (its box bottom).
    floor = target.pos[2] - target.half[2]
    drop = np.array([*drop_xy, floor + cube.half[2] + rng.uniform(0.01, 0.025)])
    carry_z = max(lift, drop[2] + clearance)
    lifted = np.array([*grasp[:2], carry_z])
    placed = drop if place_off is None else drop + (*place_off, 0.0)
    # where the descent starts: above the grasp point, or above the re-centring's start
    above = grasp + (0, 0, approach) + ((0, 0, 0) if low is None else (*low[:2], 0.0))
    first = above if off is None else above + (*off, 0.0)
    segs = [
        Segment("approach", 1.5, speed, ee={arm: (first, yaw)},
                grip={arm: open_grip}, free=True, home_arms=home_arms),
        # Where the approach fell short or wide, the descent waits until the hand is above
        # the grasp point: the learned policy descended and closed 2-10 cm short (session 17).
        *([Segment("correct", 0.6, slow, ee={arm: (above, yaw)})] if off is not None else []),
        *([Segment("descend_beside", 0.8, slow, ee={arm: (grasp + low, yaw)}),
           # Learned hands reached grasp height 1-3 cm beside the cube and stayed there
           # (session 20); these show moving over at that height before the close.
           Segment("recentre", 0.6, 0.5 * slow, ee={arm: (grasp + (0, 0, low[2]), yaw)})]
          if low is not None else []),
        Segment("descend", 0.8, slow, ee={arm: (grasp, yaw)}),
        # A learned policy closed while its arm was still converging 1.7-3.4 cm short (session 11
        # traces); demonstrations that stop first tie the close to having arrived.
        *([Segment("settle", settle_s, ee={arm: (grasp, yaw)})] if settle_s > 0 else []),
        Segment("close", close_s, grip={arm: closed_grip}, gate=(arm,)),
        Segment("lift", 0.8, slow, ee={arm: (lifted, yaw)}),
        Segment("carry", 1.0, speed, ee={arm: (np.array([*placed[:2], carry_z]), 0.0)}),
        Segment("lower", 0.8, slow, ee={arm: (placed, 0.0)}),
        # Learned right arms lowered the cube 2-8 cm from the hand-off point and held it
        # there without a release (session 26): these show moving over before the release.
        *([Segment("recentre_place", 0.6, 0.5 * slow, ee={arm: (drop, 0.0)})]
          if place_off is not None else []),
        Segment("open", open_s, grip={arm: open_grip if release_grip is None
                                      else release_grip}),
        Segment("retreat", 0.8, slow, ee={arm: (drop + (0, 0, clearance), 0.0)}),
    ]
    return segs + [Segment("home", 2.0, joints=home)] if go_home else segs


def plan_recovery(desc: EmbodimentDescription, kin: Kinematics, q: np.ndarray) -> Plan:
    """After a failed grasp: open every gripper, go home in joint space (so that the next
    reset, which teleports the robot home, does not make the commanded arm jump)."""
    segs = [Segment("open", 1.6, grip={i: desc.joints[a.gripper].max_position
                                       for i, a in kin.arms.items()}),
            Segment("home", 3.0, joints=kin.scene.home)]
    return Planner(desc, kin).build(q, segs)


# m, offset of a deliberate miss across the fingers' closing axis. Learned grasps closed on
# nothing 1.7-2.4 cm off; aimed there the fingers pinch the cube's edge in 3 of 4 tries, so the
# miss goes a little wider (6/6 closed empty). Along the axis the fingers centre the cube.
MISS_M = (0.032, 0.045)


def miss_offset(rng: np.random.Generator, cube_yaw: float, closing_yaw: float = 0.0,
                miss_m: tuple[float, float] = MISS_M) -> np.ndarray:
    """A grasp offset of `miss_m` to either side of the closing axis, with a little slack
    along it. The fingers close along the base x axis turned by the grasp yaw plus
    `closing_yaw`: 0 for UR5e (the TCP's x axis), pi/2 for ALOHA's top-down grasps (they
    close along base y at grasp yaw 0)."""
    across = rng.choice([-1.0, 1.0]) * rng.uniform(*miss_m)
    along = rng.uniform(-0.005, 0.005)
    return rot_z(grasp_yaw(cube_yaw) + closing_yaw) @ np.array([along, across, 0.0])


# m, a correction demonstration's approach ends this far short of above the grasp point along
# the travel from the start, and up to CORRECT_ACROSS_M to a side: the learned policy's first
# closes were 2.2-10.5 cm short and 4.8 cm (median) to a side (session 17).
CORRECT_SHORT_M = (0.02, 0.09)
CORRECT_ACROSS_M = 0.04


def correction_offset(rng: np.random.Generator, start_xy: np.ndarray, goal_xy: np.ndarray
                      ) -> np.ndarray:
    """A horizontal approach offset [2] short of `goal_xy` along the travel from `start_xy`
    (never past the start) and to either side of it."""
    d = np.asarray(goal_xy, float) - np.asarray(start_xy, float)
    dist = float(np.linalg.norm(d))
    u = d / dist if dist > 1e-6 else np.array([1.0, 0.0])
    short = min(rng.uniform(*CORRECT_SHORT_M), 0.8 * dist)
    across = rng.uniform(-CORRECT_ACROSS_M, CORRECT_ACROSS_M)
    return -short * u + across * np.array([-u[1], u[0]])


# m, a re-centring demonstration's descent ends this far from the grasp point across the
# fingers' closing axis (either side), up to RECENTRE_ALONG_M along it, and RECENTRE_DZ_M
# above it: learned hands stopped 1-3 cm beside the cube at grasp height (session 20). Along
# the axis a finger would come down on the cube (the open fingers clear it by about 1.5 cm),
# so the offset is mostly across, where the cube passes between the fingers.
RECENTRE_ACROSS_M = (0.015, 0.03)
RECENTRE_ALONG_M = 0.006
RECENTRE_DZ_M = (0.005, 0.02)


def recentre_offset(rng: np.random.Generator, cube_yaw: float) -> np.ndarray:
    """The offset [3] of a re-centring demonstration's descent end from the grasp point."""
    across = rng.choice([-1.0, 1.0]) * rng.uniform(*RECENTRE_ACROSS_M)
    along = rng.uniform(-RECENTRE_ALONG_M, RECENTRE_ALONG_M)
    xy = rot_z(grasp_yaw(cube_yaw)) @ np.array([along, across, 0.0])
    return np.array([xy[0], xy[1], rng.uniform(*RECENTRE_DZ_M)])


def _ur5e_target(status: EpisodeStatus) -> tuple[Obj, Obj]:
    """The named cube and the bin of a UR5e `pick_*cube` status."""
    objs = objects(status)
    colour = next((c for c in ("red", "green", "blue") if f" {c} cube" in status.instruction),
                  None)
    if colour is None or f"{colour}_cube" not in objs or "bin" not in objs:
        raise DemoError(f"cannot read the target from {status.instruction!r} / objects "
                        f"{sorted(objs)}")
    return objs[f"{colour}_cube"], objs["bin"]


def plan_ur5e_pick(desc: EmbodimentDescription, kin: Kinematics, status: EpisodeStatus,
                   q_start: np.ndarray, rng: np.random.Generator,
                   miss: np.random.Generator | None = None, settle_s: float = 0.0,
                   correct: np.random.Generator | None = None,
                   recentre: np.random.Generator | None = None) -> Plan:
    """UR5e `pick_*cube`: the cube the instruction names goes into the bin. `miss`: a
    generator that aims the grasp off the cube (`miss_offset`) and ends the plan at the close
    (a retry follows). `correct`: a generator that ends the approach off the grasp point
    (`correction_offset`), then corrects above it before the descent. `recentre`: a generator
    that ends the descent beside the grasp point (`recentre_offset`), then re-centres low
    over the table before the close; not with `miss`. `settle_s`: see
    `pick_place_segments`."""
    if miss is not None and recentre is not None:
        raise DemoError("a deliberate miss cannot also re-centre")
    cube, target = _ur5e_target(status)
    g = desc.joints[kin.arms[0].gripper]
    planner = Planner(desc, kin)
    low = None if recentre is None else recentre_offset(recentre, cube.yaw)
    aim = cube if miss is None else dataclasses.replace(
        cube, pos=cube.pos + miss_offset(miss, cube.yaw))
    off = None if correct is None else correction_offset(
        correct, planner.tcp(0, q_start)[0][:2], aim.pos[:2])
    segs = pick_place_segments(aim, target, rng, arm=0, open_grip=g.max_position,
                               closed_grip=g.min_position, home=kin.scene.home,
                               settle_s=settle_s, off=off, low=low)
    if miss is not None:
        segs = segs[:[s.name for s in segs].index("close") + 1]
    plan = planner.build(q_start, segs)
    if off is not None:
        # the approach to the off point is the perturbation; the correction is the lesson
        plan.perturbed_until = max(i for i, n in enumerate(plan.names) if n == "approach") + 1
    if low is not None:
        # the descent beside the grasp point is the perturbation; the re-centring the lesson
        # (an episode drawn for both keeps only the re-centring: training drops samples
        # observed before the last perturbation chunk)
        plan.perturbed_until = plan.names.index("recentre")
    return plan


def plan_ur5e_retry(desc: EmbodimentDescription, kin: Kinematics, status: EpisodeStatus,
                    q_start: np.ndarray, rng: np.random.Generator, settle_s: float = 0.0
                    ) -> Plan:
    """After a close on nothing, from where the hand is: open, rise, then pick the cube where
    it lies now (the miss may have pushed it) as a fresh grasp."""
    cube, target = _ur5e_target(status)
    g = desc.joints[kin.arms[0].gripper]
    planner = Planner(desc, kin)
    p, yaw = planner.tcp(0, q_start)
    rise = p + (0.0, 0.0, rng.uniform(0.05, 0.09))
    segs = [Segment("reopen", 1.2, grip={0: g.max_position}),
            Segment("rise", 0.6, rng.uniform(0.07, 0.15), ee={0: (rise, yaw)}),
            *pick_place_segments(cube, target, rng, arm=0, open_grip=g.max_position,
                                 closed_grip=g.min_position, home=kin.scene.home,
                                 settle_s=settle_s)]
    return planner.build(q_start, segs)


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


ALOHA_HANDOFF = (0.0, 0.5)    # m, table midline: both arms reach it top-down
ALOHA_RELEASE = 0.05          # m, gripper target of a release (0.021 closed .. 0.057 open)


# m, a hand-off re-centring demonstration lowers the cube this far (any direction) from the
# hand-off point: learned right arms held it 2-8 cm off (session 26 traces).
HANDOFF_OFF_M = (0.015, 0.04)
HANDOFF_TRIES = 5      # offsets drawn before a hand-off re-centring plan gives up


def handoff_offset(rng: np.random.Generator) -> np.ndarray:
    """The horizontal offset [2] of a hand-off re-centring's lowering from the drop point."""
    a = rng.uniform(-math.pi, math.pi)
    return rng.uniform(*HANDOFF_OFF_M) * np.array([math.cos(a), math.sin(a)])


# m, a deliberate miss of ALOHA's right arm, across its closing axis: wider than UR5e's, since
# the cube is 4 cm wide and the fingers' pads are wide. All 6 aimed off in session 27's
# recording closed on nothing (`tests/test_scripted_pick.py` checks one through the stack).
ALOHA_MISS_M = (0.045, 0.055)

# m, an ALOHA correction demonstration's approach ends this far beside above the grasp point,
# in any direction. The learned right arm (session 44's expert, seeds 1016-1063) held its hand
# 1-5 cm beside the cube from the approach height (2 s before the close) down to the close and
# never corrected it: 9 of its 10 unlifted reaches closed 1.3-3.6 cm off along the fingers'
# closing axis. UR5e's `correction_offset` draws shortfalls along the travel instead.
ALOHA_CORRECT_M = (0.015, 0.045)


# s, a hand-off stall demonstration holds both arms home this long after the right arm has
# gone home alone, before the left arm starts. The learned left arm stood at home while the
# right arm went up (session 45's expert, seeds 1016-1063): in 6 of its 10 failed hand-offs
# the right arm, at home with the cube on the midline, came back down and picked it again. No
# plain demonstration holds that state: there the right arm goes home while the left comes.
# A fine-tune with 61 such recordings added did not remove the re-picks (session 46,
# docs/training-history.md): from both arms at home only the images tell the two apart.
ALOHA_STALL_S = (0.2, 1.5)


def aloha_stall_s(rng: np.random.Generator) -> float:
    """How long a hand-off stall demonstration holds both arms home (ALOHA_STALL_S)."""
    return float(rng.uniform(*ALOHA_STALL_S))


def aloha_correction_offset(rng: np.random.Generator) -> np.ndarray:
    """A horizontal approach offset [2] of ALOHA_CORRECT_M in a uniformly drawn direction."""
    a = rng.uniform(-math.pi, math.pi)
    return rng.uniform(*ALOHA_CORRECT_M) * np.array([math.cos(a), math.sin(a)])


# gripper_link x points along the arm; the right arm faces -x (its base is turned by pi).
ALOHA_LEFT, ALOHA_RIGHT = 0, 1
ALOHA_ROT0 = {ALOHA_LEFT: rot_y(math.pi / 2),
              ALOHA_RIGHT: rot_z(math.pi) @ rot_y(math.pi / 2)}


def _aloha_objects(status: EpisodeStatus) -> tuple[Obj, Obj]:
    objs = objects(status)
    if "red_cube" not in objs or "target_zone" not in objs:
        raise DemoError(f"transfer_cube needs red_cube and target_zone, got {sorted(objs)}")
    return objs["red_cube"], objs["target_zone"]


def _aloha_kw(kin: Kinematics, settle_s: float) -> dict:
    # Shorter than UR5e's defaults so that an episode (19-23 s) fits `tether demos`' 30 s: 6 cm
    # clearance over the drop point, a release that opens to 0.05 (the fingers, stopped on the
    # cube at ~0.0425, clear it by 7 mm a side), joint speeds up to 0.7 of the limits (the
    # Planner's speed_fraction), and the right arm goes home while the left arm approaches.
    return dict(home=kin.scene.home, grasp_dz=0.008, lift=0.08, clearance=0.06, close_s=1.1,
                open_s=1.0, release_grip=ALOHA_RELEASE, settle_s=settle_s)


def _aloha_planner(desc: EmbodimentDescription, kin: Kinematics) -> Planner:
    return Planner(desc, kin, speed_fraction=0.7, rot0=ALOHA_ROT0)


def _aloha_left_part(desc: EmbodimentDescription, kin: Kinematics, cube: Obj, zone: Obj,
                     rng: np.random.Generator, kw: dict, home_arms=(ALOHA_RIGHT,)
                     ) -> list[Segment]:
    """The left arm picks `cube` (on the table near the hand-off point) into the zone."""
    g = desc.joints[kin.arms[ALOHA_LEFT].gripper]
    return pick_place_segments(cube, zone, rng, arm=ALOHA_LEFT, open_grip=g.max_position,
                               closed_grip=g.min_position, home_arms=home_arms, **kw)


def _aloha_hand_off(desc: EmbodimentDescription, kin: Kinematics, cube: Obj, zone: Obj,
                    rng: np.random.Generator, kw: dict, place_off: np.ndarray | None = None,
                    aim: Obj | None = None, off: np.ndarray | None = None,
                    stall_s: float | None = None) -> list[Segment]:
    """The right arm picks `cube` (aimed at `aim` if given; its approach ending `off`
    beside above the grasp point, then corrected, if given) and sets it on the hand-off
    point; the left arm picks it there into the zone. `stall_s`: the right arm goes home
    alone after its retreat and both hold there this long before the left arm starts."""
    handoff = Obj("handoff", np.array([*ALOHA_HANDOFF, 0.0]), 0.0,
                  np.array([cube.half[0] + 0.02, cube.half[1] + 0.02, 0.0]))
    # Set down on the midline the cube's faces are square to the base (its grasp yaw -> 0).
    placed = Obj("red_cube", np.array([*ALOHA_HANDOFF, cube.pos[2]]), 0.0, cube.half)
    g = desc.joints[kin.arms[ALOHA_RIGHT].gripper]
    return [*pick_place_segments(cube if aim is None else aim, handoff, rng, arm=ALOHA_RIGHT,
                                 open_grip=g.max_position, closed_grip=g.min_position,
                                 go_home=False, place_off=place_off, off=off, **kw),
            *([] if stall_s is None else [Segment("stall_home", 2.0, joints=kw["home"]),
                                          Segment("stall", stall_s)]),
            *_aloha_left_part(desc, kin, placed, zone, rng, kw,
                              home_arms=(ALOHA_RIGHT,) if stall_s is None else ())]


def plan_aloha_transfer(desc: EmbodimentDescription, kin: Kinematics, status: EpisodeStatus,
                        q_start: np.ndarray, rng: np.random.Generator, settle_s: float = 0.0,
                        handoff_recentre: np.random.Generator | None = None,
                        miss: np.random.Generator | None = None,
                        correct: np.random.Generator | None = None,
                        stall: np.random.Generator | None = None) -> Plan:
    """ALOHA `transfer_cube` as a hand-off on the table: the right arm picks the cube and sets
    it down on the midline (the target zone is beyond its top-down reach), the left arm picks
    it there and places it in the target zone. Both grasp top-down (gripper x axis down).
    `handoff_recentre`: a generator that lowers the cube beside the hand-off point
    (`handoff_offset`); the right arm then moves it over, low, before the release. `miss`: a
    generator that aims the right arm's grasp off the cube (`miss_offset`) and ends the plan
    at that close (`plan_aloha_retry` follows); not with `handoff_recentre`. `correct`: a
    generator that ends the right arm's approach beside above the grasp point
    (`aloha_correction_offset`), then corrects above it before the descent; with neither of
    the others (each marks its own perturbation). `stall`: a generator that sends the right
    arm home alone after the release and holds both arms there (`aloha_stall_s`) before the
    left arm starts; with none of the others."""
    if miss is not None and handoff_recentre is not None:
        raise DemoError("a deliberate miss cannot also re-centre the hand-off")
    if correct is not None and (miss is not None or handoff_recentre is not None):
        raise DemoError("a corrected approach cannot also miss or re-centre the hand-off")
    if stall is not None and (miss is not None or handoff_recentre is not None
                              or correct is not None):
        raise DemoError("a hand-off stall cannot also miss, correct or re-centre")
    cube, zone = _aloha_objects(status)
    kw = _aloha_kw(kin, settle_s)
    if stall is not None:
        segs = _aloha_hand_off(desc, kin, cube, zone, rng, kw, stall_s=aloha_stall_s(stall))
        plan = _aloha_planner(desc, kin).build(q_start, segs)
        # the pick, the hand-off, the right arm's lone way home and the stall are the
        # perturbation; the left arm's pick from both arms at home the lesson
        plan.perturbed_until = len(plan.names) - plan.names[::-1].index("stall")
        return plan
    if miss is not None:
        off = miss_offset(miss, cube.yaw, closing_yaw=math.pi / 2, miss_m=ALOHA_MISS_M)
        aim = dataclasses.replace(cube, pos=cube.pos + off)
        segs = _aloha_hand_off(desc, kin, cube, zone, rng, kw, aim=aim)
        return _aloha_planner(desc, kin).build(
            q_start, segs[:[s.name for s in segs].index("close") + 1])
    if correct is not None:
        segs = _aloha_hand_off(desc, kin, cube, zone, rng, kw,
                               off=aloha_correction_offset(correct))
        plan = _aloha_planner(desc, kin).build(q_start, segs)
        # the right arm's approach to the off point is the perturbation (the first run of
        # "approach"; the left arm's comes later); the correction and the rest the lesson
        plan.perturbed_until = plan.names.index("correct")
        return plan
    variety = rng.bit_generator.state
    for attempt in range(HANDOFF_TRIES if handoff_recentre is not None else 1):
        place_off = None if handoff_recentre is None else handoff_offset(handoff_recentre)
        rng.bit_generator.state = variety     # every attempt: the same seeded variety
        segs = _aloha_hand_off(desc, kin, cube, zone, rng, kw, place_off=place_off)
        try:
            plan = _aloha_planner(desc, kin).build(q_start, segs)
        except IkError as e:
            # Warm-started IK after the move over missed the top-down retreat by 5-10 mrad
            # in 3 of 28 episodes (session 26); another offset avoids it.
            if place_off is None or attempt == HANDOFF_TRIES - 1:
                raise
            log.info("hand-off offset %s: %s; drawing another", np.round(place_off, 3), e)
            continue
        if place_off is not None:
            # the pick and the lowering beside the point are the perturbation; the move
            # over and the rest of the hand-off the lesson
            plan.perturbed_until = plan.names.index("recentre_place")
        return plan
    raise AssertionError("unreachable")


def plan_aloha_retry(desc: EmbodimentDescription, kin: Kinematics, status: EpisodeStatus,
                     q_start: np.ndarray, rng: np.random.Generator, settle_s: float = 0.0
                     ) -> Plan:
    """After a close on nothing, from where the hands are (`q_start`, the commanded pose at
    that close): the arm that closed reopens and rises, then picks the cube where it lies now
    (the miss may have pushed it). The right arm then hands it off as in
    `plan_aloha_transfer`; the left arm places it in the zone."""
    cube, zone = _aloha_objects(status)
    kw = _aloha_kw(kin, settle_s)
    planner = _aloha_planner(desc, kin)
    # the arm whose gripper is commanded (nearly) shut closed on nothing
    shut = [arm for arm in (ALOHA_RIGHT, ALOHA_LEFT)
            if q_start[kin.arms[arm].gripper] <= desc.joints[kin.arms[arm].gripper].min_position
            + 0.001]
    if not shut:
        raise DemoError("no ALOHA gripper is closed: nothing to retry")
    arm = shut[0]
    g = desc.joints[kin.arms[arm].gripper]
    p, yaw = planner.tcp(arm, q_start)
    rise = p + (0.0, 0.0, rng.uniform(0.05, 0.09))
    segs = [Segment("reopen", 1.2, grip={arm: g.max_position}),
            Segment("rise", 0.6, rng.uniform(0.07, 0.15), ee={arm: (rise, yaw)})]
    if arm == ALOHA_RIGHT:
        segs += _aloha_hand_off(desc, kin, cube, zone, rng, kw)
    else:
        segs += _aloha_left_part(desc, kin, cube, zone, rng, kw, home_arms=())
    return planner.build(q_start, segs)


PLANNERS = {("robot_ur5e", "pick"): plan_ur5e_pick,
            ("robot_aloha", "pick"): plan_aloha_transfer}
# Where a grasp closed on nothing, these re-plan from the hand's pose; their planners also
# take `miss=` (deliberate misses: demonstrations of the recovery).
RETRY_PLANNERS = {("robot_ur5e", "pick"): plan_ur5e_retry,
                  ("robot_aloha", "pick"): plan_aloha_retry}
# These planners also take `correct=` (approaches that end off the grasp point, corrected)
# and `recentre=` (descents that end beside it, re-centred low).
CORRECTING = frozenset({("robot_ur5e", "pick")})
# These take `correct=` only (ALOHA: the right arm's approach).
APPROACH_CORRECTING = frozenset({("robot_aloha", "pick")})
# These take `handoff_recentre=` (a hand-off's cube lowered beside the point, moved over)
# and `stall=` (the right arm home alone after the release, the left arm only then).
HANDOFF_RECENTRING = frozenset({("robot_aloha", "pick")})


# -- execution -----------------------------------------------------------------------------
class ChunkSink(Protocol):
    def smoother_step(self, dt: float) -> int | None: ...
    def publish(self, k: int, wp: np.ndarray, dt: float, model_id: str = "scripted"
                ) -> None: ...
    def joint_state(self) -> tuple[np.ndarray, np.ndarray]: ...


class Execution:
    """Maps the smoother's policy step to plan indices: index = step - k0, clamped between the
    last gate passed and the next gate. Passing a gate shifts k0 forward, so every chunk
    agrees with the previous one where they overlap (the smoother switches at index t - k)."""

    def __init__(self, plan: Plan, k0: int) -> None:
        self.plan, self.k0 = plan, k0
        self.floor = 0
        self.gates = list(plan.gates)

    @property
    def ceiling(self) -> int:
        return self.gates[0][0] if self.gates else len(self.plan.waypoints) - 1

    def index(self, steps: np.ndarray) -> np.ndarray:
        return np.clip(steps - self.k0, self.floor, self.ceiling)

    def waypoints(self, k: int, h: int) -> np.ndarray:
        return self.plan.waypoints[self.index(np.arange(k, k + h))]

    def at_gate(self, k: int) -> bool:
        return bool(self.gates) and k - self.k0 >= self.gates[0][0]

    def pass_gate(self, k: int) -> None:
        """Continue after the gate from step k (at least the steps already published hold)."""
        g = self.gates.pop(0)[0]
        self.k0, self.floor = k - g, g

    def done(self, k: int) -> bool:
        return not self.gates and k - self.k0 >= len(self.plan.waypoints) - 1


@dataclass
class GraspCheck:
    """The gripper has closed on an object: it stopped (|v| small for `settle_s`) between
    `min_pos` (nothing held) and `max_pos` (still open)."""

    min_pos: float
    max_pos: float
    settle_s: float = 0.2
    _since: float | None = None

    def update(self, q: float, v: float, now: float) -> str:
        """'held', 'empty' (closed on nothing) or 'wait'."""
        if abs(v) > 0.01 or q > self.max_pos:
            self._since = None
            return "wait"
        self._since = self._since if self._since is not None else now
        if now - self._since < self.settle_s:
            return "wait"
        return "held" if q >= self.min_pos else "empty"


def execute(plan: Plan, sink: ChunkSink, desc: EmbodimentDescription, kin: Kinematics, *,
            horizon: int, every: int, stop, grasp_timeout_s: float = 4.0
            ) -> tuple[str, np.ndarray]:
    """Stream the plan as chunks until it has been executed. Returns ('done' | 'empty' (a
    grasp closed on nothing: the plan is abandoned at the gate) | 'stopped', the waypoint the
    smoother holds now)."""
    dt = 1.0 / desc.policy_rate_hz
    while (k := sink.smoother_step(dt)) is None:
        if stop.wait(0.05):
            return "stopped", plan.waypoints[0]
    ex = Execution(plan, k + 1)
    checks: dict[int, GraspCheck] = {}
    gate_t: float | None = None
    while not stop.is_set():
        k = sink.smoother_step(dt)
        if ex.at_gate(k):
            gate_t = gate_t or time.monotonic()
            q, v = sink.joint_state()
            results, grips = [], []
            for arm in ex.gates[0][1]:
                gi = kin.arms[arm].gripper
                lim = desc.joints[gi]
                c = checks.setdefault(arm, GraspCheck(lim.min_position + 0.004,
                                                      lim.max_position - 0.004))
                results.append(c.update(float(q[gi]), float(v[gi]), time.monotonic()))
                grips.append((round(float(q[gi]), 4), round(float(v[gi]), 4)))
            if all(r == "held" for r in results):
                log.info("grasp held after %.2f s at gate %d", time.monotonic() - gate_t,
                         ex.gates[0][0])
                ex.pass_gate(k + 1)
                checks.clear()
                gate_t = None
            elif "empty" in results or time.monotonic() - gate_t > grasp_timeout_s:
                log.warning("grasp failed (%s, gripper q, v %s) at step %d", results, grips, k)
                return "empty", plan.waypoints[ex.ceiling]
        perturbed = int(ex.index(np.array([k]))[0]) < plan.perturbed_until
        sink.publish(k, ex.waypoints(k, horizon), dt,
                     PERTURBATION_MODEL_ID if perturbed else "scripted")
        if ex.done(k):
            return "done", plan.waypoints[-1]
        stop.wait(every * dt)
    return "stopped", plan.waypoints[ex.index(np.array([k]))[0]]
