"""End-effector ("ee") action mode (MODEL.md section 3) through training and serving, on a
short real recording (the same one test_training.py records): the dataset's camera-frame deltas
agree with forward kinematics and round-trip through the codec's IK, their normalisation is their
own while joints stay shared, an ee-trained checkpoint is served by the real processes (IK by
default, joint slots on request), a joint-trained one refuses ee decoding but fine-tunes into
ee mode, and the RTC prefix's ee slots are re-expressed from the new observation.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from test_training import _serve_one_request, _small_cfg, recording  # noqa: F401 (fixture)


@pytest.fixture(scope="module")
def datasets(recording):  # noqa: F811 (the imported fixture)
    from tether_training.dataset import DatasetConfig, EpisodeDataset

    def ds(mode):
        return EpisodeDataset(str(recording), DatasetConfig(chunk_len=32, image_size=160,
                                                            stride=4, action_mode=mode))
    return ds("joint"), ds("ee")


def _ee_dims():
    from tether_expert.codec import layout as L

    m = np.zeros(80, bool)
    m[L.block(0, L.EE_POS)] = m[L.block(0, L.EE_ROTVEC)] = True
    return m


def test_ee_samples_are_camera_frame_deltas_that_fk_and_ik_agree_with(datasets) -> None:
    from tether_expert.codec import layout as L

    dj, de = datasets
    codec = de.episodes[0].codec
    ee = _ee_dims()
    worst_fk = worst_ik = moved = 0.0
    for i in (0, len(de) // 3, len(de) // 2, 2 * len(de) // 3):
        sj, se = dj[i], de[i]
        assert np.array_equal(se.action_mask, sj.action_mask | ee)
        assert np.array_equal(se.actions[:, ~ee], sj.actions[:, ~ee])  # joints, gripper: same
        q_obs = de.episodes[0].joints[i]
        v = se.step_valid
        q_cmd = codec.decode_chunk(sj.actions, q_obs, mode="joint")[v]
        p_cmd = np.array([codec.ee_poses(q)[0][:3, 3] for q in q_cmd])
        # MODEL.md 3: translation = R_c_e . t_e_e* = R_c_base (p* - p), the camera at q_obs
        r_base_c = se.reference_poses[0][:3, :3]
        want = (p_cmd - se.state[L.block(0, L.EE_POS)]) @ r_base_c   # rows: R_c_base @ d
        got = se.actions[v][:, L.block(0, L.EE_POS)]
        worst_fk = max(worst_fk, float(np.abs(got - want).max()))
        # and IK of the deltas lands the tool where the joint targets put it
        q_ik = codec.decode_chunk(se.actions, q_obs, mode="ee")[v]
        p_ik = np.array([codec.ee_poses(q)[0][:3, 3] for q in q_ik])
        worst_ik = max(worst_ik, float(np.linalg.norm(p_ik - p_cmd, axis=1).max()))
        moved = max(moved, float(np.abs(got).max()))
    print(f"\nee deltas up to {moved * 1e3:.0f} mm; vs FK: max {worst_fk * 1e3:.3f} mm; IK "
          f"round trip: max {worst_ik * 1e3:.2f} mm")
    assert moved > 0.01, "the sinusoid moves the tool: the deltas cannot all be 0"
    assert worst_fk < 1e-4, worst_fk       # float32 storage
    assert worst_ik < 3e-3, worst_ik       # the codec's IK tolerance


def test_ee_slots_get_their_own_normalisation_and_joints_stay_shared(datasets, tmp_path) -> None:
    from tether_expert.normalize import NormStats, StatsError, load_stats, save_stats
    from tether_training.stats import compute_stats

    dj, de = datasets
    sj, se = compute_stats(dj, dj.platforms)["robot_ur5e"], compute_stats(de, de.platforms)[
        "robot_ur5e"]
    assert not sj.separate_actions and se.separate_actions
    # states normalise exactly as before, and the joint slots of actions with them
    np.testing.assert_array_equal(se.q01, sj.q01)
    np.testing.assert_array_equal(se.q99, sj.q99)
    ee = _ee_dims()
    np.testing.assert_array_equal(se.action_q01[~ee], se.q01[~ee])
    # the deltas span their own [-1, 1]; with the state's quantiles (the absolute pose) they
    # would sit squeezed off-centre
    a = np.concatenate([de[i].actions[de[i].step_valid] for i in range(len(de))])[:, ee]
    own = se.normalize_action(_embed(a, ee), clip=False)[:, ee]
    state_units = se.normalize(_embed(a, ee), clip=False)[:, ee]
    lo, hi = np.quantile(own, 0.01, axis=0), np.quantile(own, 0.99, axis=0)
    print(f"\nee deltas normalised: 1-99 % per dim {np.round(lo, 2)} .. {np.round(hi, 2)} "
          f"with their own quantiles; centres {np.round(np.median(state_units, axis=0), 2)} "
          f"with the state's")
    np.testing.assert_allclose(lo, -1.0, atol=0.05)
    np.testing.assert_allclose(hi, 1.0, atol=0.05)
    # stats.json keeps them; a half-written pair is refused with the embodiment named
    save_stats(tmp_path / "stats.json", {"robot_ur5e": se})
    back = load_stats(tmp_path / "stats.json")["robot_ur5e"]
    np.testing.assert_array_equal(back.action_q99, se.action_q99)
    data = json.loads((tmp_path / "stats.json").read_text())
    del data["embodiments"]["robot_ur5e"]["action_q99"]
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(StatsError, match="robot_ur5e"):
        load_stats(tmp_path / "bad.json")
    with pytest.raises(StatsError, match="together"):
        NormStats(se.q01, se.q99, se.action_q01, None)


def _embed(cols: np.ndarray, dims: np.ndarray) -> np.ndarray:
    out = np.zeros((len(cols), 80))
    out[:, dims] = cols
    return out


@pytest.mark.timeout(600)  # training plus two served stacks: about 2 min on an idle 2-core VM
def test_ee_policy_trains_and_is_served_with_ik_and_a_joint_one_refuses_then_finetunes(
        recording, tmp_path) -> None:  # noqa: F811 (the imported fixture)
    from tether_expert.checkpoint import load_checkpoint
    from tether_expert.service import PolicyService, ServiceConfig
    from tether_schemas.tensors import from_tensor
    from tether_schemas.v1.policy_pb2 import ActionMode
    from tether_training.procs import loopback
    from tether_training.train import Trainer, TrainError, initial_policy

    tr = Trainer(_small_cfg(recording, tmp_path / "ee", aux_weight=0.0, action_mode="ee"))
    for _ in range(3):
        assert np.isfinite(tr.step())
    out = tr.save()
    pol = load_checkpoint(out, expert=True)
    assert pol.cfg.action_mode == "ee" and pol.stats["robot_ur5e"].separate_actions
    ee = _ee_dims()

    reply = _serve_one_request(out, recording, tmp_path / "logs-ee")   # the checkpoint's: ee
    assert reply.mode == ActionMode.ACTION_MODE_END_EFFECTOR
    canonical, wp = from_tensor(reply.canonical), from_tensor(reply.waypoints)
    assert np.abs(canonical[:, ee]).max() > 0, "an ee policy fills its ee slots"
    codec = load_codec(recording)
    # its joint slots are the IK solution that is executed (the next RTC prefix derives from
    # them); the UR5e's 6 arm joints and its gripper are slots 0-5 and 16
    np.testing.assert_allclose(canonical[:, :6], wp[:, :6], atol=1e-5)
    assert np.all(wp >= codec.lower - 1e-9) and np.all(wp <= codec.upper + 1e-9)
    reply_j = _serve_one_request(out, recording, tmp_path / "logs-j", action_mode="joint")
    assert reply_j.mode == ActionMode.ACTION_MODE_JOINT

    joint = Trainer(_small_cfg(recording, tmp_path / "joint", steps=1, aux_weight=0.0))
    joint.step()
    jout = joint.save()
    with pytest.raises(ValueError, match="trained in 'joint' mode"):
        PolicyService(load_checkpoint(jout, expert=True),
                      ServiceConfig(model_id="tiny", vlm_model="tiny", action_mode="ee"))
    # the process says so and exits 2 before it opens a session
    r = subprocess.run([sys.executable, "-m", "tether_expert", "--model", "tiny",
                        "--checkpoint", str(jout), "--action-mode", "ee",
                        "--listen", loopback()], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "trained in 'joint' mode" in r.stderr, (r.returncode, r.stderr)
    # ... but it fine-tunes into ee mode: its weights and state normalisation stay, and the
    # actions' ee slots get the dataset's own quantiles
    ft = Trainer(_small_cfg(recording, tmp_path / "ft", steps=1, aux_weight=0.0,
                            init=str(jout), action_mode="ee"))
    assert np.isfinite(ft.step())
    ft_pol = load_checkpoint(ft.save(), expert=True)
    assert json.loads((Path(ft.cfg.out) / "config.json").read_text())["action_mode"] == "ee"
    j_stats, ft_stats = pol_stats(jout), ft_pol.stats["robot_ur5e"]
    ee_stats = pol.stats["robot_ur5e"]   # from scratch in ee mode on the same recording
    assert ft_pol.cfg.action_mode == "ee" and ft_stats.separate_actions
    np.testing.assert_array_equal(ft_stats.q01, j_stats.q01)
    np.testing.assert_array_equal(ft_stats.q99, j_stats.q99)
    np.testing.assert_array_equal(ft_stats.action_q01[ee], ee_stats.action_q01[ee])
    np.testing.assert_array_equal(ft_stats.action_q01[~ee], j_stats.q01[~ee])
    # an ee checkpoint does not go back to joint mode
    with pytest.raises(TrainError, match="trained in 'ee' mode"):
        initial_policy(str(out), 0, action_mode="joint")


def pol_stats(path):
    from tether_expert.checkpoint import load_checkpoint

    return load_checkpoint(path, expert=True).stats["robot_ur5e"]


def load_codec(recording: Path):
    from tether_expert.codec import EmbodimentCodec
    from tether_recorder.reader import open_episodes

    ep = [e for e in open_episodes(recording, decode_images=False) if e.description][-1]
    return EmbodimentCodec(ep.description)


def test_rtc_prefix_ee_slots_are_reexpressed_from_the_new_observation(datasets) -> None:
    from tether_expert.service import PolicyService

    _, de = datasets
    e = de.episodes[0]
    codec, q = e.codec, e.joints
    a = len(q) // 3                            # mid-motion (the sinusoid starts after a hold)
    b = a + 6
    traj = q[a + 1:a + 9]                     # where the previous chunk planned to go
    prev = codec.encode_actions(traj, q[a], mode="ee")   # its deltas: from the pose at a
    ee = _ee_dims()
    same = PolicyService._prefix_at(codec, prev, q[a])
    np.testing.assert_allclose(same, prev, atol=2e-5)
    moved = PolicyService._prefix_at(codec, prev, q[b])
    want = codec.encode_actions(traj, q[b], mode="ee")
    np.testing.assert_allclose(moved[:, ee], want[:, ee], atol=2e-5)
    np.testing.assert_array_equal(moved[:, ~ee], prev[:, ~ee])
    shift = np.abs(moved[:, ee] - prev[:, ee]).max()
    print(f"\nthe arm moved between the observations: prefix ee slots shifted by up to "
          f"{shift:.3f} (m / rad)")
    assert shift > 0.01
