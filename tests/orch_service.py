"""Test double for the launcher tests: a tiny tether service that declares a liveliness token.

`python tests/orch_service.py --name NAME --events FILE [--child]` (transport from the usual
flags / TETHER_ZENOH_* set by `tether up`). It appends `start NAME pid` and, on SIGTERM,
`stop NAME pid` (with a monotonic stamp) to FILE so a test can check the order; `--child` also
starts a grandchild `sleep` in its process group, which the launcher must not leave behind.
Never imported by production code.
"""

from __future__ import annotations

import argparse
import logging
import os
import subprocess
import time

from tether_bus import Bus, TransportConfig, add_transport_args, open_session
from tether_bus.process import stop_on_signals


def note(path: str, text: str) -> None:
    with open(path, "a") as f:
        f.write(f"{time.monotonic():.6f} {text}\n")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_transport_args(p)
    p.add_argument("--name", required=True)
    p.add_argument("--events", required=True)
    p.add_argument("--child", action="store_true")
    p.add_argument("--stop-delay", type=float, default=0.2, help="time to 'bring to a hold'")
    args = p.parse_args()
    stop = stop_on_signals(logging.getLogger("orch_service"))
    session = open_session(TransportConfig.from_args(args))
    bus = Bus(session, name=args.name)
    child = subprocess.Popen(["sleep", "300"]) if args.child else None
    bus.liveliness_token(args.name)
    note(args.events, f"start {args.name} {os.getpid()}")
    print(f"{args.name} up", flush=True)
    stop.wait()
    note(args.events, f"stop {args.name} {os.getpid()}")
    time.sleep(args.stop_delay)
    if child is not None:
        child.terminate()
        child.wait()
    bus.close()
    session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
