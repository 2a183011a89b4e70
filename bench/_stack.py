"""Start and stop the policy stack for benchmarks: processes on loopback, killed on exit.

Zenoh peers do not forward for each other, so each pair that talks gets a direct connection:
the VLM encoder and the gateway listen; the expert connects to the encoder and listens for
robot-side clients.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


class Proc:
    def __init__(self, name: str, argv: list[str], log_dir: Path) -> None:
        self.name = name
        self.log = log_dir / f"{name}.log"
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "HF_HUB_OFFLINE": "1",
               "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        self.p = subprocess.Popen(argv, stdout=open(self.log, "wb"), stderr=subprocess.STDOUT,
                                  env=env, cwd=ROOT, start_new_session=True)

    def wait_log(self, needle: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if needle in self.log.read_text(errors="replace"):
                return
            if self.p.poll() is not None:
                break
            time.sleep(0.1)
        tail = self.log.read_text(errors="replace")[-2000:]
        raise RuntimeError(f"{self.name} not ready ({needle!r}) in {timeout_s} s:\n{tail}")

    def stop(self) -> None:
        if self.p.poll() is None:
            os.killpg(self.p.pid, signal.SIGTERM)
            try:
                self.p.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(self.p.pid, signal.SIGKILL)
                self.p.wait(5)


@contextmanager
def policy_stack(embodiment: str = "aloha", robot_id: str = "bench0",
                 checkpoint: str | None = None, cameras: bool = True):
    """Yields dict(gateway=ep, expert=ep, robot_id=..., procs=[...]) with everything ready."""
    py = sys.executable
    procs: list[Proc] = []
    with tempfile.TemporaryDirectory(prefix="tether-bench-") as tmp:
        tmpd = Path(tmp)
        try:
            ck = checkpoint
            if ck is None:
                ck = str(tmpd / "tiny")
                subprocess.run([py, "-m", "tether_expert.checkpoint", "--init", "tiny", "--out",
                                ck, "--seed", "0"], check=True, cwd=ROOT, capture_output=True)
            gw, vlm, ex = free_endpoint(), free_endpoint(), free_endpoint()
            sim_args = ["--robot-id", robot_id, "--embodiment", embodiment, "--listen", gw]
            if not cameras:
                sim_args.append("--no-cameras")
            procs.append(Proc("gateway", [py, "-m", "tether_sim", *sim_args], tmpd))
            procs.append(Proc("vlm", [py, "-m", "tether_vlm", "--model", "tiny", "--checkpoint",
                                      ck, "--listen", vlm], tmpd))
            procs[-1].wait_log("ready", 120)
            procs.append(Proc("expert", [py, "-m", "tether_expert", "--model", "tiny",
                                         "--checkpoint", ck, "--vlm-model", "tiny",
                                         "--connect", vlm, "--listen", ex], tmpd))
            procs[-1].wait_log("ready", 120)
            yield {"gateway": gw, "expert": ex, "vlm": vlm, "robot_id": robot_id,
                   "checkpoint": ck, "procs": procs, "log_dir": tmpd}
        finally:
            for p in reversed(procs):
                p.stop()
