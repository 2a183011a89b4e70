"""Yaw-anchored rotation (`ExpertConfig.anchor_yaw`, `tether_expert.anchor`): on the real
demonstrator's ALOHA transfer plans and the real codec, the right arm's turn still needed at
home is the cube's grasp yaw, and at the end of its descent none is left; so a chunk from home
to the grasp, modelled under the anchor, ends at the same rotation for cubes turned
differently, where unanchored it ends at each cube's own; so does the carry that turns the
cube square to the base again; the receiving (left) arm, at home, is not turned; sampling
turns the sampled chunk back exactly; UR5e's straight-down hand reads its turn; and
anchor_yaw without anchor_target is refused. (Training's side, on the UR5e recording:
tests/test_anchor_target.py.)"""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest

from test_anchor_receiver import rig  # noqa: F401 (the ALOHA scene, codec and kinematics)

LEFT, RIGHT = 0, 1
UNIT = (-np.ones(80), np.ones(80))     # action quantiles for which normalised == metres/rad
CUBE_XY = (0.1, 0.5)
# cube yaws (deg): both signs, near and far from square, one past the 45 deg wrap
YAWS_DEG = (-38.0, -12.0, 7.0, 30.0, 62.0)
DEMO_YAW_NOISE = 0.08                  # rad, demonstrator.pick_place_segments' grasp jitter


def _status(yaw: float):
    from tether_schemas import EpisodeStatus
    from tether_sim.aloha import CUBE_HALF, TABLE_Z, TARGET_CENTER, TARGET_HALF

    st = EpisodeStatus(instruction="transfer the red cube to the green square")
    for name, xy, z, half, turn in (
            ("red_cube", CUBE_XY, TABLE_Z + CUBE_HALF, (CUBE_HALF,) * 3, yaw),
            ("target_zone", TARGET_CENTER, TABLE_Z, (TARGET_HALF, TARGET_HALF, 0.0), 0.0)):
        o = st.objects.add(name=name)
        o.pose.translation.x, o.pose.translation.y, o.pose.translation.z = *xy, z
        o.pose.rotation.w, o.pose.rotation.z = math.cos(turn / 2), math.sin(turn / 2)
        o.half_extents.x, o.half_extents.y, o.half_extents.z = half
    return st


def _episode(rig, yaw_deg: float) -> SimpleNamespace:
    """The plan's waypoints and canonical states, where the right arm's first descent ends,
    the target as training gives it (the cube's x, y, cos 4psi, sin 4psi) and state stats."""
    from tether_expert.normalize import NormStats
    from tether_sim.demonstrator import plan_aloha_transfer

    yaw = math.radians(yaw_deg)
    plan = plan_aloha_transfer(rig.desc, rig.kin, _status(yaw), rig.scene.home.copy(),
                               np.random.default_rng(0))
    names = list(plan.names)
    descend_end = max(i for i, n in enumerate(names) if n == "descend"
                      and i < names.index("close"))
    states = np.stack([rig.codec.encode_state(q) for q in plan.waypoints]).astype(np.float64)
    q01, q99 = np.quantile(states, 0.01, axis=0), np.quantile(states, 0.99, axis=0)
    close_end = max(i for i, n in enumerate(names) if n == "close" and i < names.index("lift"))
    carry_end = max(i for i, n in enumerate(names) if n == "carry" and i < names.index("lower"))
    return SimpleNamespace(q=np.asarray(plan.waypoints), states=states, grasp=descend_end,
                           closed=close_end, carried=carry_end,
                           target=np.array([*CUBE_XY, math.cos(4 * yaw), math.sin(4 * yaw)]),
                           stats=NormStats(q01, np.maximum(q99, q01 + 1e-6)), yaw=yaw)


def _turns(rig, ep, i: int) -> list[float]:
    from tether_expert.anchor import yaw_turns

    return yaw_turns(ep.states[i], ep.stats.normalize(ep.states[i]), ep.target, [LEFT, RIGHT],
                     rig.codec.ee_types, carry=True, receiver="left")


def _rot(block: int) -> slice:
    return slice(block * 29 + 10, block * 29 + 13)


def test_the_turn_left_is_the_grasp_yaw_at_home_and_none_at_the_grasp(rig) -> None:  # noqa: F811
    from tether_expert.anchor import yaw_turn
    from tether_sim.demonstrator import grasp_yaw

    for deg in YAWS_DEG:
        ep = _episode(rig, deg)
        right = ep.states[:, RIGHT * 29:(RIGHT + 1) * 29]
        home, grasp = yaw_turn(right[0], ep.target), yaw_turn(right[ep.grasp], ep.target)
        # home's hand is turned 180 deg, a multiple of the quarter turn; at the grasp it
        # points down (its x axis vertical), and its y axis still reads the turn
        assert home == pytest.approx(grasp_yaw(ep.yaw), abs=1e-3), deg
        assert abs(grasp) <= DEMO_YAW_NOISE + 0.01, (deg, math.degrees(grasp))
        # the receiver, in the carry frame, is turned to yaw 0, where its home already is
        assert _turns(rig, ep, 0) == [pytest.approx(0.0, abs=1e-6), pytest.approx(home)]
        print(f"\ncube {deg:+.0f} deg: {math.degrees(home):+.1f} deg to turn at home, "
              f"{math.degrees(grasp):+.1f} deg left at the grasp")


def test_a_reach_ends_at_one_modelled_turn_in_every_scene(rig) -> None:  # noqa: F811
    """The chunk observed at home, encoded by the real codec: its row at the end of the descent
    holds the right hand's whole turn, tilt and yaw (unanchored: different per cube), and
    turned back by the yaw anchor, the same for every cube up to the demonstrator's jitter.
    Turning back and forth returns the chunk, and nothing but the rotation slots moves."""
    from tether_expert.anchor import turn_chunk

    ends, plain = [], []
    for deg in YAWS_DEG:
        ep = _episode(rig, deg)
        cams = rig.codec.camera_poses(ep.q[0])
        refs = np.stack(rig.codec.reference_camera_poses(ep.q[0]))
        chunk = rig.codec.encode_actions(ep.q[:ep.grasp + 1], ep.q[0], mode="ee",
                                         cam_poses=cams).astype(np.float64)
        turns = _turns(rig, ep, 0)
        modelled = turn_chunk(chunk, turns, refs, True, [LEFT, RIGHT], -1.0)
        np.testing.assert_allclose(turn_chunk(modelled, turns, refs, True, [LEFT, RIGHT], 1.0),
                                   chunk, atol=1e-9)
        keep = np.ones(80, bool)
        keep[_rot(RIGHT)] = False
        np.testing.assert_array_equal(modelled[:, keep], chunk[:, keep])
        ends.append(modelled[-1, _rot(RIGHT)])
        plain.append(chunk[-1, _rot(RIGHT)])
    ends, plain = np.array(ends), np.array(plain)
    spread = np.linalg.norm(ends - ends.mean(0), axis=1).max()
    plain_spread = np.linalg.norm(plain - plain.mean(0), axis=1).max()
    print(f"\nmodelled rotation at the grasp: {np.degrees(spread):.1f} deg from the mean "
          f"anchored, {np.degrees(plain_spread):.1f} deg plain")
    assert spread <= DEMO_YAW_NOISE, np.degrees(spread)
    assert plain_spread > 0.5, np.degrees(plain_spread)


def test_ur5e_reads_its_turn_at_home_where_a_twist_would_not() -> None:
    """UR5e's home hand points straight down, half a turn about the base x axis from the
    base frame's orientation: a twist about z is undefined there; the hand's axes read 0, and
    a turn about base z by d reads d, at home and tilted."""
    from scipy.spatial.transform import Rotation

    from tether_expert.anchor import hand_yaw
    from tether_sim.embodiment import describe_scene
    from tether_sim.gateway import build_scene
    from tether_sim.ik import Kinematics

    scene = build_scene("ur5e")
    kin = Kinematics(describe_scene(scene, width=64, height=64, camera_rate_hz=10,
                                    control_rate_hz=500))
    _, r = kin.fk(0, scene.home)
    assert abs(r[0, 0] + r[1, 1]) < 0.01 and abs(r[1, 0] - r[0, 1]) < 0.01, "a twist: 0/0"
    for tilt in (np.eye(3), Rotation.from_euler("xy", [0.3, -0.4]).as_matrix()):
        for d in (-0.7, -0.2, 0.0, 0.3, 0.75):
            turned = Rotation.from_euler("z", d).as_matrix() @ r @ tilt
            got = (hand_yaw(_block(turned)) - hand_yaw(_block(r @ tilt)) + np.pi / 4) \
                % (np.pi / 2) - np.pi / 4
            assert got == pytest.approx((d + np.pi / 4) % (np.pi / 2) - np.pi / 4, abs=1e-9)
    assert hand_yaw(_block(r)) == pytest.approx(0.0, abs=0.01)


def _block(r: np.ndarray) -> np.ndarray:
    block = np.zeros(29)
    block[10:16] = np.concatenate([r[:, 0], r[:, 1]])
    return block


def test_a_carry_ends_at_one_modelled_turn_in_every_scene(rig) -> None:  # noqa: F811
    """Observed as the right hand has closed on the cube (turned to its grasp yaw), the chunk
    to the end of the carry, where the demonstrator has turned it square to the base again to
    set the cube down for the left arm: turned back by the yaw anchor's carry turn, the same
    for every cube; unturned, each cube's own turn back."""
    from tether_expert.anchor import CARRY, anchor_roles, turn_chunk, yaw_turn

    ends, plain = [], []
    for deg in YAWS_DEG:
        ep = _episode(rig, deg)
        i = ep.closed
        roles = anchor_roles(ep.stats.normalize(ep.states[i]), ep.target, [LEFT, RIGHT],
                             rig.codec.ee_types, carry=True, receiver="left")
        assert roles[RIGHT] == CARRY, roles
        right = ep.states[ep.carried, RIGHT * 29:(RIGHT + 1) * 29]
        assert abs(yaw_turn(right, np.array([0.0, 0.0, 1.0, 0.0]))) < 0.01, "square at the end"
        refs = np.stack(rig.codec.reference_camera_poses(ep.q[i]))
        chunk = rig.codec.encode_actions(ep.q[i:ep.carried + 1], ep.q[i], mode="ee",
                                         cam_poses=rig.codec.camera_poses(ep.q[i]))
        modelled = turn_chunk(chunk, _turns(rig, ep, i), refs, True, [LEFT, RIGHT], -1.0)
        ends.append(modelled[-1, _rot(RIGHT)])
        plain.append(np.asarray(chunk[-1, _rot(RIGHT)], np.float64))
    ends, plain = np.array(ends), np.array(plain)
    spread = np.linalg.norm(ends - ends.mean(0), axis=1).max()
    plain_spread = np.linalg.norm(plain - plain.mean(0), axis=1).max()
    print(f"\nmodelled rotation at the carry's end: {np.degrees(spread):.1f} deg from the mean "
          f"anchored, {np.degrees(plain_spread):.1f} deg plain")
    assert spread <= 0.02, np.degrees(spread)
    assert plain_spread > 0.5, np.degrees(plain_spread)


def test_sampling_adds_the_yaw_shift_back(rig) -> None:  # noqa: F811
    import torch

    from tether_expert.anchor import turn_chunk
    from tether_expert.checkpoint import build_policy, policy_preset
    from tether_expert.model.config import ConfigError
    from tether_expert.normalize import NormStats
    from tether_expert.sampling import PolicyInputs, sample

    pc = policy_preset("tiny")
    base = dataclasses.replace(pc.expert, target_input=True, anchor_target=True,
                               anchor_carry=True, anchor_height=True, anchor_receiver="left")
    with pytest.raises(ConfigError, match="anchor_yaw"):
        dataclasses.replace(pc.expert, anchor_carry=True, anchor_yaw=True)
    pc = dataclasses.replace(pc, action_mode="ee")
    turned = build_policy(dataclasses.replace(
        pc, expert=dataclasses.replace(base, anchor_yaw=True)), seed=3).expert
    plain = build_policy(dataclasses.replace(pc, expert=base), seed=3).expert
    plain.load_state_dict(turned.state_dict())    # the same weights: only the frame differs
    ep = _episode(rig, 30.0)
    stats = NormStats(ep.stats.q01, ep.stats.q99, action_q01=np.full(80, -1.0),
                      action_q99=np.full(80, 1.0))  # half range 1: normalised == rad
    codec, rng = rig.codec, np.random.default_rng(0)
    refs = np.stack(codec.reference_camera_poses(ep.q[0]))
    inp = PolicyInputs(state=ep.states[0], mask=codec.mask_for("ee"), state_mask=codec.mask,
                       ee_types=tuple(int(t) for t in codec.ee_types), calibrated=True,
                       visual_tokens=rng.normal(0, 1, (12, 128)).astype(np.float32),
                       visual_camera_index=np.zeros(12, np.int64),
                       visual_patch_coords=rng.uniform(0, 1, (12, 2)).astype(np.float32),
                       language_tokens=rng.normal(0, 1, (5, 128)).astype(np.float32),
                       camera_poses=np.stack(list(codec.camera_poses(ep.q[0]).values())),
                       reference_poses=refs, target=ep.target)
    with torch.no_grad():
        a = sample(turned, inp, stats, noise_scale=0.0)
        b = sample(plain, inp, stats, noise_scale=0.0)
    turns = _turns(rig, ep, 0)
    assert turns[RIGHT] == pytest.approx(math.radians(30.0), abs=1e-3)
    want = turn_chunk(b, turns, refs, True, [LEFT, RIGHT], 1.0)
    np.testing.assert_allclose(a, want, atol=1e-5)
    assert np.abs(a - b)[:, _rot(RIGHT)].max() > 0.05, "the right arm is turned"
