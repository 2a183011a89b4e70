"""`./tether demo`'s defaults: which shipped checkpoint it serves for which robot, and each
robot's episode time limit (the demo itself runs in test_demo_deployment.py's stack)."""

from __future__ import annotations

import json
from argparse import Namespace

import pytest

from tether_cli.commands import demo


def _checkpoint(path, embodiments) -> None:
    path.mkdir()
    (path / "config.json").write_text(json.dumps({"embodiments": embodiments}))
    (path / "stats.json").write_text("{}")


@pytest.fixture
def shipped(tmp_path, monkeypatch):
    two, aloha, ur5e = tmp_path / "tiny", tmp_path / "aloha", tmp_path / "ur5e"
    _checkpoint(two, ["robot_aloha", "robot_ur5e"])
    _checkpoint(aloha, ["robot_aloha"])
    _checkpoint(ur5e, ["robot_ur5e"])
    monkeypatch.setattr(demo, "SHIPPED_CHECKPOINT", two)
    monkeypatch.setattr(demo, "SHIPPED_ALOHA_CHECKPOINT", aloha)
    monkeypatch.setattr(demo, "SHIPPED_UR5E_CHECKPOINT", ur5e)
    return two, aloha, ur5e


def _resolve(tmp_path, **kw):
    args = Namespace(**{"checkpoint": None, "embodiment": None, "seconds": None, **kw})
    ck, trained = demo._resolve(args, tmp_path)
    return ck, trained, args.embodiment, args.seconds


def test_each_robot_gets_its_shipped_checkpoint_and_time_limit(tmp_path, shipped) -> None:
    two, aloha, ur5e = shipped
    # No robot named: the ALOHA-only policy, the best shipped one; ALOHA's transfer (two
    # grasps and a hand-off) takes 19-25 s when it succeeds.
    assert _resolve(tmp_path) == (aloha, True, "aloha", 35.0)
    assert _resolve(tmp_path, embodiment="aloha") == (aloha, True, "aloha", 35.0)
    assert _resolve(tmp_path, embodiment="ur5e") == (ur5e, True, "ur5e", 20.0)
    assert _resolve(tmp_path, embodiment="aloha", seconds=12.5)[3] == 12.5


def test_an_explicit_checkpoint_wins_and_a_missing_aloha_one_falls_back(tmp_path, shipped) -> None:
    two, aloha, ur5e = shipped
    other = tmp_path / "mine"
    _checkpoint(other, ["robot_aloha"])
    assert _resolve(tmp_path, checkpoint=other)[:3] == (other.resolve(), True, "aloha")
    assert _resolve(tmp_path, checkpoint=other, embodiment="ur5e")[2] == "ur5e"
    # Without the ALOHA-only policy: the two-robot one, on the UR5e unless ALOHA is named.
    (aloha / "config.json").unlink()
    assert _resolve(tmp_path)[:3] == (two, True, "ur5e")
    assert _resolve(tmp_path, embodiment="aloha")[:3] == (two, True, "aloha")
    # Without the UR5e-only policy, the UR5e gets the two-robot one.
    (ur5e / "config.json").unlink()
    assert _resolve(tmp_path, embodiment="ur5e")[:3] == (two, True, "ur5e")
