"""Launcher tests: deployment validation, `tether up` start order, readiness, `tether ps`,
restart after SIGKILL, and shutdown in reverse dependency order leaving no orphan process.

The services are small test doubles (tests/orch_service.py) that declare liveliness tokens on
a loopback Zenoh mesh around an in-process router (`python -m tether_orchestration.router`).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from conftest import PYTHON, REPO, find_free_port

from tether_orchestration import DeploymentError, load

pytestmark = pytest.mark.timeout(180)

BASE = """\
version: 1
name: t
hosts:
  local:
    zenoh: {mode: peer, connect: [tcp/127.0.0.1:7447], listen: [tcp/127.0.0.1:0]}
services:
"""


def write(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "deploy.yaml"
    p.write_text(BASE + textwrap.indent(textwrap.dedent(body), "  "))
    return p


def test_unknown_key_is_rejected_with_its_line(tmp_path):
    f = write(tmp_path, """\
      a:
        host: local
        command: [sleep, "1"]
        restart:
          policy: on-failure
          max_restart: 3
    """)
    with pytest.raises(DeploymentError) as e:
        load(f)
    # line 12 of the file is `max_restart: 3`
    assert f"{f}:12: services.a.restart.max_restart: unknown key" in str(e.value)
    r = subprocess.run([PYTHON, "-m", "tether_cli.main", "up", str(f), "--check"],
                       capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 2 and ":12:" in r.stderr and "max_restart" in r.stderr


def test_unknown_host_and_dependency_are_rejected(tmp_path):
    f = write(tmp_path, """\
      a:
        host: laptop
        command: [sleep, "1"]
        depends_on: [nope]
    """)
    with pytest.raises(DeploymentError) as e:
        load(f)
    assert "unknown host 'laptop'" in str(e.value) and ":8:" in str(e.value)
    assert "unknown service 'nope'" in str(e.value) and ":10:" in str(e.value)


def test_dependency_cycle_is_rejected_naming_it(tmp_path):
    f = write(tmp_path, """\
      a: {host: local, command: [sleep, "1"], depends_on: [b]}
      b: {host: local, command: [sleep, "1"], depends_on: [c]}
      c: {host: local, command: [sleep, "1"], depends_on: [a]}
      d: {host: local, command: [sleep, "1"]}
    """)
    with pytest.raises(DeploymentError) as e:
        load(f)
    assert "dependency cycle: a -> b -> c -> a" in str(e.value)


@pytest.mark.parametrize("name", ["sim-local", "remote"])
def test_shipped_deployments_validate(name):
    d = load(REPO / "orchestration" / "deployments" / f"{name}.yaml")
    order = d.topo_order()
    assert order.index("gateway") < order.index("smoother")
    assert order.index("vlm_encoder") < order.index("action_expert")


# -- tether up ---------------------------------------------------------------------------
def _pgrp(pid: int) -> int | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return int(stat.rsplit(")", 1)[1].split()[2])


def _members(pgids: set[int]) -> list[int]:
    """Live (non-zombie) processes in any of these process groups."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            fields = stat.rsplit(")", 1)[1].split()
            if int(fields[2]) in pgids and fields[0] != "Z":
                out.append(int(d.name))
    return out


def _ps(run_dir: Path) -> dict:
    r = subprocess.run([PYTHON, "-m", "tether_cli.main", "ps", "--json", "--run-dir",
                        str(run_dir)], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 0, r.stderr
    states = json.loads(r.stdout)
    return states[0]["services"] if states else {}


def _wait(pred, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def test_up_starts_in_order_restarts_and_stops_without_orphans(tmp_path, launch):
    port = find_free_port()
    events = tmp_path / "events.txt"
    svc = f"[{PYTHON}, {REPO}/tests/orch_service.py, --events, {events}"
    f = tmp_path / "deploy.yaml"
    f.write_text(BASE.replace("7447", str(port)) + textwrap.indent(textwrap.dedent(f"""\
      router:
        kind: router
        host: local
        zenoh: {{mode: router, listen: [tcp/127.0.0.1:{port}], connect: []}}
      policy:
        host: local
        command: {svc}, --name, policy]
        depends_on: [router]
        ready: {{liveliness: policy, timeout_s: 60}}
      smoother:
        host: local
        command: {svc}, --name, smoother, --child, --stop-delay, "0.5"]
        depends_on: [policy]
        ready: {{liveliness: smoother, timeout_s: 60}}
        restart: {{policy: on-failure, max_restarts: 3, backoff_s: 0.2}}
        stop_timeout_s: 5
    """), "  "))
    run_dir = tmp_path / "run"
    up = launch("up", [PYTHON, "-m", "tether_cli.main", "up", str(f), "--run-dir", str(run_dir),
                       "--color", "never"])
    assert up.wait_for_log("all 3 services of host local ready", 90), up.log_text()
    starts = [ln.split()[2] for ln in events.read_text().splitlines() if " start " in ln]
    assert starts == ["policy", "smoother"]

    ps = _ps(run_dir)
    assert {n: s["state"] for n, s in ps.items()} == {
        "router": "ready", "policy": "ready", "smoother": "ready"}
    table = subprocess.run([PYTHON, "-m", "tether_cli.main", "ps", "--run-dir", str(run_dir)],
                           capture_output=True, text=True, cwd=REPO, timeout=60).stdout
    assert "smoother" in table and str(ps["smoother"]["pid"]) in table
    pgids = {s["pid"] for s in ps.values()}
    old = ps["smoother"]["pid"]
    old_members = _members({old})
    assert len(old_members) == 2, old_members  # the service and its `sleep` child

    # SIGKILL the smoother: its group is swept (the child too) and it comes back, ready.
    os.kill(old, signal.SIGKILL)
    ps = _wait(lambda: (lambda s: s if s["smoother"]["restarts"] == 1
                        and s["smoother"]["state"] == "ready" else None)(_ps(run_dir)),
               60, "the smoother restarted and ready")
    assert ps["smoother"]["pid"] != old
    assert "SIGKILL" in ps["smoother"]["last_error"]
    assert not _members({old}), "the killed service left its child behind"
    pgids.add(ps["smoother"]["pid"])
    assert ps["policy"]["restarts"] == 0 and ps["policy"]["pid"] in pgids

    # SIGTERM the launcher: reverse dependency order, everything gone.
    up.proc.send_signal(signal.SIGTERM)
    assert up.proc.wait(timeout=60) == 0, up.log_text()
    stops = [ln.split()[2] for ln in events.read_text().splitlines() if " stop " in ln]
    assert stops == ["smoother", "policy"], events.read_text()
    log = up.log_text()
    assert log.index("smoother | [tether] stopped") < log.index("policy   | [tether] SIGTERM")
    assert log.index("policy   | [tether] stopped") < log.index("router   | [tether] SIGTERM")
    assert not _members(pgids), f"orphans left: {_members(pgids)}"
    assert all(s["state"] == "stopped" for s in _ps(run_dir).values())


def test_up_fails_cleanly_when_a_service_never_gets_ready(tmp_path, launch):
    f = write(tmp_path, f"""\
      mute:
        host: local
        command: [{sys.executable}, -c, "import time; time.sleep(300)"]
        ready: {{liveliness: mute, timeout_s: 3}}
    """)
    up = launch("up", [PYTHON, "-m", "tether_cli.main", "up", str(f), "--run-dir",
                       str(tmp_path / "run"), "--color", "never"])
    assert up.proc.wait(timeout=60) == 1
    assert "mute not ready within 3 s" in up.log_text()
    pid = _ps(tmp_path / "run")["mute"]["pgid"]
    assert not _members({pid})


def test_up_runs_and_restarts_the_real_sim_gateway(tmp_path, launch):
    """The `gateway` kind end to end: MuJoCo ALOHA gateway behind the in-process router."""
    pytest.importorskip("mujoco")
    port = find_free_port()
    f = tmp_path / "deploy.yaml"
    f.write_text(BASE.replace("7447", str(port)) + textwrap.indent(textwrap.dedent(f"""\
      router:
        kind: router
        host: local
        zenoh: {{mode: router, listen: [tcp/127.0.0.1:{port}], connect: []}}
      gateway:
        kind: gateway
        host: local
        args: [--embodiment, aloha, --robot-id, aloha0, --no-cameras]
        depends_on: [router]
        restart: {{policy: on-failure, max_restarts: 2, backoff_s: 0.2}}
    """), "  "))
    run_dir = tmp_path / "run"
    up = launch("up", [PYTHON, "-m", "tether_cli.main", "up", str(f), "--run-dir", str(run_dir),
                       "--color", "never"])
    assert up.wait_for_log("all 2 services of host local ready", 120), up.log_text()
    first = _ps(run_dir)["gateway"]["pid"]
    os.kill(first, signal.SIGKILL)
    ps = _wait(lambda: (lambda s: s if s["gateway"]["restarts"] == 1
                        and s["gateway"]["state"] == "ready" else None)(_ps(run_dir)),
               120, "the gateway restarted and ready")
    pgids = {first, ps["gateway"]["pid"], ps["router"]["pid"]}
    up.proc.send_signal(signal.SIGINT)
    assert up.proc.wait(timeout=60) == 0, up.log_text()
    assert "gateway aloha0 stopped" in up.log_text()  # its own clean stop, not a SIGKILL
    assert not _members(pgids)
