"""How busy the host was beside an evaluation: CPU time spent by processes outside a given set
over an interval, in cores (Linux `/proc`).

Closed-loop results on this 2-core machine move with what else runs: session 25's best ALOHA
checkpoint scored 3/8 with a Rust build beside it and 0/8 on an idle host (docs/evaluation.md).
A load average cannot tell the evaluation's own processes (gateway, encoder, expert, smoother,
link) from a neighbour, so each episode measures the neighbours directly: the CPU time of every
other process (`/proc/<pid>/stat`), divided by the wall time. 0 means nothing else ran; 1 means
another core's worth.

Why not the host's busy time (`/proc/stat`) minus the stack's: on this VM the two disagree by up
to 0.3 cores over 10 s with nothing else running (session 28), per smoother process. /proc/stat
samples each CPU at the tick, and the smoother's 500 Hz loop locks to some phase of it, while a
process's own times come from its measured run time. So every process is read the same way.
Short-lived neighbours (a build's compiler runs) are caught too: a reaped child's time moves
into its parent's `cutime`/`cstime`, which is read with it.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable

TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def process_times(pid: int | str) -> tuple[int, int, int] | None:
    """(own utime + stime, reaped children's cutime + cstime, parent pid) in clock ticks, or
    None once the process is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            text = f.read()
    except OSError:
        return None
    # the command name (field 2) may hold spaces: the fields after it follow the last ")"
    rest = text[text.rindex(")") + 2:].split()
    # proc(5) fields 4 (ppid), 14-17 (utime, stime, cutime, cstime); rest[0] is field 3
    return int(rest[11]) + int(rest[12]), int(rest[13]) + int(rest[14]), int(rest[1])


def all_process_times() -> dict[int, tuple[int, int, int]] | None:
    """process_times of every process, or None where there is no /proc."""
    try:
        names = os.listdir("/proc")
    except OSError:
        return None
    out = {}
    for n in names:
        if n.isdigit() and (t := process_times(n)) is not None:
            out[int(n)] = t
    return out


class OtherCpu:
    """`start()` then `stop()`: the cores' worth of CPU spent over the interval by processes
    other than `pids()` (called at both ends) and this process. `stop()` returns None where
    /proc is missing."""

    def __init__(self, pids: Callable[[], Iterable[int]]) -> None:
        self._pids = pids
        self._t0: float | None = None
        self._start: dict[int, tuple[int, int, int]] | None = None
        self._own0: set[int] = set()

    def _own(self) -> set[int]:
        return {os.getpid(), *self._pids()}

    def start(self) -> None:
        self._own0, self._start, self._t0 = self._own(), all_process_times(), time.monotonic()

    def stop(self) -> float | None:
        if self._t0 is None:
            raise RuntimeError("OtherCpu.stop() before start()")
        end, wall = all_process_times(), time.monotonic() - self._t0
        if self._start is None or end is None or wall <= 0:
            return None
        own = self._own0 | self._own()
        total = 0
        for pid, (self1, child1, _) in end.items():
            if pid not in own:
                self0, child0, _ = self._start.get(pid, (0, 0, 0))
                total += (self1 - self0) + (child1 - child0)
        for pid, (self0, child0, ppid) in self._start.items():
            # gone: its parent's children time now holds its whole life, so take off what it
            # had used before the interval. Under one of ours (reaped into our own time) its
            # share was never added; nothing to take off.
            if pid not in end and pid not in own and ppid not in own:
                total -= self0 + child0
        return max(0.0, total / TICKS / wall)
