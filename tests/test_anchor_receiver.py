"""ALOHA's hand-off under anchored translation (`ExpertConfig.anchor_receiver`,
`tether_expert.anchor.anchor_roles`). On the real ALOHA scene, the demonstrator's real
transfer plan (real MuJoCo IK) and the real codec's Pinocchio FK, with the target as training
gives it (the cube's initial position): the grippers start wide open; with the receiver
"left", the left arm is in the carry frame at every step, so its wait at home and its grasp at
the hand-off point are modelled as the same values in every scene (without it, as its offset
to the cube, which differs by the cube's displacement); the right arm reaches while open and
carries while closed. Sampling adds the same shift back, and the configurations that cannot
work are refused."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

CUBES = ((0.06, 0.43), (0.19, 0.58))   # two scenes: the red cube on the right arm's side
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
    """The transfer plan's waypoints (q) and canonical states, its segment runs, the target
    (the cube's initial position, as training gives it) and normalisation stats over its
    states (as `tether train` takes quantiles)."""
    from tether_expert.normalize import NormStats
    from tether_sim.demonstrator import plan_aloha_transfer

    plan = plan_aloha_transfer(rig.desc, rig.kin, _status(cube_xy), rig.scene.home.copy(),
                               np.random.default_rng(0))
    runs = _runs(plan.names)
    closes = [r for r in runs if r[0] == "close"]
    opens = [r for r in runs if r[0] == "open"]
    descents = [r for r in runs if r[0] == "descend"]
    assert len(closes) == len(opens) == len(descents) == 2, [r[0] for r in runs]
    states = np.stack([rig.codec.encode_state(q) for q in plan.waypoints]).astype(np.float64)
    q01, q99 = np.quantile(states, 0.01, axis=0), np.quantile(states, 0.99, axis=0)
    return SimpleNamespace(q=plan.waypoints, states=states, runs=runs, closes=closes,
                           opens=opens, descents=descents, target=np.array([*cube_xy, 1.0, 0.0]),
                           stats=NormStats(q01, np.maximum(q99, q01 + 1e-6)))


def _segment(ep, i: int) -> str:
    return next(r[0] for r in ep.runs if r[1] <= i <= r[2])


def _roles(rig, ep, i: int, receiver: str):
    from tether_expert.anchor import anchor_roles

    return anchor_roles(ep.stats.normalize(ep.states[i]), ep.target, [LEFT, RIGHT],
                        rig.codec.ee_types, reach=True, carry=True, receiver=receiver)


@pytest.mark.parametrize("cube_xy", CUBES)
def test_aloha_starts_open_and_the_receiver_roles_follow_the_plan(rig, cube_xy) -> None:
    from tether_expert.anchor import CARRY, REACH, gripper_open

    for arm in rig.kin.arms.values():
        g = rig.desc.joints[arm.gripper]
        assert rig.scene.home[arm.gripper] == pytest.approx(g.max_position), "home: wide open"
    ep = _episode(rig, cube_xy)
    roles = [_roles(rig, ep, i, "left") for i in range(len(ep.states))]
    assert all(r[LEFT] == CARRY for r in roles), "the receiver is in the carry frame throughout"
    for i, r in enumerate(roles):   # the right arm: reaching while open, carrying while closed
        right_open = gripper_open(ep.stats.normalize(ep.states[i]), RIGHT)
        assert r[RIGHT] == (REACH if right_open else CARRY), (i, _segment(ep, i))
    # it reaches from home to the end of its descent onto the cube, and carries from its
    # close to its release
    assert all(r[RIGHT] == REACH for r in roles[:ep.descents[0][2] + 1])
    assert all(r[RIGHT] == CARRY for r in roles[ep.closes[0][2] + 1:ep.opens[0][1]])
    # without a receiver the left arm is anchored at the cube whenever it is open
    plain = [_roles(rig, ep, i, "") for i in range(len(ep.states))]
    assert plain[0] == [REACH, REACH] and plain[ep.descents[1][2]][LEFT] == REACH
    print(f"\n{cube_xy}: {len(roles)} waypoints, the right arm reaches in "
          f"{sum(r[RIGHT] == REACH for r in roles)}")


def _left_value(rig, ep, i: int, receiver: str) -> np.ndarray:
    """The left arm's modelled translation at waypoint i for a chunk that holds still (0
    minus the shift), turned back into the base frame's axes, metres."""
    from tether_expert.anchor import anchor_offset

    refs = np.stack(rig.codec.reference_camera_poses(ep.q[i]))
    shift = anchor_offset(ep.states[i], ep.stats.normalize(ep.states[i]), ep.target, refs,
                          True, [LEFT, RIGHT], *UNIT, carry=True, ee_types=rig.codec.ee_types,
                          receiver=receiver)
    return -(refs[LEFT][:3, :3] @ shift[LEFT * 29 + 7:LEFT * 29 + 10])


def test_the_receiving_arm_is_modelled_alike_in_every_scene(rig) -> None:
    """The left arm waiting at home (while the right one descends onto the cube), and at the
    end of its own descent onto the cube at the hand-off point: with the receiver, its
    modelled value is the same in both scenes (at the hand-off within the seeded jitter of
    the set-down and the grasp); without it the two differ by about the cube's
    displacement."""
    eps = [_episode(rig, xy) for xy in CUBES]
    moved = float(np.linalg.norm(np.subtract(*CUBES)))
    left = rig.kin.arms[LEFT].joints
    for name, tol in (("wait", 1e-6), ("hand-off", 0.015)):
        i = [ep.descents[0][1] if name == "wait" else ep.descents[1][2] for ep in eps]
        if name == "wait":
            for ep, j in zip(eps, i):
                np.testing.assert_allclose(ep.q[j][left], rig.scene.home[left], atol=1e-9)
        same = [_left_value(rig, ep, j, "left") for ep, j in zip(eps, i)]
        np.testing.assert_allclose(same[0], same[1], atol=tol, err_msg=name)
        apart = [_left_value(rig, ep, j, "") for ep, j in zip(eps, i)]
        assert np.linalg.norm(apart[0] - apart[1]) > moved - tol, name
        print(f"\n{name}: {np.linalg.norm(same[0] - same[1]) * 100:.2f} cm apart with the "
              f"receiver, {np.linalg.norm(apart[0] - apart[1]) * 100:.1f} cm without "
              f"(the cubes {moved * 100:.1f} cm)")


def test_sampling_adds_the_receiver_shift_back(rig) -> None:
    import torch

    from tether_expert.anchor import anchor_offset
    from tether_expert.checkpoint import build_policy, policy_preset
    from tether_expert.model.config import ConfigError
    from tether_expert.normalize import NormStats
    from tether_expert.sampling import PolicyInputs, sample

    pc = policy_preset("tiny")
    base = dataclasses.replace(pc.expert, target_input=True, anchor_target=True,
                               anchor_carry=True)
    with pytest.raises(ConfigError, match="anchor_receiver"):
        dataclasses.replace(pc.expert, target_input=True, anchor_receiver="left")
    with pytest.raises(ConfigError, match="anchor_receiver 'middle'"):
        dataclasses.replace(base, anchor_receiver="middle")
    pc = dataclasses.replace(pc, action_mode="ee")
    recv = build_policy(dataclasses.replace(
        pc, expert=dataclasses.replace(base, anchor_receiver="left")), seed=3).expert
    plain = build_policy(dataclasses.replace(pc, expert=dataclasses.replace(
        base, anchor_target=False, anchor_carry=False)), seed=3).expert
    plain.load_state_dict(recv.state_dict())    # the same weights: only the frame differs
    ep = _episode(rig, CUBES[0])
    i = 0          # home, the episode's first observation: both arms are away from the cube
    stats = NormStats(ep.stats.q01, ep.stats.q99, action_q01=np.full(80, -1.0),
                      action_q99=np.full(80, 1.0))  # half range 1 m: normalised == metres
    codec, rng = rig.codec, np.random.default_rng(0)
    poses = codec.camera_poses(ep.q[i])
    refs = np.stack(codec.reference_camera_poses(ep.q[i]))
    ee_types = tuple(int(t) for t in codec.ee_types)
    inp = PolicyInputs(state=ep.states[i], mask=codec.mask_for("ee"), state_mask=codec.mask,
                       ee_types=ee_types, calibrated=True,
                       visual_tokens=rng.normal(0, 1, (12, 128)).astype(np.float32),
                       visual_camera_index=np.zeros(12, np.int64),
                       visual_patch_coords=rng.uniform(0, 1, (12, 2)).astype(np.float32),
                       language_tokens=rng.normal(0, 1, (5, 128)).astype(np.float32),
                       camera_poses=np.stack(list(poses.values())), reference_poses=refs,
                       target=ep.target)
    with torch.no_grad():
        a = sample(recv, inp, stats, noise_scale=0.0)
        b = sample(plain, inp, stats, noise_scale=0.0)
    want = anchor_offset(ep.states[i], stats.normalize(ep.states[i]), ep.target, refs, True,
                         [LEFT, RIGHT], *stats.action_range(), carry=True, ee_types=ee_types,
                         receiver="left")
    reach = anchor_offset(ep.states[i], stats.normalize(ep.states[i]), ep.target, refs, True,
                          [LEFT, RIGHT], *stats.action_range(), carry=True)
    for block in (LEFT, RIGHT):
        pos = slice(block * 29 + 7, block * 29 + 10)
        inside = np.abs(stats.normalize_action(a, clip=False)[:, pos]) < 0.999
        assert inside.mean() > 0.75, f"block {block}: the clip hides the shift"
        np.testing.assert_allclose((a[:, pos] - b[:, pos])[inside],
                                   np.broadcast_to(want[pos], (len(a), 3))[inside], atol=1e-5)
        assert np.linalg.norm(want[pos]) > 0.02, f"block {block} is anchored"
    # the receiver's shift is the carry frame's, not the target's; the right arm's is the same
    left, right = slice(7, 10), slice(29 + 7, 29 + 10)
    assert np.linalg.norm(want[left] - reach[left]) > 0.1
    np.testing.assert_allclose(want[right], reach[right], atol=1e-12)
    with pytest.raises(ValueError, match="end-effector type per arm"):
        anchor_offset(ep.states[i], stats.normalize(ep.states[i]), ep.target, refs, True,
                      [LEFT, RIGHT], *UNIT, carry=True, receiver="left")
