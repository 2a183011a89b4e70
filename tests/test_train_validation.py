"""`tether train --val-episodes`: the flow-matching loss on held-out recordings, and on as
many training samples with the same fixed draws, every `--val-every` steps
(`tether_training.validation`). On the real recording of test_training and a copy of it
under another path: a held-out copy of the training data must score exactly what the
training samples score, and scoring must not change what the run trains."""

from __future__ import annotations

import json
import math
import shutil

import pytest

from test_training import _small_cfg, recording  # noqa: F401 (fixture)


def test_validation_scores_held_out_recordings_without_changing_training(
        recording, tmp_path) -> None:  # noqa: F811
    from tether_training.train import TrainError, Trainer, train

    held = tmp_path / "held" / "copy.mcap"
    held.parent.mkdir()
    shutil.copy(recording, held)
    with pytest.raises(TrainError, match="held out"):
        Trainer(_small_cfg(recording, tmp_path / "x", val_episodes=(str(recording),)))
    with pytest.raises(TrainError, match="val_every"):
        _small_cfg(recording, tmp_path / "x", val_every=0)

    kw = dict(steps=4, val_episodes=(str(held),), val_every=2, val_samples=6)
    tr = train(_small_cfg(recording, tmp_path / "joint", **kw))
    assert [r["step"] for r in tr.val_log] == [1, 2, 4], tr.val_log
    for r in tr.val_log:
        assert r["samples"] == 6 and math.isfinite(r["val_loss"]) and r["val_loss"] > 0
        assert r["val_loss"] == pytest.approx(r["train_loss"], rel=1e-6), r
    assert tr.val_log[0]["val_loss"] != tr.val_log[-1]["val_loss"], "the expert trained"
    summary = json.loads((tmp_path / "joint" / "train.json").read_text())
    assert summary["episode_validation"] == tr.val_log
    assert (tmp_path / "joint" / "loss.png").stat().st_size > 0
    # Validation draws from no training generator: the same run without it trains the same.
    plain = train(_small_cfg(recording, tmp_path / "plain", steps=4))
    assert plain.losses == tr.losses

    # On a frozen VLM each set's features are computed once, in caches of their own.
    base = Trainer(_small_cfg(recording, tmp_path / "base", steps=1)).save()
    fz = train(_small_cfg(recording, tmp_path / "frozen", init=str(base), freeze_vlm=True,
                          **kw))
    assert len(fz.val_log) == 3
    for r in fz.val_log:
        assert r["val_loss"] == pytest.approx(r["train_loss"], rel=1e-6), r
    val_cache, train_cache = fz.validation.caches
    assert val_cache.computed == len(val_cache) == 6 == train_cache.computed
    assert val_cache is not fz.features and train_cache is not fz.features


def test_cli_prints_the_held_out_loss(recording, tmp_path, capsys) -> None:  # noqa: F811
    from tether_cli.main import main

    held = tmp_path / "copy.mcap"
    shutil.copy(recording, held)
    rc = main(["train", "--episodes", str(recording), "--out", str(tmp_path / "c"),
               "--steps", "2", "--batch", "2", "--k-repeat", "2", "--stride", "4",
               "--val-episodes", str(held), "--val-every", "1", "--val-samples", "4",
               "--no-progress"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "held-out recordings: flow-matching loss" in out and "lowest" in out
    last = json.loads(out.strip().splitlines()[-1])
    assert last["episode_validation_last"]["step"] == 2
