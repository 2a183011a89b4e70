"""Run one gateway as a process: open the session, serve, stop cleanly on SIGTERM/SIGINT."""

from __future__ import annotations

import logging
import os
import threading
import time

from tether_bus import Bus, TransportConfig, open_session
from tether_bus.process import stop_on_signals

from tether_gateway.gateway import RobotGateway
from tether_gateway.node import GatewayNode

log = logging.getLogger("tether.gateway")


def setup_logging() -> None:
    """Level from TETHER_LOG (default INFO), one line per record on stderr."""
    logging.basicConfig(level=os.environ.get("TETHER_LOG", "INFO").upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def serve(gateway: RobotGateway, transport: TransportConfig, *,
          duration_s: float | None = None, stop: threading.Event | None = None) -> GatewayNode:
    """Serve until SIGTERM/SIGINT, `stop` is set, or `duration_s` elapses; then stop safely."""
    stop = stop_on_signals(log, stop)
    session = open_session(transport)
    node = GatewayNode(gateway, Bus(session, name="gateway", robot_id=gateway.config.robot_id))
    try:
        node.start()
        deadline = None if duration_s is None else time.monotonic() + duration_s
        while not stop.is_set():
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                log.info("duration %.1f s elapsed: stopping", duration_s)
                break
            stop.wait(0.5 if left is None else min(0.5, left))
    finally:
        node.stop()   # holds the last position before the session goes away
        session.close()
    return node
