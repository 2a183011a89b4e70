"""SIGINT/SIGTERM stop events (tether_bus.process.stop_on_signals) in real child processes.

The regression: a handler that called `Event.set()` itself deadlocked whenever the signal arrived
while the main thread held that Event's condition lock (inside `Event.wait`), which hung
`tether up` in CI. Each child here forces exactly that moment, so the old handler would hang it
and the test's timeout would fail it.
"""

from __future__ import annotations

import signal
import subprocess
import textwrap

from conftest import PYTHON

_CHILD = textwrap.dedent("""\
    import logging, os, signal, sys, threading, time
    from tether_bus.process import stop_on_signals

    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout)
    existing = threading.Event() if sys.argv[1] == "existing" else None
    stop = stop_on_signals(logging.getLogger("child"), existing, text="stopping (test)")
    assert existing is None or stop is existing
    with stop._cond:                      # the moment Event.wait holds this lock
        os.kill(os.getpid(), int(sys.argv[2]))
        for _ in range(20):               # the handler runs at the next bytecodes, here
            time.sleep(0.005)
        print("handler returned while the lock was held", flush=True)
    print("set:", stop.wait(10), flush=True)
    os.kill(os.getpid(), int(sys.argv[2]))  # a second signal is logged, not fatal
    time.sleep(0.3)
    print("exit", flush=True)
""")


def _run(which: str, sig: signal.Signals) -> list[str]:
    out = subprocess.run([PYTHON, "-c", _CHILD, which, str(int(sig))], capture_output=True,
                         text=True, timeout=30)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout.splitlines()


def test_signal_while_the_event_lock_is_held_sets_the_new_event():
    lines = _run("new", signal.SIGTERM)
    assert "handler returned while the lock was held" in lines, lines
    assert "SIGTERM: stopping (test)" in lines
    assert lines.index("set: True") > lines.index("handler returned while the lock was held")
    assert "SIGTERM: already stopping" in lines
    assert lines[-1] == "exit"


def test_sigint_sets_an_existing_event_instead_of_raising_keyboardinterrupt():
    lines = _run("existing", signal.SIGINT)
    assert "SIGINT: stopping (test)" in lines and "set: True" in lines, lines
    assert lines[-1] == "exit"
