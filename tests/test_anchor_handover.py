"""ALOHA's hand-off under anchored translation (`ExpertConfig.anchor_handover`,
`tether_expert.anchor.anchor_roles`). On the real ALOHA scene, the demonstrator's real
transfer plan (real MuJoCo IK) and the real codec's Pinocchio FK: the grippers start wide
open; with the flag only the arm going for the cube is anchored at it, so the left arm's wait
at home is modelled as the same value in every scene (without it, as its offset to the cube);
while either hand holds the cube both arms are in the carry frame; the left arm reaches the
hand-off point anchored at the cube once it is the nearer one. Sampling adds the same shift
back, and the flag is refused without anchor_target."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

CUBES = ((0.08, 0.43), (0.19, 0.58))   # two scenes: the red cube on the right arm's side
LEFT, RIGHT = 0, 1                     # arm blocks (arm_index)
UNIT = (-np.ones(80), np.ones(80))     # action quantiles for which normalised == metres


@pytest.fixture(scope="module")
def rig():
    from tether_expert.codec import EmbodimentCodec
    from tether_sim.embodiment import describe_scene
    from tether_sim.gateway import build_scene
    from tether_sim.ik import Kinematics

    scene = build_scene("aloha")
    desc = describe_scene(scene, width=64, height=64, camera_rate_hz=10, control_rate_hz=500)
    return SimpleNamespace(scene=scene, desc=desc, kin=Kinematics(desc),
                           codec=EmbodimentCodec(desc))


def _status(cube_xy):
    from tether_schemas import EpisodeStatus
    from tether_sim.aloha import CUBE_HALF, TABLE_Z, TARGET_CENTER, TARGET_HALF

    st = EpisodeStatus(instruction="transfer the red cube to the green square")
    for name, xy, z, half in (("red_cube", cube_xy, TABLE_Z + CUBE_HALF, (CUBE_HALF,) * 3),
                              ("target_zone", TARGET_CENTER, TABLE_Z,
                               (TARGET_HALF, TARGET_HALF, 0.0))):
        o = st.objects.add(name=name)
        o.pose.translation.x, o.pose.translation.y, o.pose.translation.z = *xy, z
        o.pose.rotation.w = 1.0
        o.half_extents.x, o.half_extents.y, o.half_extents.z = half
    return st


def _runs(names: list[str]) -> list[tuple[str, int, int]]:
    """(segment name, first index, last index) of each run of one name, in order."""
    out, start = [], 0
    for i in range(1, len(names) + 1):
        if i == len(names) or names[i] != names[start]:
            out.append((names[start], start, i - 1))
            start = i
    return out


def _episode(rig, cube_xy) -> SimpleNamespace:
    """The transfer plan's waypoints (q) and canonical states, where the cube is at each (the
    right hand's until its release, the hand-off point until the left closes, then the left
    hand's), the plan's segment runs, and normalisation stats over its states (as `tether
    train` takes quantiles)."""
    from tether_expert.normalize import NormStats
    from tether_sim.demonstrator import ALOHA_HANDOFF, plan_aloha_transfer

    plan = plan_aloha_transfer(rig.desc, rig.kin, _status(cube_xy), rig.scene.home.copy(),
                               np.random.default_rng(0))
    runs = _runs(plan.names)
    closes = [r for r in runs if r[0] == "close"]
    opens = [r for r in runs if r[0] == "open"]
    descents = [r for r in runs if r[0] == "descend"]
    assert len(closes) == len(opens) == len(descents) == 2, [r[0] for r in runs]
    states = np.stack([rig.codec.encode_state(q) for q in plan.waypoints]).astype(np.float64)
    cube = np.tile(np.array(cube_xy, float), (len(states), 1))
    held = slice(closes[0][2], opens[0][2] + 1)
    cube[held] = states[held, RIGHT * 29 + 7:RIGHT * 29 + 9]
    cube[opens[0][2] + 1:] = ALOHA_HANDOFF
    cube[closes[1][2]:] = states[closes[1][2]:, LEFT * 29 + 7:LEFT * 29 + 9]
    q01, q99 = np.quantile(states, 0.01, axis=0), np.quantile(states, 0.99, axis=0)
    return SimpleNamespace(q=plan.waypoints, states=states, cube=cube, runs=runs,
                           closes=closes, opens=opens, descents=descents,
                           stats=NormStats(q01, np.maximum(q99, q01 + 1e-6)))


def _segment(ep, i: int) -> str:
    return next(r[0] for r in ep.runs if r[1] <= i <= r[2])


def _target(ep, i: int) -> np.ndarray:
    return np.array([*ep.cube[i], 1.0, 0.0])


def _roles(ep, i: int, handover: bool):
    from tether_expert.anchor import anchor_roles

    s = ep.states[i]
    return anchor_roles(s, ep.stats.normalize(s), _target(ep, i), [LEFT, RIGHT], reach=True,
                        carry=True, handover=handover)


def test_aloha_starts_open_and_the_handover_roles_follow_the_plan(rig) -> None:
    from tether_expert.anchor import CARRY, REACH

    for arm in rig.kin.arms.values():
        g = rig.desc.joints[arm.gripper]
        assert rig.scene.home[arm.gripper] == pytest.approx(g.max_position), "home: wide open"
    ep = _episode(rig, CUBES[0])
    # from home to the end of the right arm's descent onto the cube: both open, the right
    # one nearer the cube; without the flag both would be anchored at it
    for i in range(0, ep.descents[0][2] + 1):
        assert _roles(ep, i, True) == [CARRY, REACH], (i, _segment(ep, i))
        assert _roles(ep, i, False) == [REACH, REACH], (i, _segment(ep, i))
    # while the right hand holds the cube (after its close, before its release), both carry
    for i in range(ep.closes[0][2] + 1, ep.opens[0][1]):
        assert _roles(ep, i, True) == [CARRY, CARRY], (i, _segment(ep, i))
    # the left arm's descent onto the cube at the hand-off point: the left one reaches
    for i in range(ep.descents[1][1], ep.descents[1][2] + 1):
        assert _roles(ep, i, True) == [REACH, CARRY], (i, _segment(ep, i))
    # and while it carries to the target zone, both carry again
    for i in range(ep.closes[1][2] + 1, ep.opens[1][1]):
        assert _roles(ep, i, True) == [CARRY, CARRY], (i, _segment(ep, i))
    roles = [_roles(ep, i, True) for i in range(len(ep.states))]
    print(f"\n{len(roles)} waypoints: the left arm reaches in "
          f"{sum(r[LEFT] == REACH for r in roles)}, the right in "
          f"{sum(r[RIGHT] == REACH for r in roles)}")


def _left_shift(rig, ep, i: int, handover: bool) -> np.ndarray:
    from tether_expert.anchor import anchor_offset

    refs = np.stack(rig.codec.reference_camera_poses(ep.q[i]))
    return anchor_offset(ep.states[i], ep.stats.normalize(ep.states[i]), _target(ep, i), refs,
                         True, [LEFT, RIGHT], *UNIT, carry=True,
                         handover=handover)[LEFT * 29 + 7:LEFT * 29 + 10]


def test_the_waiting_arm_is_modelled_alike_in_every_scene(rig) -> None:
    """The left arm waits at home while the right one descends onto the cube: its modelled
    translation (the chunk minus the shift: here minus the shift, as the hand holds still)
    is the same in both scenes with the flag, and differs by the cube's displacement
    without it."""
    eps = [_episode(rig, xy) for xy in CUBES]
    i = [ep.descents[0][1] for ep in eps]
    for ep, j in zip(eps, i):
        np.testing.assert_allclose(ep.q[j][rig.kin.arms[LEFT].joints],
                                   rig.scene.home[rig.kin.arms[LEFT].joints], atol=1e-9)
    np.testing.assert_allclose(_left_shift(rig, eps[0], i[0], True),
                               _left_shift(rig, eps[1], i[1], True), atol=1e-6)
    apart = np.linalg.norm(_left_shift(rig, eps[0], i[0], False)
                           - _left_shift(rig, eps[1], i[1], False))
    assert apart == pytest.approx(np.linalg.norm(np.subtract(*CUBES)), abs=1e-6)


def test_sampling_adds_the_handover_shift_back(rig) -> None:
    import torch

    from tether_expert.anchor import anchor_offset
    from tether_expert.checkpoint import build_policy, policy_preset
    from tether_expert.model.config import ConfigError
    from tether_expert.normalize import NormStats
    from tether_expert.sampling import PolicyInputs, sample

    pc = policy_preset("tiny")
    base = dataclasses.replace(pc.expert, target_input=True, anchor_target=True,
                               anchor_carry=True)
    with pytest.raises(ConfigError, match="anchor_handover"):
        dataclasses.replace(pc.expert, target_input=True, anchor_handover=True)
    pc = dataclasses.replace(pc, action_mode="ee")
    handover = build_policy(dataclasses.replace(
        pc, expert=dataclasses.replace(base, anchor_handover=True)), seed=3).expert
    plain = build_policy(dataclasses.replace(pc, expert=dataclasses.replace(
        base, anchor_target=False, anchor_carry=False)), seed=3).expert
    plain.load_state_dict(handover.state_dict())    # the same weights: only the frame differs
    ep = _episode(rig, CUBES[0])
    i = 0          # home, the episode's first observation: both arms are away from the cube
    stats = NormStats(ep.stats.q01, ep.stats.q99, action_q01=np.full(80, -1.0),
                      action_q99=np.full(80, 1.0))  # half range 1 m: normalised == metres
    codec, rng = rig.codec, np.random.default_rng(0)
    poses = codec.camera_poses(ep.q[i])
    refs = np.stack(codec.reference_camera_poses(ep.q[i]))
    inp = PolicyInputs(state=ep.states[i], mask=codec.mask_for("ee"), state_mask=codec.mask,
                       ee_types=tuple(int(t) for t in codec.ee_types), calibrated=True,
                       visual_tokens=rng.normal(0, 1, (12, 128)).astype(np.float32),
                       visual_camera_index=np.zeros(12, np.int64),
                       visual_patch_coords=rng.uniform(0, 1, (12, 2)).astype(np.float32),
                       language_tokens=rng.normal(0, 1, (5, 128)).astype(np.float32),
                       camera_poses=np.stack(list(poses.values())), reference_poses=refs,
                       target=_target(ep, i))
    with torch.no_grad():
        a = sample(handover, inp, stats, noise_scale=0.0)
        b = sample(plain, inp, stats, noise_scale=0.0)
    want = anchor_offset(ep.states[i], stats.normalize(ep.states[i]), inp.target, refs, True,
                         [LEFT, RIGHT], *stats.action_range(), carry=True, handover=True)
    moved = 0
    for block in (LEFT, RIGHT):
        pos = slice(block * 29 + 7, block * 29 + 10)
        inside = np.abs(stats.normalize_action(a, clip=False)[:, pos]) < 0.999
        assert inside.mean() > 0.75, f"block {block}: the clip hides the shift"
        np.testing.assert_allclose((a[:, pos] - b[:, pos])[inside],
                                   np.broadcast_to(want[pos], (len(a), 3))[inside], atol=1e-5)
        moved += np.linalg.norm(want[pos]) > 0.02
    assert moved == 2, "both arms are anchored: the left in the carry frame, the right at the cube"
