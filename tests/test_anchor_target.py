"""Anchored translation (`ExpertConfig.anchor_target` / `anchor_carry` / `anchor_height`,
`tether_expert.anchor`): on the real recording and the real UR5e kinematics, the anchored
translation is the commanded hand position relative to the target at the hand's height while
the gripper is open, and (with anchor_carry) its base-frame position while it is closed; with
anchor_height the height is the hand's z in the base frame; otherwise it is unchanged;
sampling adds exactly that shift back (and aims an RTC prefix under it);
training subtracts the same shift from the demonstrated chunk, and with anchor_yaw turns a
reaching arm's rotation back by its turn to the target's yaw, a carrying arm's by its turn to
yaw 0 (the ALOHA side: tests/test_anchor_yaw.py); an anchored checkpoint is served by the real
processes; and the configurations that cannot work are refused."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from test_training import _serve_one_request, _small_cfg, recording  # noqa: F401 (fixture)


@pytest.fixture(scope="module")
def ee_dataset(recording):  # noqa: F811 (the imported fixture)
    from tether_training.dataset import DatasetConfig, EpisodeDataset

    return EpisodeDataset(str(recording), DatasetConfig(chunk_len=32, image_size=160, stride=4,
                                                        action_mode="ee"))


def _with_gripper(s, value: float):
    state = s.state.copy()
    state[16] = value
    return dataclasses.replace(s, state=state)


UNIT = (-np.ones(80), np.ones(80))   # action quantiles for which normalised == metres
GRIP = (np.zeros(80), np.full(80, 0.04))   # the UR5e finger's range at the gripper slot


def _norm_state(s):
    from tether_expert.normalize import NormStats

    return NormStats(*GRIP).normalize(np.where(s.state_mask, s.state, 0.0))


def test_anchored_translation_is_the_hand_relative_to_the_target(ee_dataset) -> None:
    from tether_expert.anchor import anchor_offset, gripper_open

    s = _with_gripper(ee_dataset[len(ee_dataset) // 2], 0.04)   # open
    codec = ee_dataset.episodes[0].codec
    target = np.array([0.52, -0.08, 1.0, 0.0])
    sn = _norm_state(s)
    assert gripper_open(sn, 0)
    shift = anchor_offset(s.state, sn, target, s.reference_poses, s.calibrated, s.blocks, *UNIT)
    assert np.flatnonzero(shift).tolist() in ([7, 8, 9], [7, 8]), "translation slots only"
    # Real FK of the demonstrated joints: the anchored value, turned back into base axes, is
    # the commanded hand position minus (target x, target y, hand height at observation).
    q_obs = ee_dataset.episodes[0].joints[len(ee_dataset) // 2]
    v = s.step_valid
    p_cmd = np.array([codec.ee_poses(q)[0][:3, 3] for q in codec.decode_chunk(
        s.actions, q_obs, mode="joint")[v]])
    rot = s.reference_poses[0][:3, :3]
    anchored = s.actions[v][:, 7:10] - shift[7:10]
    above = np.array([target[0], target[1], s.state[9]])
    np.testing.assert_allclose(anchored @ rot.T, p_cmd - above, atol=2e-3)
    # a closed gripper (carrying) or no target: nothing is shifted
    closed = _with_gripper(s, 0.025)
    assert not gripper_open(_norm_state(closed), 0)
    assert not anchor_offset(closed.state, _norm_state(closed), target, s.reference_poses,
                             s.calibrated, s.blocks, *UNIT).any()
    assert not anchor_offset(s.state, sn, None, s.reference_poses, s.calibrated, s.blocks,
                             *UNIT).any()
    # with anchor_carry a closed arm is anchored at the base origin: its horizontal position
    carried = anchor_offset(closed.state, _norm_state(closed), target, s.reference_poses,
                            s.calibrated, s.blocks, *UNIT, carry=True)
    np.testing.assert_allclose((s.actions[v][:, 7:10] - carried[7:10]) @ rot.T,
                               p_cmd - [0.0, 0.0, s.state[9]], atol=2e-3)
    assert not anchor_offset(s.state, sn, target, s.reference_poses, s.calibrated, s.blocks,
                             *UNIT, reach=False, carry=True).any(), "carry leaves open arms"
    # with anchor_height the height is anchored at the base frame's z = 0: the hand's height
    high = anchor_offset(s.state, sn, target, s.reference_poses, s.calibrated, s.blocks, *UNIT,
                         height=True)
    np.testing.assert_allclose((s.actions[v][:, 7:10] - high[7:10]) @ rot.T,
                               p_cmd - [target[0], target[1], 0.0], atol=2e-3)
    high_c = anchor_offset(closed.state, _norm_state(closed), target, s.reference_poses,
                           s.calibrated, s.blocks, *UNIT, carry=True, height=True)
    np.testing.assert_allclose((s.actions[v][:, 7:10] - high_c[7:10]) @ rot.T, p_cmd, atol=2e-3)
    assert not anchor_offset(closed.state, _norm_state(closed), target, s.reference_poses,
                             s.calibrated, s.blocks, *UNIT, height=True).any(), \
        "height anchors only anchored arms"
    # uncalibrated: base-frame axes, as the codec encodes deltas then
    base = anchor_offset(s.state, sn, target, s.reference_poses, False, s.blocks, *UNIT)
    np.testing.assert_allclose(base[7:10], [target[0] - s.state[7], target[1] - s.state[8], 0],
                               atol=1e-9)


def _policy_inputs(s, target, rng):
    from tether_expert.sampling import PolicyInputs

    return PolicyInputs(state=s.state, mask=s.action_mask, state_mask=s.state_mask,
                        ee_types=s.ee_types, calibrated=s.calibrated,
                        visual_tokens=rng.normal(0, 1, (12, 128)).astype(np.float32),
                        visual_camera_index=np.zeros(12, np.int64),
                        visual_patch_coords=rng.uniform(0, 1, (12, 2)).astype(np.float32),
                        language_tokens=rng.normal(0, 1, (5, 128)).astype(np.float32),
                        camera_poses=s.camera_poses, reference_poses=s.reference_poses,
                        target=target)


def _assert_shifted(a, b, shift_m, stats) -> None:
    """Chunk `a` is chunk `b` with `shift_m` (metres) added to the translation slots of every
    row, wherever the shifted value lies inside the normalised clip ([-1, 1]: sampling clips
    there, and the shift depends on the recorded state); most of it must."""
    a_n = stats.normalize_action(a, clip=False)[:, 7:10]
    inside = np.abs(a_n) < 0.999
    assert inside.mean() > 0.75, f"the clip hides most of the shift ({inside.mean():.0%} inside)"
    np.testing.assert_allclose((a[:, 7:10] - b[:, 7:10])[inside],
                               np.broadcast_to(shift_m, (len(a), 3))[inside], atol=1e-5)


def test_sampling_adds_the_shift_back_and_aims_the_rtc_prefix_under_it(ee_dataset) -> None:
    import torch

    from tether_expert.anchor import anchor_offset
    from tether_expert.checkpoint import build_policy, policy_preset
    from tether_expert.normalize import NormStats
    from tether_expert.sampling import RtcConfig, sample

    pc = policy_preset("tiny")
    pc = dataclasses.replace(pc, action_mode="ee", expert=dataclasses.replace(
        pc.expert, target_input=True, anchor_target=True))
    anchored = build_policy(pc, seed=3).expert
    plain = build_policy(dataclasses.replace(pc, expert=dataclasses.replace(
        pc.expert, anchor_target=False)), seed=3).expert
    plain.load_state_dict(anchored.state_dict())     # the same weights: only the frame differs
    stats = NormStats(*GRIP, action_q01=np.full(80, -0.3), action_q99=np.full(80, 0.3))
    rng = np.random.default_rng(0)
    s = _with_gripper(ee_dataset[len(ee_dataset) // 2], 0.04)
    # 6 cm from the hand: the shift stays well inside the clip of the normalised chunk
    target = np.array([s.state[7] + 0.05, s.state[8] - 0.03, 1.0, 0.0])
    inp = _policy_inputs(s, target, rng)
    with torch.no_grad():
        a = sample(anchored, inp, stats, noise_scale=0.0)
        b = sample(plain, inp, stats, noise_scale=0.0)
    want = anchor_offset(s.state, stats.normalize(s.state), target, s.reference_poses,
                         s.calibrated, s.blocks, *stats.action_range())[7:10] * 0.3
    assert np.linalg.norm(want) > 0.04
    _assert_shifted(a, b, want, stats)
    other = np.ones(80, bool)
    other[7:10] = False
    np.testing.assert_allclose(a[:, other], b[:, other], atol=1e-6)
    # closed gripper: the anchored expert samples what the plain one does
    closed = _policy_inputs(_with_gripper(s, 0.025), target, rng)
    np.testing.assert_allclose(sample(anchored, closed, stats, noise_scale=0.0),
                               sample(plain, closed, stats, noise_scale=0.0), atol=1e-6)
    # anchor_carry: a closed arm is shifted to its base-frame position, target or not (it can
    # be tens of centimetres: wider action quantiles keep it inside the clip)
    carry = build_policy(dataclasses.replace(pc, expert=dataclasses.replace(
        pc.expert, anchor_carry=True)), seed=3).expert
    carry.load_state_dict(anchored.state_dict())
    closed_s = _with_gripper(s, 0.025)
    wide = NormStats(*GRIP, action_q01=np.full(80, -1.0), action_q99=np.full(80, 1.0))
    want_c = anchor_offset(closed_s.state, wide.normalize(closed_s.state), None,
                           s.reference_poses, s.calibrated, s.blocks, *wide.action_range(),
                           reach=False, carry=True)[7:10]   # half range 1 m: metres
    assert np.linalg.norm(want_c) > 0.02, "the hand is away from the base origin"
    closed_nt = _policy_inputs(closed_s, None, rng)
    _assert_shifted(sample(carry, closed_nt, wide, noise_scale=0.0),
                    sample(plain, closed_nt, wide, noise_scale=0.0), want_c, wide)
    # anchor_height: an open arm's height is shifted to the hand's base-frame z as well
    high = build_policy(dataclasses.replace(pc, expert=dataclasses.replace(
        pc.expert, anchor_height=True)), seed=3).expert
    high.load_state_dict(anchored.state_dict())
    want_h = anchor_offset(s.state, wide.normalize(s.state), target, s.reference_poses,
                           s.calibrated, s.blocks, *wide.action_range(), height=True)[7:10]
    assert np.linalg.norm(want_h) > np.linalg.norm(want) + 0.05, "the hand is above the table"
    _assert_shifted(sample(high, inp, wide, noise_scale=0.0),
                    sample(plain, inp, wide, noise_scale=0.0), want_h, wide)
    # RTC: the prefix is canonical, so the anchored sampler must shift it too, or guidance
    # would pull the executed steps towards prefix - shift (a 6 cm jump at the chunk's start)
    prefix = b.copy()
    prefix[:, 7:10] += np.array([0.02, -0.01, 0.0])
    rtc = RtcConfig(prefix=prefix, prefix_start_step=0, delay_steps=8, execution_horizon=8,
                    schedule="hard", jacobian="identity", beta=5.0)
    guided = sample(anchored, inp, stats, noise_scale=0.0, rtc=rtc, num_steps=10)
    err = np.linalg.norm(guided[:8, 7:10] - prefix[:8, 7:10], axis=1).max()
    print(f"\nanchored RTC: prefix steps within {err * 1e3:.1f} mm of the prefix (shift "
          f"{np.linalg.norm(want) * 1e3:.0f} mm)")
    assert err < 0.25 * np.linalg.norm(want), err


def test_training_subtracts_the_shift_and_serves_anchored(recording, tmp_path,  # noqa: F811
                                                          monkeypatch) -> None:
    from tether_expert.anchor import anchor_offset, turn_chunk, yaw_turns
    from tether_expert.checkpoint import load_checkpoint
    from tether_expert.model.packing import unpack
    from tether_schemas.tensors import from_tensor
    from tether_training.forward import collate, reaches_target
    from tether_training.train import TrainError, Trainer, initial_policy

    with pytest.raises(TrainError, match="anchor_target"):
        _small_cfg(recording, tmp_path / "x", text_first=True, target_token=True,
                   target_input=True, anchor_target=True)              # joint mode
    with pytest.raises(TrainError, match="anchor_target"):
        _small_cfg(recording, tmp_path / "y", action_mode="ee", anchor_target=True)
    with pytest.raises(TrainError, match="anchor_carry"):
        _small_cfg(recording, tmp_path / "z", anchor_carry=True)         # joint mode
    with pytest.raises(TrainError, match="anchor_height"):
        _small_cfg(recording, tmp_path / "w", action_mode="ee", anchor_height=True)
    with pytest.raises(TrainError, match="anchor_receiver"):
        _small_cfg(recording, tmp_path / "v", action_mode="ee", anchor_carry=True,
                   anchor_receiver="left")
    with pytest.raises(TrainError, match="anchor_yaw"):
        _small_cfg(recording, tmp_path / "t", action_mode="ee", anchor_carry=True,
                   anchor_yaw=True)
    kw = dict(steps=2, text_first=True, target_token=True, target_input=True, action_mode="ee")
    with pytest.raises(TrainError, match="anchor_receiver 'up'"):
        _small_cfg(recording, tmp_path / "u", anchor_target=True, anchor_receiver="up", **kw)
    # (a single arm is no dual-arm side: anchor_receiver leaves it as it is; the dual-arm
    # case is in tests/test_anchor_receiver.py)
    tr = Trainer(_small_cfg(recording, tmp_path / "a", anchor_target=True, anchor_carry=True,
                            anchor_height=True, anchor_receiver="left", anchor_yaw=True, **kw))
    assert tr.expert.cfg.anchor_target and tr.expert.cfg.anchor_carry and \
        tr.expert.cfg.anchor_height and tr.expert.cfg.anchor_receiver == "left" and \
        tr.expert.cfg.anchor_yaw
    stats = tr.policy.stats["robot_ur5e"]
    # The sinusoid's gripper need not reach either end of its range: every other sample is
    # given a fully open one (the quantile's top), the rest a closed one (its bottom).
    get = type(tr.ds).__getitem__
    monkeypatch.setattr(type(tr.ds), "__getitem__", lambda ds, i: _with_gripper(
        get(ds, i), stats.q99[16] if i % 2 == 0 else stats.q01[16]))
    idx = list(range(0, len(tr.ds), 3))[:8]    # odd and even indices
    samples = [tr.ds[i] for i in idx]
    b = tr.make_batch(idx, train=False)                  # exact targets, none dropped
    plain = collate(samples, tr.policy.stats, 40, b.prompts, relative_joints=False)
    opened = turned = 0
    rot = slice(10, 13)                                           # the rotation slots
    for i, s in enumerate(samples):
        diff = (plain.actions[i] - b.actions[i]).numpy()[:, 0]    # [H, 40]
        keep = np.r_[0:10, 13:40]                                  # all but the rotation
        assert np.allclose(diff[:, keep], diff[0, keep], atol=1e-6), "one shift per chunk"
        sn = stats.normalize(np.where(s.state_mask, s.state, 0.0))
        want = anchor_offset(s.state, sn, s.target, s.reference_poses, s.calibrated, s.blocks,
                             *stats.action_range(), carry=True, height=True)
        np.testing.assert_allclose(diff[0, keep], np.concatenate([want[:29], np.zeros(11)])[keep],
                                   atol=1e-5)
        assert np.abs(want).max() > 0, "every sample is anchored: open at the target, " \
            "closed at the base origin"
        opened += reaches_target(s, tr.policy.stats)
        # the yaw anchor: the demonstrated rotation turned by -D (anchor.py), D the turn to
        # the target's yaw while reaching, to yaw 0 while carrying
        (d,) = yaw_turns(s.state, sn, s.target, s.blocks, s.ee_types, carry=True)
        y = stats.unnormalize_action(unpack(plain.actions[i], s.blocks).double().numpy())
        modelled = stats.normalize_action(turn_chunk(y, [d], s.reference_poses, s.calibrated,
                                                     s.blocks, -1.0), clip=False)
        np.testing.assert_allclose(b.actions[i].numpy()[:, 0, rot], modelled[:, rot], atol=1e-4)
        turned += d != 0.0
    print(f"\n{opened} of {len(samples)} samples with the gripper open, {turned} turned")
    assert len(samples) > opened >= len(samples) // 2, opened
    assert turned == len(samples), turned       # reaching or carrying, every one is turned
    monkeypatch.undo()
    assert np.isfinite(tr.step())
    ck = tr.save()
    assert json.loads((Path(ck) / "config.json").read_text())["expert"]["anchor_target"]
    # an anchored checkpoint is served by the real VLM encoder and action expert processes
    reply = _serve_one_request(ck, recording, tmp_path / "logs", noise_scale=0.0)
    assert np.isfinite(from_tensor(reply.canonical)).all()
    # and --init from a checkpoint without it turns it on (it has no weights to add)
    bare = tmp_path / "bare"
    shutil.copytree(ck, bare, ignore=shutil.ignore_patterns("logs*", "step-*"))
    cfg = json.loads((bare / "config.json").read_text())
    cfg["expert"]["anchor_target"] = cfg["expert"]["anchor_carry"] = False
    cfg["expert"]["anchor_height"] = False
    cfg["expert"]["anchor_receiver"] = ""
    cfg["expert"]["anchor_yaw"] = False
    (bare / "config.json").write_text(json.dumps(cfg))
    assert not load_checkpoint(bare, expert=True).cfg.expert.anchor_target
    pol = initial_policy(str(bare), 0, action_mode="ee", target_token=True, text_first=True,
                         target_input=True, anchor_target=True)
    assert pol.cfg.expert.anchor_target and not pol.cfg.expert.anchor_carry
    pol = initial_policy(str(bare), 0, action_mode="ee", anchor_carry=True)
    assert pol.expert.cfg.anchor_carry and not pol.expert.cfg.anchor_target
    pol = initial_policy(str(bare), 0, action_mode="ee", anchor_carry=True, anchor_height=True)
    assert pol.expert.cfg.anchor_height and not pol.expert.cfg.anchor_target
    pol = initial_policy(str(bare), 0, action_mode="ee", target_token=True, text_first=True,
                         target_input=True, anchor_target=True, anchor_receiver="left")
    assert pol.expert.cfg.anchor_receiver == "left" and not pol.expert.cfg.anchor_carry
    pol = initial_policy(str(bare), 0, action_mode="ee", target_token=True, text_first=True,
                         target_input=True, anchor_target=True, anchor_yaw=True)
    assert pol.expert.cfg.anchor_yaw and not pol.expert.cfg.anchor_receiver
