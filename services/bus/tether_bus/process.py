"""Start-up pieces every tether service process shares: a stop event set by SIGTERM/SIGINT,
and the transport flags validated before any heavy loading starts."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from tether_bus.config import TransportConfig, TransportConfigError


def stop_on_signals(log: logging.Logger) -> threading.Event:
    """An Event set (and logged) on SIGTERM or SIGINT; the service loop waits on it."""
    stop = threading.Event()

    def on_signal(signum, _frame) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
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
