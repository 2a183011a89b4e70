"""Test helper for tests/test_remote_stack.py: a robot-side observer of the real smoother.

`python tests/remote_stack_observer.py --robot-id aloha0 [transport flags]`, run inside the robot
network namespace as a peer connected to the smoother's loopback listener (peers do not forward
for each other, so it must connect to the publisher itself). One JSON object per line:
  {"ev": "status", "t": UNIX, "state": N, "chunks": N, "rejected": N, "stale": N,
   "violations": N, "delay": D, "error": "..."}
  {"ev": "request", "t": UNIX, "step": K, "stamp": UNIX}   (the smoother's copy, stamped at send)
  {"ev": "chunk", "t": UNIX, "step": K}                      (an accepted chunk, re-published)
Never imported by production code.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time

from tether_bus import Bus, TransportConfig, add_transport_args, open_session
from tether_bus.process import stop_on_signals
from tether_schemas import ActionChunk, InferenceRequest, SmootherStatus

_lock = threading.Lock()


def _emit(obj: dict) -> None:
    with _lock:
        sys.stdout.write(json.dumps(obj) + "\n")
        sys.stdout.flush()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robot-id", default="aloha0")
    add_transport_args(p)
    args = p.parse_args()
    stop = stop_on_signals(logging.getLogger("remote_stack_observer"), signals=(signal.SIGTERM,))
    session = open_session(TransportConfig.from_args(args))
    bus = Bus(session, name="observer", robot_id=args.robot_id)

    def on_status(m: SmootherStatus) -> None:
        _emit({"ev": "status", "t": time.time(), "state": int(m.state),
               "chunks": m.chunks_received, "rejected": m.chunks_rejected,
               "stale": m.stale_chunks, "violations": m.limit_violations,
               "delay": m.delay_estimate_steps, "error": m.last_error})

    def on_request(m: InferenceRequest) -> None:
        _emit({"ev": "request", "t": time.time(), "step": m.step,
               "stamp": m.header.stamp_ns / 1e9})

    def on_chunk(m: ActionChunk) -> None:
        _emit({"ev": "chunk", "t": time.time(), "step": m.step})

    bus.subscribe("status", SmootherStatus, on_status, robot=args.robot_id)
    bus.subscribe("request", InferenceRequest, on_request, robot=args.robot_id)
    bus.subscribe("chunk", ActionChunk, on_chunk, robot=args.robot_id)
    _emit({"ev": "subscribed", "t": time.time()})
    stop.wait()
    bus.close()
    session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
