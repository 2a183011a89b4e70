"""Start-up pieces every tether process shares: a stop event set by SIGTERM/SIGINT, and the
transport flags validated before any heavy loading starts."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading

from tether_bus.config import TransportConfig, TransportConfigError


class _SignalRelay:
    """Carries a signal from its handler to a thread that sets the stop Event.

    The handler itself must not call `Event.set()`: a handler runs in the main thread between
    two bytecodes, and when the main thread is inside `Event.wait(timeout)` on that same Event it
    may be holding the Event's (non-reentrant) condition lock, so `set()` would wait on itself
    forever. That hung `tether up` once in CI (SIGINT logged, nothing stopped, 60 s later the
    test's SIGTERM logged too). The handler here only writes the signal number to a pipe, which
    takes no Python lock; one daemon thread reads it, logs, and sets the Event."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._w: int | None = None
        self._target: tuple[threading.Event, logging.Logger, str] | None = None

    def install(self, event: threading.Event, log: logging.Logger, text: str,
                signals: tuple[signal.Signals, ...]) -> None:
        with self._lock:
            if self._w is None:
                r, w = os.pipe()
                os.set_blocking(w, False)
                self._w = w
                threading.Thread(target=self._relay, args=(r,), daemon=True,
                                 name="signal-relay").start()
            self._target = (event, log, text)  # handlers are process-wide: the last one wins
        for sig in signals:
            signal.signal(sig, self._on_signal)

    def _on_signal(self, signum: int, _frame) -> None:
        try:
            os.write(self._w, bytes([signum]))
        except BlockingIOError:
            pass  # the pipe is full of pending signals: a stop is already on its way

    def _relay(self, r: int) -> None:
        while True:
            data = os.read(r, 64)
            if not data:
                return
            with self._lock:
                target = self._target
            if target is None:
                continue
            event, log, text = target
            for signum in data:
                name = signal.Signals(signum).name
                if event.is_set():
                    log.info("%s: already stopping", name)
                else:
                    log.info("%s: %s", name, text)
            event.set()


_RELAY = _SignalRelay()


def stop_on_signals(log: logging.Logger, event: threading.Event | None = None, *,
                    text: str = "stopping",
                    signals: tuple[signal.Signals, ...] = (signal.SIGTERM, signal.SIGINT),
                    ) -> threading.Event:
    """An Event set (and logged as `<SIGNAL>: <text>`) on SIGTERM or SIGINT; the process's loop
    waits on it. Pass `event` to have an existing Event set. Signal handlers can only be
    installed from the main thread; called from another thread this just returns the Event."""
    stop = event if event is not None else threading.Event()
    if threading.current_thread() is threading.main_thread():
        _RELAY.install(stop, log, text, signals)
    return stop


def transport_or_none(args: argparse.Namespace) -> TransportConfig | None:
    """The session settings from the standard flags, or None after printing why they are bad
    (checked before loading models, so a typo fails in milliseconds, not after a minute)."""
    try:
        transport = TransportConfig.from_args(args)
        transport.to_zenoh()
    except TransportConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return None
    return transport
