"""SIGTERM to a `tether` command that runs a stack of child processes (here `tether demos`:
sim gateway, Rust smoother, recorder, scripted demonstrator, each in its own session) stops
those children instead of orphaning them: the command unwinds, its Stack stops each child,
and it exits 143. Real processes over loopback; bounded in time."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest


def _children(pid: int) -> set[int]:
    """The live processes whose parent is `pid` (from /proc)."""
    out = set()
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        # pid (comm) state ppid ...: comm may hold spaces, so split after its ")"
        fields = stat[stat.rindex(")") + 2:].split()
        if int(fields[1]) == pid and fields[0] != "Z":
            out.add(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return state[state.rindex(")") + 2] != "Z"


def test_sigterm_stops_the_commands_children(tmp_path) -> None:
    from tether_training.procs import smoother_binary

    if not smoother_binary().exists():
        pytest.fail(f"{smoother_binary()} missing: `cargo build --release` first")
    log = open(tmp_path / "demos.log", "wb")
    cli = subprocess.Popen([sys.executable, "-m", "tether_cli", "demos", "--task",
                            "transfer_cube", "--episodes", "5", "--no-cameras", "--out",
                            str(tmp_path / "demos")], stdout=log, stderr=subprocess.STDOUT)
    kids: set[int] = set()
    try:
        # the whole stack is up once the demonstrator (the fourth child) runs
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and cli.poll() is None:
            kids |= _children(cli.pid)
            if len(kids) >= 4:
                break
            time.sleep(0.2)
        assert len(kids) >= 4, ((tmp_path / "demos.log").read_text()[-3000:], kids)
        time.sleep(1.0)
        cli.send_signal(signal.SIGTERM)
        rc = cli.wait(60)
        time.sleep(0.5)
        left = [k for k in kids if _alive(k)]
        assert not left, f"children still running after the command exited (rc {rc}): {left}"
        assert rc == 128 + signal.SIGTERM, (rc, (tmp_path / "demos.log").read_text()[-3000:])
        assert "SIGTERM: stopping" in (tmp_path / "demos.log").read_text()
    finally:
        if cli.poll() is None:
            cli.kill()
            cli.wait(10)
        for k in kids:
            try:
                os.kill(k, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        log.close()
