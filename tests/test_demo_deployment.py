"""The demo deployment under the launcher with every real service (sim gateway, Rust smoother,
recorder, WiFi link emulator, two routers, VLM encoder, action expert): SIGKILL of the policy
makes the launcher restart it; meanwhile the smoother holds within limits, then resumes; the
launcher stops everything in order and leaves no process behind."""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest

from conftest import REPO, close_bus, find_free_port, untrained_checkpoint
from test_smoother_e2e import check_limits
from tether_bus import Bus, TransportConfig, open_session
from tether_schemas import EmbodimentDescription, JointCommand, SmootherState, SmootherStatus

pytestmark = pytest.mark.timeout(420)


def _wait(pred, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie counts as gone: its parent (the launcher thread) reaps it
    with open(f"/proc/{pid}/stat") as f:
        return f.read().split(") ")[1][0] != "Z"


def test_policy_sigkill_restart_holds_safely_and_stop_is_clean(tmp_path, monkeypatch):
    from tether_orchestration import load
    from tether_orchestration.background import BackgroundLaunch

    ck = tmp_path / "ck"
    untrained_checkpoint(ck)
    ports = {k: find_free_port() for k in ("ROBOT", "LINK", "GPU")}
    for k, v in ports.items():
        monkeypatch.setenv(f"TETHER_DEMO_{k}_PORT", str(v))
    monkeypatch.setenv("TETHER_DEMO_OUT", str(tmp_path))
    monkeypatch.setenv("TETHER_CHECKPOINT", str(ck))
    launch = BackgroundLaunch(load(REPO / "orchestration/deployments/demo.yaml"), "local",
                              tmp_path / "run", out=open(tmp_path / "launcher.log", "w"))
    bus = None
    pids: list[int] = []
    try:
        launch.start(timeout_s=300)
        pids = [p.pid for p in launch.sup.procs.values() if p.pid]
        bus = Bus(open_session(TransportConfig(
            mode="client", connect=(f"tcp/127.0.0.1:{ports['ROBOT']}",),
            extra={"scouting/gossip/enabled": False})))
        desc = bus.query("describe", None, EmbodimentDescription, timeout_s=10, robot="demo0")
        lock = threading.Lock()
        status: list[SmootherStatus] = []
        commands: list = []
        bus.subscribe("status", SmootherStatus,
                      lambda m: (lock.acquire(), status.append(m), lock.release()), robot="demo0")
        bus.subscribe("command", JointCommand,
                      lambda m: (lock.acquire(), commands.append((m.tick, list(m.position))),
                                 lock.release()), robot="demo0")

        def last() -> SmootherStatus | None:
            with lock:
                return status[-1] if status else None

        _wait(lambda: last() is not None and last().chunks_received >= 3
              and last().state == SmootherState.SMOOTHER_STATE_RUNNING, 120, "chunks flowing")
        expert_pid = launch.pid("action_expert")
        os.killpg(expert_pid, signal.SIGKILL)
        _wait(lambda: last().state == SmootherState.SMOOTHER_STATE_HOLDING, 30,
              "the smoother to hold while the policy is down")
        _wait(lambda: launch.restarts("action_expert") >= 1
              and launch.state("action_expert") == "ready", 240, "the policy restarted")
        before = last().chunks_received
        _wait(lambda: last().chunks_received > before + 2
              and last().state == SmootherState.SMOOTHER_STATE_RUNNING, 120, "motion resumed")
        s = last()
        assert s.limit_violations == 0 and s.chunks_rejected == 0
        with lock:
            cmds = list(commands)
        assert len(cmds) > 1000
        check_limits(cmds, desc)
        pids += [p.pid for p in launch.sup.procs.values() if p.pid]
    finally:
        if bus is not None:
            close_bus(bus)
        rc = launch.stop()
    assert rc == 0
    _wait(lambda: not any(_alive(p) for p in pids), 10, "no orphan processes")
