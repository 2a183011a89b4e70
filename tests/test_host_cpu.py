"""`tether_training.host_cpu.OtherCpu`: the CPU a neighbour process burns beside an evaluation
is counted, also when it runs in a short-lived child that is gone by the end; the evaluation's
own processes are not. Real processes: busy loops in children."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from tether_training.host_cpu import OtherCpu, all_process_times, process_times

BUSY = "import time\nt = time.monotonic()\nwhile time.monotonic() - t < {s}: pass\n"


def _measure(pids, seconds: float = 1.5) -> float:
    m = OtherCpu(pids)
    m.start()
    time.sleep(seconds)
    v = m.stop()
    assert v is not None
    return v


def test_process_times_read_this_process_and_its_parent() -> None:
    own, children, ppid = process_times(os.getpid())
    assert own > 0 and children >= 0 and ppid == os.getppid()
    assert process_times(2 ** 22 + 12345) is None                 # no such process
    assert os.getpid() in all_process_times()


def test_a_busy_neighbour_counts_and_an_own_process_does_not() -> None:
    child = subprocess.Popen([sys.executable, "-c", BUSY.format(s=30)])
    try:
        time.sleep(0.3)                       # running
        foreign = _measure(lambda: ())         # the busy child is not ours: about one core
        own = _measure(lambda: (child.pid,))   # now it is
    finally:
        child.kill()
        child.wait()
    assert foreign >= 0.6, foreign
    assert own <= foreign - 0.5, (own, foreign)


def test_a_neighbours_short_lived_child_is_counted() -> None:
    """A neighbour that runs 1 s of busy work in a child of its own, started and reaped inside
    the interval (a compiler run under a build): never seen in /proc at either end, it is
    found in the neighbour's children time. About 1 s of CPU over 2.5 s."""
    code = ("import subprocess, sys, time\ntime.sleep(0.5)\n"
            f"subprocess.run([sys.executable, '-c', {BUSY.format(s=1.0)!r}])\ntime.sleep(5)\n")
    neighbour = subprocess.Popen([sys.executable, "-c", code])
    try:
        time.sleep(0.2)
        v = _measure(lambda: (), seconds=2.5)
    finally:
        neighbour.kill()
        neighbour.wait()
    assert 0.3 <= v <= 1.0, v


def test_stop_before_start_is_an_error() -> None:
    with pytest.raises(RuntimeError, match="before start"):
        OtherCpu(lambda: ()).stop()
