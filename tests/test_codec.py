"""Embodiment codec: FK against MuJoCo, canonical layout, camera-frame deltas, decode, errors.

Uses the real gym-aloha (bimanual ViperX) and robosuite (UR5e) MJCF files; descriptions come
from tests/embodiments.py in place of the sim gateway. Run `python tests/test_codec.py` for
the timing report.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import embodiments as E
from tether_expert.codec import CodecError, EmbodimentCodec, se3
from tether_expert.codec import layout as L
from tether_schemas.v1 import robot_pb2

RNG_SEED = 20240601


@pytest.fixture(scope="module")
def aloha() -> EmbodimentCodec:
    return EmbodimentCodec(E.aloha_description())


@pytest.fixture(scope="module")
def ur5e() -> EmbodimentCodec:
    return EmbodimentCodec(E.ur5e_description())


# Codecs for every kind of reference frame: a fixed camera, each arm's wrist camera (extrinsics
# through FK), and none (base-frame deltas).
REFERENCE_CASES = [
    ("aloha", "top"), ("aloha", ("left_wrist", "right_wrist")), ("aloha", ""),
    ("ur5e", "front"), ("ur5e", "wrist"), ("ur5e", ""),
]
_CODECS: dict = {}


def codec_for(platform: str, reference) -> tuple[EmbodimentCodec, robot_pb2.EmbodimentDescription]:
    key = (platform, reference)
    if key not in _CODECS:
        mk = E.aloha_description if platform == "aloha" else E.ur5e_description
        desc = mk(reference=reference)
        _CODECS[key] = (EmbodimentCodec(desc), desc)
    return _CODECS[key]


def nearby_trajectory(codec: EmbodimentCodec, q_obs: np.ndarray, rng, horizon: int = 32,
                      sigma: float = 0.02) -> np.ndarray:
    """A smooth random walk from q_obs inside the limits (what a policy chunk looks like)."""
    steps = rng.normal(0.0, sigma, (horizon, codec.n_joints)).cumsum(axis=0)
    return np.clip(q_obs + steps, codec.lower, codec.upper)


# ---- pure SE(3) math ---------------------------------------------------------------------------
def _random_rotations(rng, n):
    rots = Rotation.random(n, random_state=rng.integers(1 << 31)).as_matrix()
    # Corner cases: identity, tiny angles, exactly and nearly pi.
    extra = [np.eye(3), Rotation.from_rotvec([1e-9, 0, 0]).as_matrix(),
             Rotation.from_rotvec([0, np.pi, 0]).as_matrix(),
             Rotation.from_rotvec(np.array([1, 1, 0]) / np.sqrt(2) * (np.pi - 1e-7)).as_matrix()]
    return np.concatenate([rots, np.array(extra)])


def test_rotation_conversions_match_scipy():
    rng = np.random.default_rng(RNG_SEED)
    r = _random_rotations(rng, 200)
    rv = se3.matrix_to_rotvec(r)
    assert np.all(np.linalg.norm(rv, axis=-1) <= np.pi + 1e-12)
    np.testing.assert_allclose(se3.rotvec_to_matrix(rv), r, atol=1e-9)
    np.testing.assert_allclose(se3.rotvec_to_matrix(rv), Rotation.from_rotvec(rv).as_matrix(),
                               atol=1e-12)
    q = se3.matrix_to_quat(r)
    q_scipy = Rotation.from_matrix(r).as_quat(scalar_first=True)
    sign = np.sign(np.sum(q * q_scipy, axis=-1, keepdims=True))
    np.testing.assert_allclose(q, sign * q_scipy, atol=1e-9)
    np.testing.assert_allclose(se3.quat_to_matrix(q), r, atol=1e-12)
    d6 = se3.matrix_to_rot6d(r)
    np.testing.assert_array_equal(d6[:, :3], r[:, :, 0])
    np.testing.assert_array_equal(d6[:, 3:], r[:, :, 1])
    np.testing.assert_allclose(se3.rot6d_to_matrix(d6), r, atol=1e-12)
    # A non-orthonormal 6D vector (network output) still maps to a proper rotation.
    m = se3.rot6d_to_matrix(d6 + rng.normal(0, 0.1, d6.shape))
    np.testing.assert_allclose(m @ np.swapaxes(m, -1, -2), np.broadcast_to(np.eye(3), m.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-12)


def _random_pose(rng):
    return se3.make_transform(Rotation.random(random_state=rng.integers(1 << 31)).as_matrix(),
                              rng.uniform(-1, 1, 3))


def test_camera_delta_matches_model_md_and_round_trips():
    """MODEL.md section 3, term by term, and encode -> decode recovers T_base_e*."""
    rng = np.random.default_rng(RNG_SEED + 1)
    for _ in range(100):
        t_base_e, t_base_c = _random_pose(rng), _random_pose(rng)
        targets = np.array([_random_pose(rng) for _ in range(8)])
        rv, tr = se3.encode_camera_delta(t_base_e, targets, t_base_c[:3, :3])
        r_c_e = t_base_c[:3, :3].T @ t_base_e[:3, :3]
        for k, t_star in enumerate(targets):
            t_e_star = np.linalg.inv(t_base_e) @ t_star
            expect_rot = r_c_e @ t_e_star[:3, :3] @ r_c_e.T
            np.testing.assert_allclose(Rotation.from_rotvec(rv[k]).as_matrix(), expect_rot,
                                       atol=1e-9)
            np.testing.assert_allclose(tr[k], r_c_e @ t_e_star[:3, 3], atol=1e-12)
        back = se3.decode_camera_delta(t_base_e, rv, tr, t_base_c[:3, :3])
        np.testing.assert_allclose(back, targets, atol=1e-9)
    # With the base as the reference (uncalibrated), translation is the base-frame displacement.
    t_base_e, target = _random_pose(rng), _random_pose(rng)
    _, tr = se3.encode_camera_delta(t_base_e, target[None], np.eye(3))
    np.testing.assert_allclose(tr[0], target[:3, 3] - t_base_e[:3, 3], atol=1e-12)


def test_camera_delta_does_not_depend_on_camera_position():
    rng = np.random.default_rng(RNG_SEED + 2)
    t_base_e, t_base_c, target = _random_pose(rng), _random_pose(rng), _random_pose(rng)
    moved = t_base_c.copy()
    moved[:3, 3] += rng.normal(size=3)
    a = se3.encode_camera_delta(t_base_e, target, t_base_c[:3, :3])
    b = se3.encode_camera_delta(t_base_e, target, moved[:3, :3])
    np.testing.assert_array_equal(a[0], b[0])


# ---- FK against MuJoCo -------------------------------------------------------------------------
@pytest.mark.parametrize("platform", ["aloha", "ur5e"])
def test_fk_matches_mujoco(platform, request):
    codec = request.getfixturevalue(platform)
    desc = E.aloha_description() if platform == "aloha" else E.ur5e_description()
    m, d = E.mujoco_model(desc)
    rng = np.random.default_rng(RNG_SEED + 3)
    worst_p = worst_r = 0.0
    for _ in range(100):
        q = E.random_q(desc, rng)
        E.mj_set_native(m, d, codec.joint_names, q)
        state = codec.encode_state(q).astype(np.float64)
        for arm, t_codec in zip(desc.arms, codec.ee_poses(q)):
            t_mj = E.mj_body_pose(m, d, arm.ee_frame)
            worst_p = max(worst_p, float(np.linalg.norm(t_codec[:3, 3] - t_mj[:3, 3])))
            worst_r = max(worst_r, float(se3.rotation_angle_between(t_codec[:3, :3], t_mj[:3, :3])))
            # The state carries the same pose (float32).
            np.testing.assert_allclose(state[L.block(arm.arm_index, L.EE_POS)], t_mj[:3, 3],
                                       atol=1e-6)
            np.testing.assert_allclose(state[L.block(arm.arm_index, L.EE_ROT6D)],
                                       se3.matrix_to_rot6d(t_mj[:3, :3]), atol=1e-6)
    assert worst_p <= 1e-5, worst_p
    assert worst_r <= 1e-5, worst_r


@pytest.mark.parametrize("platform", ["aloha", "ur5e"])
def test_camera_poses_match_mujoco(platform, request):
    """Fixed and link-attached cameras (OpenCV axes) agree with MuJoCo's cameras at random q."""
    codec = request.getfixturevalue(platform)
    desc = E.aloha_description() if platform == "aloha" else E.ur5e_description()
    m, d = E.mujoco_model(desc)
    rng = np.random.default_rng(RNG_SEED + 4)
    for _ in range(20):
        q = E.random_q(desc, rng)
        E.mj_set_native(m, d, codec.joint_names, q)
        poses = codec.camera_poses(q)
        assert set(poses) == set(E.camera_map(desc))
        for name, mj_name in E.camera_map(desc).items():
            np.testing.assert_allclose(poses[name], E.mj_camera_pose_opencv(m, d, mj_name),
                                       atol=1e-6, err_msg=name)


def test_attached_camera_moves_with_link(aloha):
    rng = np.random.default_rng(RNG_SEED + 5)
    q1 = E.random_q(E.aloha_description(), rng)
    q2 = q1.copy()
    q2[aloha.joint_names.index("vx300s_left/wrist_rotate")] += 0.5
    p1, p2 = aloha.camera_poses(q1), aloha.camera_poses(q2)
    assert not np.allclose(p1["left_wrist"], p2["left_wrist"], atol=1e-3)
    np.testing.assert_array_equal(p1["top"], p2["top"])  # fixed camera does not move
    np.testing.assert_allclose(p1["right_wrist"], p2["right_wrist"], atol=1e-12)  # other arm
    # The camera is rigid in its link: T_link_cam is the same at both configurations.
    e1, e2 = aloha.ee_poses(q1)[0], aloha.ee_poses(q2)[0]  # ee_frame == the camera's link
    np.testing.assert_allclose(np.linalg.inv(e1) @ p1["left_wrist"],
                               np.linalg.inv(e2) @ p2["left_wrist"], atol=1e-9)


# ---- layout ------------------------------------------------------------------------------------
def _dims(*spans):
    out = np.zeros(L.CANONICAL_DIM, dtype=bool)
    for a, b in spans:
        out[a:b] = True
    return out


def test_masks_and_ee_types(aloha, ur5e):
    np.testing.assert_array_equal(aloha.mask, _dims((0, 6), (7, 17), (29, 35), (36, 46)))
    np.testing.assert_array_equal(aloha.action_mask, _dims((0, 6), (7, 13), (16, 17), (29, 35),
                                                           (36, 42), (45, 46)))
    np.testing.assert_array_equal(aloha.mask_for("joint"), _dims((0, 6), (16, 17), (29, 35),
                                                                 (45, 46)))
    np.testing.assert_array_equal(ur5e.mask, _dims((0, 6), (7, 16)))
    np.testing.assert_array_equal(ur5e.action_mask, _dims((0, 6), (7, 13)))
    assert aloha.ee_types == [robot_pb2.END_EFFECTOR_TYPE_DUAL_ARM_LEFT,
                              robot_pb2.END_EFFECTOR_TYPE_DUAL_ARM_RIGHT]
    assert ur5e.ee_types == [robot_pb2.END_EFFECTOR_TYPE_SINGLE_ARM]
    assert aloha.n_joints == 16 and ur5e.n_joints == 6
    assert aloha.joint_names == E.aloha_joint_names() and ur5e.joint_names == E.UR5E_JOINTS


def test_encode_state_layout(aloha):
    rng = np.random.default_rng(RNG_SEED + 6)
    q = E.random_q(E.aloha_description(), rng)
    s = aloha.encode_state(q)
    assert s.dtype == np.float32 and s.shape == (80,)
    assert np.all(s[~aloha.mask] == 0)
    n = aloha.joint_names
    for arm, side in enumerate(E.ALOHA_SIDES):
        idx = [n.index(f"vx300s_{side}/{j}") for j in E.ALOHA_ARM_JOINTS]
        np.testing.assert_allclose(s[L.block(arm, slice(0, 6))], q[idx], rtol=1e-7)
        assert s[L.block(arm, L.GRIPPER)] == np.float32(q[n.index(f"vx300s_{side}/left_finger")])
        t = aloha.ee_poses(q)[arm]
        np.testing.assert_allclose(s[L.block(arm, L.EE_POS)], t[:3, 3], atol=1e-6)
        np.testing.assert_allclose(se3.rot6d_to_matrix(s[L.block(arm, L.EE_ROT6D)]), t[:3, :3],
                                   atol=1e-6)


def test_reference_cameras_and_calibration():
    top, _ = codec_for("aloha", "top")
    wrist, _ = codec_for("aloha", ("left_wrist", "right_wrist"))
    base, _ = codec_for("aloha", "")
    uncal = EmbodimentCodec(E.aloha_description(calibrated=False))
    q = E.random_q(E.aloha_description(), np.random.default_rng(RNG_SEED + 7))
    cams = top.camera_poses(q)
    assert top.calibrated() and wrist.calibrated()
    assert not base.calibrated() and not uncal.calibrated()
    assert uncal.arm_calibrated == [False, False]
    for p in top.reference_camera_poses(q):
        np.testing.assert_array_equal(p, cams["top"])
    w = wrist.reference_camera_poses(q)
    np.testing.assert_allclose(w[0], cams["left_wrist"], atol=1e-12)
    np.testing.assert_allclose(w[1], cams["right_wrist"], atol=1e-12)
    for c in (base, uncal):
        for p in c.reference_camera_poses(q):
            np.testing.assert_array_equal(p, np.eye(4))


# ---- decode ------------------------------------------------------------------------------------
def test_joint_decode_takes_slots_and_clips(aloha):
    rng = np.random.default_rng(RNG_SEED + 8)
    desc = E.aloha_description()
    q_obs = E.random_q(desc, rng)
    q_traj = np.array([E.random_q(desc, rng) for _ in range(16)])
    chunk = aloha.encode_actions(q_traj, q_obs, mode="joint")
    assert np.all(chunk[:, ~aloha.mask_for("joint")] == 0)
    out = aloha.decode_chunk(chunk, q_obs, mode="joint")
    assert out.dtype == np.float64 and out.shape == (16, 16)
    n = aloha.joint_names
    mapped = [n.index(f"vx300s_{s}/{j}") for s in E.ALOHA_SIDES
              for j in E.ALOHA_ARM_JOINTS + ["left_finger"]]
    np.testing.assert_allclose(out[:, mapped], q_traj[:, mapped], atol=1e-6)
    # The second finger has no canonical slot: it keeps its observed value.
    for s in E.ALOHA_SIDES:
        k = n.index(f"vx300s_{s}/right_finger")
        np.testing.assert_array_equal(out[:, k], q_obs[k])
    # Out-of-limit slots are clipped; unpopulated dims (hand, reserved) are ignored.
    chunk[:, L.block(0, 0)] = 100.0
    chunk[:, L.block(1, L.GRIPPER)] = -5.0
    chunk[:, L.block(0, L.HAND)] = 1e9
    chunk[:, L.SHARED_OFFSET:] = np.nan
    out = aloha.decode_chunk(chunk, q_obs, mode="joint")
    assert np.all(out[:, n.index("vx300s_left/waist")] == aloha.upper[n.index("vx300s_left/waist")])
    k = n.index("vx300s_right/left_finger")
    assert np.all(out[:, k] == aloha.lower[k])
    assert np.all(out >= aloha.lower) and np.all(out <= aloha.upper)


@pytest.mark.parametrize("platform,reference", REFERENCE_CASES)
def test_ee_decode_reaches_fk_targets(platform, reference):
    """Targets = FK of random nearby configurations; decode -> FK lands within 1 mm."""
    codec, desc = codec_for(platform, reference)
    rng = np.random.default_rng(RNG_SEED + 9)
    for _ in range(3):
        q_obs = E.random_q(desc, rng, margin=0.15)
        q_traj = nearby_trajectory(codec, q_obs, rng)
        targets = [codec.ee_poses(q) for q in q_traj]
        # Build the chunk directly from MODEL.md section 3 (not through encode_actions).
        ee_obs = codec.ee_poses(q_obs)
        refs = codec.reference_camera_poses(q_obs)
        chunk = np.zeros((len(q_traj), 80), dtype=np.float32)
        for i, arm in enumerate(codec.arm_indices):
            t_star = np.array([t[i] for t in targets])
            rv, tr = se3.encode_camera_delta(ee_obs[i], t_star, refs[i][:3, :3])
            chunk[:, L.block(arm, L.EE_POS)] = tr
            chunk[:, L.block(arm, L.EE_ROTVEC)] = rv
        out = codec.decode_chunk(chunk, q_obs, mode="ee")
        assert np.all(np.isfinite(out))
        assert np.all(out >= codec.lower) and np.all(out <= codec.upper)
        for k, q in enumerate(out):
            for reached, target in zip(codec.ee_poses(q), targets[k]):
                assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) < 1e-3
                assert se3.rotation_angle_between(reached[:3, :3], target[:3, :3]) < 1e-3
        assert max(codec.last_decode.position_error_m) < 1e-3


@pytest.mark.parametrize("platform,reference", REFERENCE_CASES)
def test_encode_actions_decode_chunk_round_trip(platform, reference):
    codec, desc = codec_for(platform, reference)
    rng = np.random.default_rng(RNG_SEED + 10)
    q_obs = E.random_q(desc, rng, margin=0.15)
    q_traj = nearby_trajectory(codec, q_obs, rng, horizon=16)
    for mode in ("joint", "ee"):
        chunk = codec.encode_actions(q_traj, q_obs, mode=mode)
        assert chunk.dtype == np.float32 and chunk.shape == (16, 80)
        assert np.all(chunk[:, ~codec.mask_for(mode)] == 0)
        out = codec.decode_chunk(chunk, q_obs, mode=mode)
        if mode == "joint":
            slots = [codec.joint_names.index(j) for a in desc.arms
                     for j in list(a.arm_joints) + ([a.gripper_joint] if a.gripper_joint else [])]
            np.testing.assert_allclose(out[:, slots], q_traj[:, slots], atol=1e-6)
        else:
            for q_dec, q_ref in zip(out, q_traj):
                for a, b in zip(codec.ee_poses(q_dec), codec.ee_poses(q_ref)):
                    assert np.linalg.norm(a[:3, 3] - b[:3, 3]) < 1e-3
                    assert se3.rotation_angle_between(a[:3, :3], b[:3, :3]) < 1e-3
        # The first waypoint equal to q_obs encodes as a zero delta.
        zero = codec.encode_actions(q_obs[None], q_obs, mode="ee")
        np.testing.assert_allclose(zero[0, codec.mask_for("ee") & ~codec.mask_for("joint")], 0,
                                   atol=1e-7)


def test_decode_with_explicit_camera_poses(aloha):
    """cam_poses (extrinsics sent with the frame) override FK, consistently in both directions."""
    rng = np.random.default_rng(RNG_SEED + 11)
    desc = E.aloha_description()
    q_obs = E.random_q(desc, rng, margin=0.15)
    q_traj = nearby_trajectory(aloha, q_obs, rng, horizon=8)
    default = aloha.encode_actions(q_traj, q_obs, mode="ee")
    same = aloha.encode_actions(q_traj, q_obs, mode="ee", cam_poses=aloha.camera_poses(q_obs))
    np.testing.assert_array_equal(default, same)
    tilted = [_random_pose(rng), _random_pose(rng)]
    chunk = aloha.encode_actions(q_traj, q_obs, mode="ee", cam_poses=tilted)
    assert not np.allclose(chunk, default, atol=1e-4)
    out = aloha.decode_chunk(chunk, q_obs, mode="ee", cam_poses=tilted)
    for q_dec, q_ref in zip(out, q_traj):
        for a, b in zip(aloha.ee_poses(q_dec), aloha.ee_poses(q_ref)):
            assert np.linalg.norm(a[:3, 3] - b[:3, 3]) < 1e-3
    with pytest.raises(CodecError, match="cam_poses"):
        aloha.decode_chunk(chunk, q_obs, mode="ee", cam_poses={"left_wrist": np.eye(4)})


def test_unreachable_targets_stay_finite_and_in_limits(ur5e):
    q_obs = E.random_q(E.ur5e_description(), np.random.default_rng(RNG_SEED + 12))
    chunk = np.zeros((4, 80), dtype=np.float32)
    chunk[:, L.EE_POS] = [5.0, -3.0, 4.0]  # metres: far outside the workspace
    chunk[:, L.EE_ROTVEC] = [3.0, 0.0, 0.0]
    out = ur5e.decode_chunk(chunk, q_obs, mode="ee")
    assert np.all(np.isfinite(out)) and np.all(out >= ur5e.lower) and np.all(out <= ur5e.upper)
    assert max(ur5e.last_decode.position_error_m) > 1.0
    assert ur5e.last_decode.unconverged_waypoints == [4]


# ---- errors ------------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["joint", "ee"])
def test_nan_input_raises(aloha, mode):
    q_obs = E.random_q(E.aloha_description(), np.random.default_rng(RNG_SEED + 13))
    chunk = aloha.encode_actions(q_obs[None].repeat(4, 0), q_obs, mode="ee")
    bad = chunk.copy()
    bad[2, L.block(1, L.GRIPPER)] = np.nan
    with pytest.raises(CodecError, match="non-finite value at step 2, dim 45"):
        aloha.decode_chunk(bad, q_obs, mode=mode)
    if mode == "ee":
        bad = chunk.copy()
        bad[0, L.block(0, L.EE_POS)] = np.inf
        with pytest.raises(CodecError, match="non-finite"):
            aloha.decode_chunk(bad, q_obs, mode=mode)
    q_bad = q_obs.copy()
    q_bad[3] = np.nan
    with pytest.raises(CodecError, match="q_obs: non-finite values for joints"):
        aloha.decode_chunk(chunk, q_bad, mode=mode)
    with pytest.raises(CodecError, match="q: non-finite"):
        aloha.encode_state(q_bad)


def test_shape_and_mode_errors(aloha):
    q = np.zeros(16)
    with pytest.raises(CodecError, match=r"expected \[16\]"):
        aloha.encode_state(np.zeros(15))
    with pytest.raises(CodecError, match=r"expected \[H>0, 80\]"):
        aloha.decode_chunk(np.zeros((4, 79)), q)
    with pytest.raises(CodecError, match="mode 'cartesian'"):
        aloha.decode_chunk(np.zeros((4, 80)), q, mode="cartesian")
    with pytest.raises(CodecError, match="q_traj"):
        aloha.encode_actions(np.zeros((4, 3)), q)


def _mutated(fn):
    desc = E.ur5e_description()
    fn(desc)
    return desc


@pytest.mark.parametrize("mutate,message", [
    (lambda d: setattr(d.joints[2], "name", "elbow"), "arm_joints: joint 'elbow_joint' is not among"),
    (lambda d: setattr(d.arms[0], "ee_frame", "tool0"), r"arms\[arm_index=0\].ee_frame: frame 'tool0'"),
    (lambda d: setattr(d.arms[0], "reference_camera", "top"), "reference_camera 'top'"),
    (lambda d: setattr(d.arms[0], "gripper_joint", "finger"), "gripper_joint: joint 'finger'"),
    (lambda d: d.arms[0].arm_joints.append("shoulder_pan_joint"), "already mapped"),
    (lambda d: setattr(d.arms[0], "arm_index", 2), "arm_index must be unique"),
    (lambda d: setattr(d.arms[0], "ee_type", 0), "ee_type is unspecified"),
    (lambda d: setattr(d, "model_uri", "pkg://no_such_package_xyz/robot.xml"), "not installed"),
    (lambda d: setattr(d, "model_uri", "relative/robot.xml"), "must be absolute"),
    (lambda d: setattr(d, "model_uri", "pkg://robosuite/models/nope.xml"), "no such file"),
    (lambda d: setattr(d.joints[0], "max_position", -10.0), "min_position < max_position"),
    (lambda d: setattr(d, "base_frame", "tool_flange"), "base_frame: frame 'tool_flange'"),
    (lambda d: setattr(d.cameras[0].mount.fixed_in_base.rotation, "w", 0.0), "unit quaternion"),
    (lambda d: setattr(d.cameras[1].mount.attached, "link", "hand"), "attached.link: frame 'hand'"),
    (lambda d: d.cameras[0].ClearField("mount"), "calibrated but has no mount"),
])
def test_description_errors_name_the_problem(mutate, message):
    with pytest.raises(CodecError, match=message):
        EmbodimentCodec(_mutated(mutate))


def test_ee_mode_needs_an_ee_frame():
    desc = E.ur5e_description()
    desc.arms[0].ee_frame = ""
    codec = EmbodimentCodec(desc)
    assert not codec.mask[7:16].any() and not codec.action_mask[7:16].any()
    codec.decode_chunk(np.zeros((2, 80)), np.zeros(6), mode="joint")
    with pytest.raises(CodecError, match="no ee_frame"):
        codec.decode_chunk(np.zeros((2, 80)), np.zeros(6), mode="ee")


def test_uncalibrated_cameras_may_omit_extrinsics():
    desc = E.ur5e_description(calibrated=False)
    desc.cameras[0].ClearField("mount")
    desc.cameras[1].mount.attached.ClearField("link_to_camera")
    codec = EmbodimentCodec(desc)
    assert not codec.calibrated()
    np.testing.assert_array_equal(codec.reference_camera_poses(np.zeros(6))[0], np.eye(4))
    np.testing.assert_array_equal(codec.camera_poses(np.zeros(6))["front"], np.eye(4))


def test_base_frame_may_be_a_fixed_model_body():
    """Poses are relative to base_frame; the UR5e's 'base' body sits at the world origin."""
    desc = E.ur5e_description()
    desc.base_frame = "base"
    codec = EmbodimentCodec(desc)
    q = E.random_q(desc, np.random.default_rng(RNG_SEED + 14))
    np.testing.assert_allclose(codec.encode_state(q), EmbodimentCodec(E.ur5e_description())
                               .encode_state(q), atol=1e-7)
    desc.base_frame = "wrist_1_link"
    with pytest.raises(CodecError, match="must be fixed"):
        EmbodimentCodec(desc)


# ---- timing ------------------------------------------------------------------------------------
def measure_timings(repeats: int = 20) -> dict[str, float]:
    """Median wall time (ms) of encode_state and decode_chunk (H=32) per embodiment and mode."""
    out = {}
    rng = np.random.default_rng(RNG_SEED + 15)
    for platform in ("aloha", "ur5e"):
        codec, desc = codec_for(platform, "top" if platform == "aloha" else "front")
        q_obs = E.random_q(desc, rng, margin=0.15)
        q_traj = nearby_trajectory(codec, q_obs, rng, horizon=32)
        chunk = codec.encode_actions(q_traj, q_obs, mode="ee")
        cases = {
            "encode_state": lambda: codec.encode_state(q_obs),
            "encode_actions_ee_H32": lambda: codec.encode_actions(q_traj, q_obs, mode="ee"),
            "decode_joint_H32": lambda: codec.decode_chunk(chunk, q_obs, mode="joint"),
            "decode_ee_H32": lambda: codec.decode_chunk(chunk, q_obs, mode="ee"),
        }
        for name, fn in cases.items():
            fn()
            samples = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                fn()
                samples.append(time.perf_counter() - t0)
            out[f"{platform}/{name}"] = 1e3 * float(np.median(samples))
    return out


def test_timing_budget():
    """Loose bounds (shared 2-core CI machine); real numbers: `python tests/test_codec.py`."""
    t = measure_timings(repeats=5)
    assert t["aloha/encode_state"] < 5.0, t
    assert t["aloha/decode_joint_H32"] < 5.0, t
    assert t["aloha/decode_ee_H32"] < 200.0, t


if __name__ == "__main__":
    for key, ms in measure_timings(repeats=50).items():
        print(f"{key:32s} {ms:9.3f} ms")
    sys.exit(0)
