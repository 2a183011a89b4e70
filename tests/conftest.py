"""Shared test helpers: free loopback ports, managed subprocesses, loopback Zenoh sessions.

Every process a test starts is terminated in teardown (SIGTERM, then SIGKILL); every Zenoh
session uses explicit tcp/127.0.0.1 endpoints and never multicasts (TransportConfig forces it).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PYTHON = sys.executable
SMOOTHER = Path(os.environ.get("CARGO_TARGET_DIR", "/root/.cache/tether/cargo-target")) / \
    "release" / "tether-smoother"


def find_free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind to port 0 and release)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def untrained_checkpoint(out: Path, seed: int = 0) -> Path:
    """A `tiny` checkpoint with freshly initialised weights at `out` (the real CLI, offline):
    for tests of the serving path that need weights but not a trained policy."""
    subprocess.run([PYTHON, "-m", "tether_expert.checkpoint", "--init", "tiny", "--out",
                    str(out), "--seed", str(seed)], check=True, cwd=REPO, capture_output=True,
                   env={**os.environ, "HF_HUB_OFFLINE": "1"}, timeout=120)
    return out


def sinusoid_recording(out: Path, seconds: float = 5.0) -> Path:
    """One UR5e `pick_red_cube` episode of the sinusoid source (seed 4), recorded through the
    real gateway, smoother and recorder (`tether_training.demos`); skips without the built
    smoother."""
    if not SMOOTHER.exists():
        pytest.skip(f"{SMOOTHER} not built")
    from tether_training.demos import DemoConfig, record_demos

    path, eps = record_demos(DemoConfig(task="pick_red_cube", episodes=1, out=out,
                                        pattern="sinusoid", episode_s=seconds, seed=4))
    assert path.exists() and len(eps) == 1
    return path


def render_scene_views(out: Path, scenes: int, seed: int, *extra: str) -> Path:
    """`tether scene-views --embodiment aloha` in its own process (rendering with EGL in the
    test process, then building an optimiser, crashed torch's triton import)."""
    subprocess.run([PYTHON, "-m", "tether_cli", "scene-views", "--embodiment", "aloha",
                    "--scenes", str(scenes), "--seed", str(seed), "--out", str(out),
                    "--no-progress", *extra], check=True, capture_output=True, timeout=300)
    return out


def start_vlm_and_expert(stack, checkpoint: Path, target_log: Path) -> tuple[str, str]:
    """The real vlm_encoder and action_expert processes (model id `aloha`) on `checkpoint`,
    started in a `tether_training.procs.Stack` and ready, the expert appending the targets it
    samples with to `target_log`. Returns their endpoints (vlm, policy)."""
    from tether_training.procs import loopback

    vlm_ep, pol_ep = loopback(), loopback()
    env = {"HF_HUB_OFFLINE": "1"}
    vlm = stack.python("vlm", "tether_vlm", "--model", "aloha", "--checkpoint", str(checkpoint),
                       "--listen", vlm_ep, env=env)
    stack.need(vlm, "ready", 90)
    exp = stack.python("expert", "tether_expert", "--model", "aloha", "--checkpoint",
                       str(checkpoint), "--vlm-model", "aloha", "--connect", vlm_ep, "--listen",
                       pol_ep, "--target-log", str(target_log), env=env)
    stack.need(exp, "ready", 90)
    return vlm_ep, pol_ep


def loopback_endpoint(port: int | None = None) -> str:
    return f"tcp/127.0.0.1:{port or find_free_port()}"


@pytest.fixture
def free_port() -> int:
    return find_free_port()


class ManagedProcess:
    """A subprocess whose stdout+stderr go to a log file; `stop()` never leaves an orphan."""

    def __init__(self, name: str, argv: list[str], log_path: Path, env: dict | None = None,
                 cwd: Path = REPO) -> None:
        self.name, self.argv, self.log_path = name, argv, log_path
        self._log = open(log_path, "wb")
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.proc = subprocess.Popen(argv, stdout=self._log, stderr=subprocess.STDOUT,
                                     env=full_env, cwd=cwd, start_new_session=True)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log_text(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def wait_for_log(self, needle: str, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if needle in self.log_text():
                return True
            time.sleep(0.05)
        return False

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """SIGTERM, wait, then SIGKILL; returns the exit code (None if it had to be killed)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=timeout_s)
                self._log.close()
                return None
        self._log.close()
        return self.proc.returncode


class Launcher:
    """Starts ManagedProcesses and stops all of them (in reverse order) on `close()`."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.procs: list[ManagedProcess] = []

    def __call__(self, name: str, argv: list[str], env: dict | None = None) -> ManagedProcess:
        p = ManagedProcess(name, argv, self.log_dir / f"{name}-{len(self.procs)}.log", env)
        self.procs.append(p)
        return p

    def python_module(self, name: str, module: str, *args: str,
                      env: dict | None = None) -> ManagedProcess:
        return self(name, [PYTHON, "-m", module, *args], env)

    def close(self) -> None:
        for p in reversed(self.procs):
            p.stop()
        self.procs.clear()


@pytest.fixture
def launch(tmp_path):
    """Function-scoped launcher: `launch(name, argv)` / `launch.python_module(name, mod, ...)`."""
    launcher = Launcher(tmp_path)
    yield launcher
    launcher.close()


@pytest.fixture(scope="module")
def launch_module(tmp_path_factory):
    """Module-scoped launcher for processes shared by several tests (one start per module)."""
    launcher = Launcher(tmp_path_factory.mktemp("procs"))
    yield launcher
    launcher.close()


def open_bus(connect: str, name: str = "test"):
    """A typed Bus in peer mode connected to one loopback endpoint (caller closes it)."""
    from tether_bus import Bus, TransportConfig, open_session

    session = open_session(TransportConfig(mode="peer", connect=(connect,)))
    return Bus(session, name=name)


def close_bus(bus) -> None:
    bus.close()
    bus.session.close()


def remote_deployment(tmp: Path, gpu_addr: str, router_port: int):
    """Certificates (CA, router for `gpu_addr`, robot/gpu/intruder clients) under tmp/certs and
    orchestration/deployments/remote.yaml loaded against them: (certs dir, Deployment)."""
    from tether_orchestration import load
    from tether_orchestration.certs import CertSpec, create

    certs = tmp / "certs"
    create(CertSpec(out=certs, router_ips=(gpu_addr,), clients=("robot-aloha0", "gpu", "intruder"),
                    stems=("robot", "gpu", "intruder")))
    env = {**os.environ, "TETHER_CERTS": str(certs), "TETHER_GPU_ADDR": gpu_addr,
           "TETHER_ROUTER_PORT": str(router_port)}
    return certs, load(REPO / "orchestration" / "deployments" / "remote.yaml", env=env)
