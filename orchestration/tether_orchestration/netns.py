"""Two network namespaces joined by a veth pair, for tests of the remote set-up on one machine.

Addresses are 10.x only, and only inside the namespaces this helper creates; `delete()` kills
whatever still runs inside them and removes them (the veth pair goes with them). An optional
`tbf` qdisc limits the bandwidth of each side (the kernel here has no netem; delay, jitter and
loss come from the user-space link emulator instead). Needs root and a working `ip netns`;
`check()` says why not.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from dataclasses import dataclass

from tether_orchestration.errors import OrchestrationError


class NetnsUnavailable(OrchestrationError):
    """Network namespaces cannot be used here (the reason is the message)."""


def _run(*argv: str) -> str:
    r = subprocess.run(argv, capture_output=True, text=True, timeout=20)
    if r.returncode != 0:
        raise OrchestrationError(f"{' '.join(argv)}: {r.stderr.strip() or r.returncode}")
    return r.stdout


def check() -> None:
    """Raise NetnsUnavailable with a clear reason unless we may create namespaces."""
    if os.geteuid() != 0:
        raise NetnsUnavailable("network namespace tests need root (ip netns add)")
    probe = f"tprobe{os.getpid()}"
    try:
        _run("ip", "netns", "add", probe)
    except (OrchestrationError, FileNotFoundError, subprocess.TimeoutExpired) as e:
        raise NetnsUnavailable(f"`ip netns add` does not work here: {e}") from None
    try:
        _run("ip", "netns", "del", probe)
    except OrchestrationError as e:
        raise NetnsUnavailable(f"`ip netns del` does not work here: {e}") from None


@dataclass
class NetnsPair:
    """`a` (e.g. the GPU host) at 10.<net>.1, `b` (the robot) at 10.<net>.2, on a /30."""

    tag: str
    net: str = "10.77.0"
    bandwidth_mbit: float | None = None

    def __post_init__(self) -> None:
        if not self.net.startswith("10."):
            raise ValueError("namespace addresses stay in 10.0.0.0/8")
        self.a, self.b = f"t{self.tag}a", f"t{self.tag}b"
        self.addr_a, self.addr_b = f"{self.net}.1", f"{self.net}.2"
        self._veth_a, self._veth_b = f"v{self.tag}a"[:15], f"v{self.tag}b"[:15]
        self.created = False

    def create(self) -> "NetnsPair":
        check()
        try:
            _run("ip", "netns", "add", self.a)
            _run("ip", "netns", "add", self.b)
            self.created = True
            _run("ip", "link", "add", self._veth_a, "netns", self.a, "type", "veth",
                 "peer", "name", self._veth_b, "netns", self.b)
            for ns, dev, addr in ((self.a, self._veth_a, self.addr_a),
                                  (self.b, self._veth_b, self.addr_b)):
                _run("ip", "-n", ns, "link", "set", "lo", "up")
                _run("ip", "-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
                _run("ip", "-n", ns, "link", "set", dev, "up")
                if self.bandwidth_mbit:
                    # token bucket: rate as given, ~10 ms of burst, 50 ms of queue
                    burst = max(1600, int(self.bandwidth_mbit * 1e6 / 8 * 0.01))
                    _run("ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root",
                         "tbf", "rate", f"{self.bandwidth_mbit}mbit", "burst", str(burst),
                         "latency", "50ms")
        except Exception:
            self.delete()
            raise
        return self

    def exec_argv(self, ns: str, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", ns, *argv]

    def pids(self, ns: str) -> list[int]:
        try:
            return [int(x) for x in _run("ip", "netns", "pids", ns).split()]
        except OrchestrationError:
            return []

    def delete(self) -> None:
        """Kill what still runs inside, then remove both namespaces."""
        if not self.created:
            return
        for sig in (signal.SIGTERM, signal.SIGKILL):
            left = [p for ns in (self.a, self.b) for p in self.pids(ns)]
            for pid in left:
                try:
                    os.kill(pid, sig)
                except ProcessLookupError:
                    pass
            if left and sig == signal.SIGTERM:
                time.sleep(1.0)
        for ns in (self.a, self.b):
            try:
                _run("ip", "netns", "del", ns)
            except OrchestrationError:
                pass  # already gone
        self.created = False

    def __enter__(self) -> "NetnsPair":
        return self.create()

    def __exit__(self, *exc) -> None:
        self.delete()
