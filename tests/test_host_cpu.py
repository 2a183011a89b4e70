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
# a busy loop that ends after {s} s of its own CPU, however loaded the host is
BUSY_CPU = "import time\nwhile time.process_time() < {s}: pass\n"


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
    """A neighbour that runs 1 s of CPU in a child of its own, started and reaped inside the
    interval (a compiler run under a build): never seen in /proc at either end, it is found in
    the neighbour's children time. The neighbour starts its child when told and says when it has
    reaped it, so a slow or loaded host (CI) only stretches the interval; whatever else runs is
    measured beside it (everything but the neighbour) and taken off: the rest is about 1 s."""
    code = ("import subprocess, sys\nprint('ready', flush=True)\nsys.stdin.readline()\n"
            f"subprocess.run([sys.executable, '-c', {BUSY_CPU.format(s=1.0)!r}])\n"
            "print('reaped', flush=True)\nsys.stdin.readline()\n")
    neighbour = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, text=True)
    try:
        assert neighbour.stdout.readline().strip() == "ready"
        m, rest = OtherCpu(lambda: ()), OtherCpu(lambda: (neighbour.pid,))
        m.start()
        rest.start()
        t0 = time.monotonic()
        neighbour.stdin.write("go\n")
        neighbour.stdin.flush()
        assert neighbour.stdout.readline().strip() == "reaped"
        time.sleep(0.2)
        v, v_rest = m.stop(), rest.stop()
        wall = time.monotonic() - t0
    finally:
        neighbour.kill()
        neighbour.wait()
    assert v is not None and v_rest is not None
    cpu_s = (v - v_rest) * wall
    assert 0.7 <= cpu_s <= 1.4, (cpu_s, v, v_rest, wall)


def test_stop_before_start_is_an_error() -> None:
    with pytest.raises(RuntimeError, match="before start"):
        OtherCpu(lambda: ()).stop()
