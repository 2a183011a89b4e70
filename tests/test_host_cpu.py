"""`tether_training.host_cpu.OtherCpu`: the CPU a neighbour process burns beside an evaluation
is counted, the evaluation's own processes are not. Real processes: a busy loop in a child."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from tether_training.host_cpu import OtherCpu, host_busy_ticks, process_ticks

BUSY = "import time\nt = time.monotonic()\nwhile time.monotonic() - t < 30: pass\n"


def _measure(pids) -> float:
    m = OtherCpu(pids)
    m.start()
    time.sleep(1.5)
    v = m.stop()
    assert v is not None
    return v


def test_a_busy_neighbour_counts_and_an_own_process_does_not() -> None:
    assert host_busy_ticks() is not None and process_ticks(os.getpid()) > 0
    child = subprocess.Popen([sys.executable, "-c", BUSY])
    try:
        time.sleep(0.3)                       # running
        foreign = _measure(lambda: ())         # the busy child is not ours: about one core
        own = _measure(lambda: (child.pid,))   # now it is
    finally:
        child.kill()
        child.wait()
    assert foreign >= 0.6, foreign
    assert own <= foreign - 0.5, (own, foreign)


def test_stop_before_start_is_an_error() -> None:
    with pytest.raises(RuntimeError, match="before start"):
        OtherCpu(lambda: ()).stop()


def test_a_process_gone_by_the_end_counts_nothing() -> None:
    """Its CPU in the interval is then the neighbour's (about one core here), not minus what
    it had used before the interval (which would read about two)."""
    child = subprocess.Popen([sys.executable, "-c", BUSY])
    m = OtherCpu(lambda: (child.pid,))
    time.sleep(0.5)
    m.start()
    time.sleep(0.5)
    child.kill()
    child.wait()
    assert process_ticks(child.pid) == 0
    v = m.stop()
    assert v is not None and v < 1.6, v
