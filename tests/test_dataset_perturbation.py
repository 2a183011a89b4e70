"""The dataset's drop of deliberate perturbations (`DatasetConfig.drop_perturbations`), on the
real recording of test_training.py (a demonstration through the real gateway, smoother and
recorder); the marking itself through the real stack is in test_scripted_pick.py."""

from __future__ import annotations

import numpy as np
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
