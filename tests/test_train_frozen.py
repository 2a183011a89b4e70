"""`tether train --freeze-vlm`: only the action expert trains, on a trained checkpoint's VLM,
whose features per sample are computed once (`tether_training.feature_cache`) and are the
serving encoder's features. On the real recording of test_training."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from test_training import _small_cfg, recording  # noqa: F401 (fixture)


def test_frozen_vlm_trains_the_expert_only_on_cached_features(recording, tmp_path) -> None:
    from tether_expert.checkpoint import load_checkpoint
    from tether_training.feature_cache import FeatureCache
    from tether_training.forward import vlm_features
    from tether_training.train import Trainer

    base = Trainer(_small_cfg(recording, tmp_path / "base", steps=1, text_first=True,
                              target_token=True, target_input=True)).save()
    before = load_checkpoint(base, expert=True, vlm=True)
    cfg = _small_cfg(recording, tmp_path / "frozen", steps=8, init=str(base), text_first=True,
                     target_token=True, target_input=True, freeze_vlm=True)
    tr = Trainer(cfg)
    assert tr.aux is None and tr.loc is None, "no localisation heads on a frozen VLM"
    trained = {id(p) for g in tr.opt.param_groups for p in g["params"]}
    assert trained == {id(p) for p in tr.expert.parameters()}
    assert not any(p.requires_grad for p in tr.vlm.parameters())

    # The cached features are the encoder's (float16 in memory), computed once per sample.
    batch = tr.make_batch([0, len(tr.ds) // 2], train=False)
    cached = tr.features.features(batch)
    assert tr.features.computed == 2 and len(tr.features) == 2
    with torch.no_grad():
        fresh = vlm_features(tr.vlm, batch.images, batch.prompts)
    assert torch.equal(cached.language_valid, fresh.language_valid)
    for a, b in ((cached.visual, fresh.visual), (cached.language, fresh.language)):
        assert a.shape == b.shape
        assert torch.allclose(a, b, atol=2e-2, rtol=1e-2), float((a - b).abs().max())
    assert torch.equal(cached.visual_coords, fresh.visual_coords)
    assert torch.equal(cached.visual_camera, fresh.visual_camera)
    again = tr.features.features(batch)
    assert tr.features.computed == 2 and torch.equal(again.visual, cached.visual)
    # Another camera layout (two views, as a second robot's batches have) keeps its own.
    two = dataclasses.replace(batch, images=np.concatenate([batch.images] * 2, axis=1),
                              sample_index=(10_000, 10_001))
    cached2 = tr.features.features(two)
    with torch.no_grad():
        fresh2 = vlm_features(tr.vlm, two.images, two.prompts)
    assert torch.equal(cached2.visual_camera, fresh2.visual_camera)
    assert torch.equal(cached2.visual_coords, fresh2.visual_coords)
    assert torch.allclose(cached2.visual, fresh2.visual, atol=2e-2, rtol=1e-2)
    assert torch.equal(tr.features.features(batch).visual_camera, fresh.visual_camera)
    tr.features = FeatureCache(tr.vlm)   # the steps below count their own encodings

    tr.features.features(batch)
    drawn = {0, len(tr.ds) // 2}
    draw = tr.plan.next

    def recorded_draw():
        idx = draw()
        drawn.update(idx)
        return idx

    tr.plan.next = recorded_draw
    loss_before = tr.fixed_loss(batch)
    for _ in range(cfg.steps):
        tr.step()
    loss_after = tr.fixed_loss(batch)
    assert loss_after < 0.9 * loss_before, (loss_before, loss_after, tr.losses)
    assert tr.features.computed == len(tr.features) == len(drawn), "each sample encoded once"
    assert len(drawn) > 2

    out = tr.save()
    after = load_checkpoint(out, expert=True, vlm=True)
    for k, v in before.vlm.state_dict().items():
        assert torch.equal(v, after.vlm.state_dict()[k]), f"the VLM moved: {k}"
    assert after.cfg.vlm == before.cfg.vlm, "the encoder's config (target units) is kept"
    moved = [k for k, v in before.expert.state_dict().items()
             if not torch.equal(v, after.expert.state_dict()[k])]
    assert moved, "the expert must train"
    assert tr.summary()["frozen_vlm_samples_encoded"] == tr.features.computed


def test_feature_cache_file_is_reused_only_for_the_same_vlm_and_data(recording, tmp_path,
                                                                   caplog) -> None:
    import logging

    from tether_training.train import Trainer, train

    def base(name, seed):
        return Trainer(_small_cfg(recording, tmp_path / name, steps=1, seed=seed,
                                  text_first=True, target_token=True,
                                  target_input=True)).save()

    cache = tmp_path / "cache" / "features.safetensors"

    def cfg(name, init, **kw):
        return _small_cfg(recording, tmp_path / name, init=str(init), text_first=True,
                          target_token=True, target_input=True, freeze_vlm=True,
                          feature_cache=str(cache), **kw)

    a = base("a", 5)
    first = train(cfg("f1", a, steps=4))
    assert cache.exists() and first.features.loaded == 0 and first.features.computed > 0
    assert first.summary()["frozen_vlm_samples_loaded"] == 0

    # The same VLM and data, another seed: every cached sample is read, none re-encoded,
    # and its features are the ones the first run computed.
    second = Trainer(cfg("f2", a, steps=4, seed=9))
    assert second.features.loaded == first.features.computed == len(second.features)
    cached = sorted(second.features._rows)
    batch = second.make_batch(cached, train=False)
    got, want = second.features.features(batch), first.features.features(batch)
    assert second.features.computed == 0
    for x, y in ((got.visual, want.visual), (got.language, want.language),
                 (got.visual_coords, want.visual_coords),
                 (got.visual_camera, want.visual_camera),
                 (got.language_valid, want.language_valid)):
        assert torch.equal(x, y)

    # Another stride: rows are per recorded sample (recording, episode, policy step), so a
    # stride-8 run reads the stride-4 rows of its own samples, and writes back the others.
    from tether_training.feature_cache import sample_keys

    keys4 = sample_keys(first.ds)
    cached4 = {keys4[i] for i in first.features._rows}
    coarse = Trainer(cfg("f8", a, steps=2, stride=8))
    keys8 = sample_keys(coarse.ds)
    assert set(keys8) < set(keys4)
    shared = set(keys8) & cached4
    assert shared and coarse.features.loaded == len(shared)
    assert coarse.features.save(cache, *coarse.features_key) == \
        len(cached4 | {keys8[i] for i in coarse.features._rows})
    assert Trainer(cfg("f4b", a, steps=2)).features.loaded == len(cached4)

    # Another VLM: the file is not used, and the run says why.
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="tether.training"):
        other = Trainer(cfg("f3", base("b", 6), steps=2))
    assert other.features.loaded == 0 and "another VLM" in caplog.text

    # An unreadable file: the run encodes afresh and rewrites it, readable again.
    cache.write_bytes(b"not a safetensors file")
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="tether.training"):
        broken = train(cfg("f4", a, steps=2))
    assert broken.features.loaded == 0 and "unreadable" in caplog.text
    assert Trainer(cfg("f5", a)).features.loaded == broken.features.computed > 0


def test_frozen_vlm_needs_a_trained_checkpoint_and_no_vlm_heads(recording, tmp_path,
                                                              caplog) -> None:
    from tether_cli.main import main
    from tether_training.train import TrainError

    with pytest.raises(TrainError, match="checkpoint directory"):
        _small_cfg(recording, tmp_path / "p", freeze_vlm=True)            # the preset
    with pytest.raises(TrainError, match="aux_point"):
        _small_cfg(recording, tmp_path / "a", init=str(tmp_path), freeze_vlm=True,
                   aux_point=True)
    with pytest.raises(TrainError, match="scene_views"):
        _small_cfg(recording, tmp_path / "s", init=str(tmp_path), freeze_vlm=True,
                   scene_views=(str(tmp_path / "v.npz"),))
    with pytest.raises(TrainError, match="needs freeze_vlm"):
        _small_cfg(recording, tmp_path / "f", feature_cache=str(tmp_path / "f.st"))
    rc = main(["train", "--episodes", str(recording), "--out", str(tmp_path / "c"),
               "--freeze-vlm", "--steps", "1"])
    assert rc == 2
    assert "checkpoint directory" in caplog.text
    assert not (tmp_path / "c").exists()
