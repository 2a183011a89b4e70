"""Bounded child processes for `tether demos` / `tether eval`: each service of the stack runs as
its own process on loopback, logs to a file, and is stopped by its pid (SIGTERM, then SIGKILL)
so a demo or eval never leaves robots, smoothers or policies running behind it."""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

log = logging.getLogger("tether.training.procs")

PYTHON = sys.executable


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback(port: int | None = None) -> str:
    return f"tcp/127.0.0.1:{port or free_port()}"


def smoother_binary() -> Path:
    target = Path(os.environ.get("CARGO_TARGET_DIR", "/root/.cache/tether/cargo-target"))
    return target / "release" / "tether-smoother"


class Proc:
    """One child process; stdout+stderr go to `log_path` (readiness lines are found there)."""

    def __init__(self, name: str, argv: list[str], log_path: Path,
                 env: dict[str, str] | None = None) -> None:
        self.name, self.argv, self.log_path = name, argv, Path(log_path)
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "wb")
        # Own process group: a SIGINT at the terminal reaches us, and we stop children in order.
        self.popen = subprocess.Popen(argv, stdout=self._log, stderr=subprocess.STDOUT,
                                      env={**os.environ, **(env or {})}, start_new_session=True)
        log.debug("started %s pid %d: %s", name, self.popen.pid, " ".join(argv))

    @property
    def alive(self) -> bool:
        return self.popen.poll() is None

    def text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def wait_for(self, needle: str, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if needle in self.text():
                return True
            if not self.alive:
                return needle in self.text()
            time.sleep(0.1)
        return False

    def stop(self, timeout_s: float = 8.0) -> int | None:
        """SIGTERM (every service stops safely on it), SIGKILL after `timeout_s`."""
        if self.alive:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("%s (pid %d) ignored SIGTERM for %.0f s: SIGKILL", self.name,
                            self.popen.pid, timeout_s)
                self.popen.kill()
                self.popen.wait(5)
        self._log.close()
        return self.popen.returncode


class Stack:
    """Processes started in order, stopped in reverse order (consumers before producers: the
    smoother brakes while the gateway still executes its commands)."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = Path(log_dir)
        self.procs: list[Proc] = []

    def start(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> Proc:
        p = Proc(name, argv, self.log_dir / f"{name}.log", env)
        self.procs.append(p)
        return p

    def python(self, name: str, module: str, *args: str, env: dict[str, str] | None = None
               ) -> Proc:
        return self.start(name, [PYTHON, "-m", module, *args], env)

    def need(self, proc: Proc, needle: str, timeout_s: float) -> None:
        if not proc.wait_for(needle, timeout_s):
            tail = proc.text()[-2000:]
            raise RuntimeError(f"{proc.name} not ready ({needle!r} not seen in {timeout_s:.0f} s, "
                               f"alive={proc.alive}); log {proc.log_path}:\n{tail}")

    def stop(self, proc: Proc) -> int | None:
        rc = proc.stop()
        if proc in self.procs:
            self.procs.remove(proc)
        return rc

    def close(self) -> None:
        while self.procs:
            self.stop(self.procs[-1])

    def __enter__(self) -> "Stack":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
