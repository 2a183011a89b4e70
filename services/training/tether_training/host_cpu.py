"""How busy the host was beside an evaluation: CPU time spent outside a given set of processes
over an interval, in cores (Linux `/proc`).

Closed-loop results on this 2-core machine move with what else runs: session 25's best ALOHA
checkpoint scored 3/8 with a Rust build beside it and 0/8 on an idle host (docs/evaluation.md).
A load average cannot tell the evaluation's own processes (gateway, encoder, expert, smoother,
link) from a neighbour, so each episode measures the neighbour directly: the host's busy time
(`/proc/stat`) minus the busy time of the stack's processes (`/proc/<pid>/stat`) and of this
process, divided by the wall time. 0 means nothing else ran; 1 means another core's worth.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable

TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def host_busy_ticks() -> int | None:
    """All CPUs' busy time since boot (user, nice, system, irq, softirq), or None off Linux."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu":
        return None
    user, nice, system, _idle, _iowait, irq, softirq = (int(x) for x in fields[1:8])
    return user + nice + system + irq + softirq


def process_ticks(pid: int) -> int:
    """utime + stime of one process (all its threads); 0 once it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            text = f.read()
    except OSError:
        return 0
    # the command name (field 2) may hold spaces: the fields after it follow the last ")"
    rest = text[text.rindex(")") + 2:].split()
    return int(rest[11]) + int(rest[12])      # fields 14 and 15 of proc(5)


class OtherCpu:
    """`start()` then `stop()`: the cores' worth of CPU the host spent outside `pids()` (called
    at both ends; a process present at only one end counts from 0) and this process.
    `stop()` returns None where /proc is missing."""

    def __init__(self, pids: Callable[[], Iterable[int]]) -> None:
        self._pids = pids
        self._t0: float | None = None
        self._host0: int | None = None
        self._own0: dict[int, int] = {}

    def _own(self) -> dict[int, int]:
        pids = {os.getpid(), *self._pids()}
        return {p: process_ticks(p) for p in pids}

    def start(self) -> None:
        self._t0, self._host0, self._own0 = time.monotonic(), host_busy_ticks(), self._own()

    def stop(self) -> float | None:
        if self._t0 is None:
            raise RuntimeError("OtherCpu.stop() before start()")
        host1, own1, wall = host_busy_ticks(), self._own(), time.monotonic() - self._t0
        if self._host0 is None or host1 is None or wall <= 0:
            return None
        # a process gone by now reads 0: its share of the interval cannot be known, so it
        # counts nothing (stop before stopping the processes)
        own = sum(max(0, t - self._own0.get(p, 0)) for p, t in own1.items())
        return max(0.0, (host1 - self._host0 - own) / TICKS / wall)
