"""Run a deployment's launcher in a background thread of this process (demo, tests, evals).

`tether up` runs the Supervisor in the foreground; tools that drive the running system
themselves start it here instead, wait until every service is ready, and stop it in the
safe order when done.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Callable, TextIO

from tether_orchestration.deployment import Deployment
from tether_orchestration.errors import LaunchError
from tether_orchestration.supervisor import Supervisor


class BackgroundLaunch:
    """Cheap to construct (plans only); `start` launches and waits; `stop` shuts down."""

    def __init__(self, deployment: Deployment, host: str, run_dir: Path, *,
                 profile: str | None = None, out: TextIO) -> None:
        self.sup = Supervisor(deployment, host, profile, run_dir, colour=False, out=out)
        self._thread: threading.Thread | None = None
        self.rc: int | None = None

    def _run(self) -> None:
        self.rc = self.sup.run()

    def start(self, timeout_s: float = 300.0,
              on_ready: Callable[[str], None] | None = None) -> None:
        """Start every service; return once all are ready. LaunchError if they are not."""
        self._thread = threading.Thread(target=self._run, name="launcher", daemon=True)
        self._thread.start()
        shown: set[str] = set()
        deadline = time.monotonic() + timeout_s
        while True:
            for n, p in self.sup.procs.items():
                if p.state == "ready" and n not in shown:
                    shown.add(n)
                    if on_ready:
                        on_ready(n)
            if len(shown) == len(self.sup.procs):
                return
            if not self._thread.is_alive() or self.sup.stopping.is_set():
                raise LaunchError("the deployment stopped while starting")
            if time.monotonic() > deadline:
                waiting = [n for n in self.sup.procs if n not in shown]
                raise LaunchError(f"not ready within {timeout_s:.0f} s: {', '.join(waiting)}")
            time.sleep(0.2)

    def state(self, name: str) -> str:
        return self.sup.procs[name].state

    def restarts(self, name: str) -> int:
        return self.sup.procs[name].restarts

    def pid(self, name: str) -> int | None:
        return self.sup.procs[name].pid

    def stop(self, timeout_s: float = 60.0) -> int | None:
        """Stop in reverse dependency order (smoother first); returns the launcher's code."""
        self.sup.stopping.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        return self.rc
