"""Known service kinds: the command that runs each tether service and its liveliness name."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from tether_orchestration.deployment import LivelinessReady, Service, StartedReady

_PY = sys.executable


def _smoother_binary() -> str:
    target = os.environ.get("CARGO_TARGET_DIR", str(Path.home() / ".cache/tether/cargo-target"))
    return str(Path(target) / "release" / "tether-smoother")


def kind_command(kind: str) -> list[str]:
    return {
        "gateway": [_PY, "-m", "tether_sim"],
        "smoother": [_smoother_binary()],
        "scripted": [_PY, "-m", "tether_sim.scripted"],
        "vlm_encoder": [_PY, "-m", "tether_vlm"],
        "action_expert": [_PY, "-m", "tether_expert"],
        "router": [_PY, "-m", "tether_orchestration.router"],
        "link": [_PY, "-m", "tether_orchestration.linkemu"],
        "recorder": [_PY, "-m", "tether_recorder"],
    }[kind]


KIND_LIVELINESS = {"gateway": "gateway", "smoother": "smoother", "vlm_encoder": "vlm_encoder",
                   "action_expert": "action_expert", "router": "router"}


def argv_of(svc: Service) -> list[str]:
    base = kind_command(svc.kind) if svc.kind else list(svc.command or [])
    return [*base, *svc.args]


def readiness_of(svc: Service) -> LivelinessReady | StartedReady:
    if svc.ready == "started":
        return StartedReady()
    if svc.ready is not None:
        return svc.ready
    if svc.kind in KIND_LIVELINESS:
        return LivelinessReady(liveliness=KIND_LIVELINESS[svc.kind])
    return StartedReady()
