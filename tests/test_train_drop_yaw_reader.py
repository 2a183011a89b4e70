"""`tether train --drop-yaw-reader`: checkpoints/aloha's yaw reader reads ALOHA's `top`
camera, so training that checkpoint on UR5e recordings (front and wrist cameras) is refused
with a message that names the camera and the flag, and with the flag the run starts from
every other weight of the checkpoint and saves one without the reader, which loads."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import REPO, sinusoid_recording

ALOHA = REPO / "checkpoints" / "aloha"


@pytest.fixture(scope="module")
def ur5e_recording(tmp_path_factory) -> Path:
    return sinusoid_recording(tmp_path_factory.mktemp("demos"), seconds=4.0)


def _cfg(recording: Path, out: Path, **kw):
    from tether_training.train import TrainConfig

    return TrainConfig(episodes=(str(recording),), out=str(out), init=str(ALOHA), steps=1,
                       seed=3, batch=1, k_repeat=2, lr=1e-4, warmup_steps=1, stride=8,
                       progress=False, action_mode="ee", **kw)


def test_a_reader_for_another_robots_camera_is_refused(ur5e_recording, tmp_path) -> None:
    from tether_training.train import TrainError, Trainer

    assert json.loads((ALOHA / "config.json").read_text())["vlm"]["yaw_reader"]["camera"] == "top"
    with pytest.raises(TrainError) as e:
        Trainer(_cfg(ur5e_recording, tmp_path / "refused"))
    msg = str(e.value)
    assert "'top'" in msg and "robot_ur5e" in msg and "--drop-yaw-reader" in msg, msg
    assert not (tmp_path / "refused").exists()


def test_dropping_the_reader_keeps_every_other_weight(ur5e_recording, tmp_path) -> None:
    import torch
    from safetensors.torch import load_file
    from tether_expert.checkpoint import load_checkpoint
    from tether_training.train import Trainer

    tr = Trainer(_cfg(ur5e_recording, tmp_path / "run", drop_yaw_reader=True))
    assert tr.policy.cfg.vlm.yaw_reader is None and tr.vlm.yaw_reader is None
    shipped = load_file(str(ALOHA / "vlm.safetensors"))
    kept = {k: v for k, v in shipped.items() if not k.startswith("yaw_reader.")}
    assert len(kept) < len(shipped)                      # the shipped one has a reader
    now = tr.vlm.state_dict()
    assert set(now) == set(kept)
    assert all(torch.equal(now[k], kept[k]) for k in kept)

    assert torch.isfinite(torch.tensor(tr.step()))
    out = tr.save()
    saved = load_file(str(out / "vlm.safetensors"))
    assert not [k for k in saved if k.startswith("yaw_reader.")]
    cfg = json.loads((out / "config.json").read_text())
    assert "yaw_reader" not in cfg["vlm"] or cfg["vlm"]["yaw_reader"] is None
    assert cfg["embodiments"] == ["robot_ur5e"]
    pol = load_checkpoint(out, expert=True, vlm=True)
    assert pol.vlm.yaw_reader is None and pol.cfg.vlm.target_token
