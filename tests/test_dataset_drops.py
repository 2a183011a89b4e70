"""What the dataset drops from a demonstration, on the real recording of test_training.py (a
demonstration through the real gateway, smoother and recorder): deliberate perturbations
(`DatasetConfig.drop_perturbations`), the samples before a missed grasp
(`drop_missed_grasps`) and the retry's rise after it (`drop_retry_rise`). The marking and
the retry themselves, through the real stack, are in test_scripted_pick.py."""

from __future__ import annotations

import numpy as np
import pytest
from test_training import recording  # noqa: F401 (fixture)


def test_samples_before_a_deliberate_perturbation_are_dropped(recording  # noqa: F811
                                                              ) -> None:
    """`tether demos --correct-fraction`: the chunks of an approach aimed off on purpose carry
    PERTURBATION_MODEL_ID. The samples observed before the last of them are dropped (they
    would teach aiming off); the rest are kept as they were. Unmarked episodes lose nothing."""
    from dataclasses import replace

    from tether_recorder.reader import open_episodes
    from tether_sim.demonstrator import PERTURBATION_MODEL_ID
    from tether_training.dataset import (
        DatasetConfig, _Codecs, _episode_samples, perturbation_end_ns,
    )

    ep = [e for e in open_episodes(recording) if e.description][-1]
    assert perturbation_end_ns(ep) is None and len(ep.chunks) > 10
    cut = len(ep.chunks) // 3
    # marked: the leading third, and the last chunk, as when the next episode's first chunk
    # is filed at the end of this one (the recorder polls episode/status): only the lead counts
    ids = tuple(PERTURBATION_MODEL_ID if i < cut or i == len(ep.chunks) - 1 else m
                for i, m in enumerate(ep.chunks.model_id))
    marked = replace(ep, chunks=replace(ep.chunks, model_id=ids))
    t_end = perturbation_end_ns(marked)
    assert t_end == int(ep.chunks.time_ns[cut - 1])
    tail_only = ("scripted",) * (len(ep.chunks) - 1) + (PERTURBATION_MODEL_ID,)
    assert perturbation_end_ns(replace(ep, chunks=replace(ep.chunks, model_id=tail_only))) \
        is None

    cfg = DatasetConfig(chunk_len=32, image_size=160, stride=4)
    codec = _Codecs()(ep.description)
    full = _episode_samples(ep, "rec", 0, cfg, codec)
    kept = _episode_samples(marked, "rec", 0, cfg, codec)
    same = _episode_samples(marked, "rec", 0, replace(cfg, drop_perturbations=False), codec)
    np.testing.assert_array_equal(same.steps, full.steps)
    dt_ns = 1e9 / ep.description.policy_rate_hz
    t_first = max([int(ep.cameras[c].time_ns[0]) for c in full.cameras] +
                  [int(ep.command_time_ns[0]), int(ep.time_ns[0])])
    t_obs = t_first + full.steps * dt_ns
    np.testing.assert_array_equal(kept.steps, full.steps[t_obs >= t_end])
    assert 0 < len(kept.steps) < len(full.steps)
    np.testing.assert_array_equal(kept.actions, full.actions[t_obs >= t_end])


def test_samples_before_a_missed_grasp_are_dropped(
        recording,  # noqa: F811
) -> None:
    """A gripper command that closes, reopens and closes again is a missed grasp and a retry:
    the samples observed before the first close reached closed are dropped (they would teach
    the miss), the rest are kept; one close drops nothing. `successful_only` skips the
    (unsuccessful) sinusoid episode."""
    from dataclasses import replace

    from tether_recorder.reader import open_episodes
    from tether_training.dataset import (
        DatasetConfig, DatasetError, EpisodeDataset, _Codecs, _episode_samples,
        missed_grasp_end_ns,
    )

    ep = [e for e in open_episodes(recording) if e.description][-1]
    desc = ep.description
    g = list(ep.joint_names).index(desc.arms[0].gripper_joint)
    lo = next(j.min_position for j in desc.joints if j.name == desc.arms[0].gripper_joint)
    n = len(ep.command_time_ns)
    m1, m2, m3 = n // 5, 2 * n // 5, 3 * n // 5
    once, twice = ep.command_position.copy(), ep.command_position.copy()
    once[m1:, g] = lo
    twice[m1:m2, g], twice[m3:, g] = lo, lo
    assert missed_grasp_end_ns(ep, desc) is None
    assert missed_grasp_end_ns(replace(ep, command_position=once), desc) is None
    t_miss = missed_grasp_end_ns(replace(ep, command_position=twice), desc)
    assert t_miss == ep.command_time_ns[m1]

    cfg = DatasetConfig(chunk_len=32, image_size=160, stride=4)
    codec = _Codecs()(desc)
    full = _episode_samples(replace(ep, command_position=twice), "rec", 0,
                            replace(cfg, drop_missed_grasps=False), codec)
    kept = _episode_samples(replace(ep, command_position=twice), "rec", 0, cfg, codec)
    # Kept: the tail of the full samples, from the first one observed at or after the miss.
    dt_ns = 1e9 / desc.policy_rate_hz
    t_first = max([int(ep.cameras[c].time_ns[0]) for c in full.cameras] +
                  [int(ep.command_time_ns[0]), int(ep.time_ns[0])])
    t_obs = t_first + full.steps * dt_ns
    np.testing.assert_array_equal(kept.steps, full.steps[t_obs >= t_miss])
    assert 0 < len(kept.steps) < len(full.steps)
    assert not ep.success
    with pytest.raises(DatasetError, match="no usable episodes"):
        EpisodeDataset(str(recording), replace(cfg, successful_only=True))


def test_retry_rise_is_dropped_only_when_asked(
        recording,  # noqa: F811
) -> None:
    """`drop_retry_rise`: after a missed grasp (close, reopen, close again) the samples from the
    reopening until the commanded hand is RETRY_RISE_M higher (real Pinocchio FK through the
    codec) are dropped, the ones before and after are kept; without the flag, or without a
    miss, nothing more is dropped."""
    from dataclasses import replace

    from tether_expert.codec.layout import EE_POS, block
    from tether_recorder.reader import open_episodes
    from tether_training.dataset import (
        RETRY_RISE_M, DatasetConfig, _Codecs, _episode_samples, retry_rise_ns,
    )

    ep = [e for e in open_episodes(recording) if e.description][-1]
    desc = ep.description
    codec = _Codecs()(desc)
    names = list(ep.joint_names)
    g = names.index(desc.arms[0].gripper_joint)
    lo = next(j.min_position for j in desc.joints if j.name == desc.arms[0].gripper_joint)
    n = len(ep.command_time_ns)
    m1, m2, m3 = n // 5, 2 * n // 5, 4 * n // 5
    cmd = ep.command_position.copy()
    cmd[m1:m2, g], cmd[m3:, g] = lo, lo

    def z_of(q):   # the hand's base-frame z
        return codec.encode_state(q)[block(desc.arms[0].arm_index, EE_POS.start + 2)]

    # From the reopening on, the arm's commands move steadily to a pose 8+ cm higher.
    qa = cmd[m2].copy()
    lifts = []
    for name in desc.arms[0].arm_joints:
        for d in (-0.5, 0.5):
            qb = qa.copy()
            qb[names.index(name)] += d
            lifts.append((z_of(qb) - z_of(qa), qb))
    rise, qb = max(lifts, key=lambda x: x[0])
    assert rise > 2 * RETRY_RISE_M, f"no joint lifts the hand enough ({rise:.3f} m)"
    s = np.linspace(0.0, 1.0, m3 - m2)[:, None]
    arm = [names.index(j) for j in desc.arms[0].arm_joints]
    cmd[m2:m3, arm] = qa[arm] + s * (qb[arm] - qa[arm])
    missed = replace(ep, command_position=cmd)

    assert retry_rise_ns(ep, desc, codec) is None
    t0, t1 = retry_rise_ns(missed, desc, codec)
    t = ep.command_time_ns
    assert t0 == t[m2]
    k1 = int(np.searchsorted(t, t1))
    z0 = z_of(cmd[m2])
    assert z_of(cmd[k1]) >= z0 + RETRY_RISE_M > z_of(cmd[k1 - 1])
    assert m2 < k1 < m3

    cfg = DatasetConfig(chunk_len=32, image_size=160, stride=4)
    plain = _episode_samples(missed, "rec", 0, cfg, codec)
    dropped = _episode_samples(missed, "rec", 0, replace(cfg, drop_retry_rise=True), codec)
    dt_ns = 1e9 / desc.policy_rate_hz
    t_first = max([int(ep.cameras[c].time_ns[0]) for c in plain.cameras] +
                  [int(ep.command_time_ns[0]), int(ep.time_ns[0])])
    t_obs = t_first + plain.steps * dt_ns
    inside = (t_obs >= t0) & (t_obs <= t1)
    assert inside.any() and (~inside).any()
    np.testing.assert_array_equal(dropped.steps, plain.steps[~inside])
    # No miss: the flag drops nothing.
    np.testing.assert_array_equal(
        _episode_samples(ep, "rec", 0, replace(cfg, drop_retry_rise=True), codec).steps,
        _episode_samples(ep, "rec", 0, cfg, codec).steps)
