"""`tether train-target`: only the VLM's target pool and named head train, on the frozen
trunk's visual tokens of the samples before the first grasp; the copy keeps everything else of
the init checkpoint. On the real recording of test_training."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from test_training import _small_cfg, recording  # noqa: F401 (fixture)


def _base(recording, path, **kw):  # noqa: F811
    from tether_training.train import Trainer

    return Trainer(_small_cfg(recording, path, steps=1, text_first=True, **kw)).save()


def test_target_head_trains_only_the_pool_and_named_head(recording, tmp_path) -> None:  # noqa: F811
    from tether_expert.checkpoint import load_checkpoint
    from tether_training.target_head import TargetHeadConfig, train_target_head

    base = _base(recording, tmp_path / "base", target_token=True, target_input=True)
    out = tmp_path / "yaw"
    th = train_target_head(TargetHeadConfig(
        episodes=(str(recording),), init=str(base), out=str(out), steps=60, batch=8, lr=3e-3,
        held_out=0, eval_every=30, stride=4, progress=False))
    assert len(th.train_rows) > 3, "samples before the first grasp"
    assert np.mean(th.losses[-10:]) < 0.5 * np.mean(th.losses[:5]), th.losses
    first, last = th.log[0], th.log[-1]
    assert last["step"] == 60 and last["train_yaw_deg"] < first["train_yaw_deg"], th.log

    before = load_checkpoint(base, expert=True, vlm=True)
    after = load_checkpoint(out, expert=True, vlm=True)
    b, a = before.vlm.state_dict(), after.vlm.state_dict()
    moved = {k for k in b if not torch.equal(b[k], a[k])}
    assert moved and all(k.startswith(("target.pool.", "target.named.")) for k in moved), moved
    for k, v in before.expert.state_dict().items():
        assert torch.equal(v, after.expert.state_dict()[k]), f"the expert moved: {k}"
    assert after.cfg == before.cfg
    assert (out / "stats.json").read_bytes() == (base / "stats.json").read_bytes()
    # The saved module predicts what the trainer scored.
    rows = th.train_rows[:4]
    with torch.no_grad():
        want = th.predict(rows)
        got = after.vlm.target.named(after.vlm.target.pool(th.visual[rows].float()))
    assert torch.allclose(got, want, atol=1e-5)
    summary = json.loads((out / "target.json").read_text())
    assert summary["steps_done"] == 60 and summary["scores"][-1] == last
    assert (out / "target.png").stat().st_size > 0


def test_target_head_refuses_what_it_cannot_train(recording, tmp_path) -> None:  # noqa: F811
    from tether_training.target_head import (TargetHeadConfig, TargetHeadError,
                                             TargetHeadTrainer)

    def cfg(init, **kw):
        return TargetHeadConfig(episodes=(str(recording),), init=str(init),
                                out=str(tmp_path / "out"), stride=4, progress=False, **kw)

    with pytest.raises(TargetHeadError, match="not a checkpoint"):
        cfg(tmp_path / "missing")
    plain = _base(recording, tmp_path / "plain")
    with pytest.raises(TargetHeadError, match="the init checkpoint"):
        TargetHeadConfig(episodes=(str(recording),), init=str(plain), out=str(plain))
    with pytest.raises(TargetHeadError, match="no target token"):
        TargetHeadTrainer(cfg(plain))
    token = _base(recording, tmp_path / "token", target_token=True)
    with pytest.raises(TargetHeadError, match="every episode"):
        TargetHeadTrainer(cfg(token, held_out=1))
    with pytest.raises(TargetHeadError, match="steps"):
        cfg(token, steps=0)


def test_target_head_trains_on_scene_views_of_the_same_platform_only(  # noqa: F811
        recording, tmp_path) -> None:
    from tether_training.scene_views import SceneViews, SceneViewsConfig, render_scene_views
    from tether_training.target_head import (TargetHeadConfig, TargetHeadError,
                                             TargetHeadTrainer)

    base = _base(recording, tmp_path / "base", target_token=True)
    views = {e: render_scene_views(SceneViewsConfig(embodiment=e, scenes=3), progress=False)
             .save(tmp_path / f"{e}.npz") for e in ("ur5e", "aloha")}

    def trainer(*paths):
        return TargetHeadTrainer(TargetHeadConfig(
            episodes=(str(recording),), init=str(base), out=str(tmp_path / "out"), stride=4,
            held_out=0, scene_views=tuple(str(p) for p in paths), progress=False))

    plain, th = trainer(), trainer(views["ur5e"])
    raw = np.stack([r[2] for r in SceneViews.load(views["ur5e"]).rows])
    rows = len(raw)
    assert plain.scene_rows == 0 and th.scene_rows == rows > 0
    assert len(th.train_rows) == len(plain.train_rows) + rows
    assert th.visual.shape[0] == len(th.targets) == len(th.scales) == len(th.train_rows)
    # the views' targets are the cubes' own, in the checkpoint's units
    np.testing.assert_allclose(th.targets[:len(plain.targets)], plain.targets)
    units = np.asarray(th.vlm.cfg.target_units("robot_ur5e"))
    np.testing.assert_allclose(th.targets[-rows:, :2] * units[2:] + units[:2], raw[:, :2],
                               atol=1e-5)
    np.testing.assert_allclose(th.targets[-rows:, 2:], raw[:, 2:], atol=1e-6)
    for _ in range(20):
        th.step()
    assert np.isfinite(th.losses).all()
    with pytest.raises(TargetHeadError, match="platform 'robot_aloha'"):
        trainer(views["aloha"])
