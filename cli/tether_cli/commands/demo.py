"""The main demo. Until the policy services and the launcher land, it runs the bus smoke
demo: a Rust process publishes typed JointState messages that this Python process decodes,
and a Python queryable answers a Rust query, over loopback Zenoh.
"""

from __future__ import annotations

import json
import socket
import subprocess
import threading
import time

from tether_cli.paths import rust_bin


def add_arguments(p) -> None:
    p.add_argument("--count", type=int, default=20, help="messages to publish (default 20)")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(args) -> int:
    from tether_bus import Bus, TransportConfig, open_session
    from tether_schemas import EmbodimentDescription, JointState

    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    bus = Bus(open_session(TransportConfig(listen=(ep,))), name="demo")
    got: list[JointState] = []
    lock = threading.Lock()

    def on_state(m: JointState) -> None:
        with lock:
            got.append(m)

    bus.subscribe("state", JointState, on_state, robot="demo0")
    bus.queryable("describe", EmbodimentDescription, EmbodimentDescription,
                  lambda _req: EmbodimentDescription(platform="demo"), allow_empty=True,
                  robot="demo0")
    probe = str(rust_bin("tether-bus-probe"))
    t0 = time.monotonic()
    pub = subprocess.run([probe, "--connect", ep, "--robot", "demo0", "publish", "--count",
                          str(args.count), "--period-ms", "5"], capture_output=True, text=True,
                         timeout=30)
    desc = subprocess.run([probe, "--connect", ep, "--robot", "demo0", "describe"],
                          capture_output=True, text=True, timeout=30)
    time.sleep(0.2)
    reply = json.loads(desc.stdout.strip().splitlines()[-1]) if desc.stdout.strip() else {}
    with lock:
        n = len(got)
    print(f"Rust -> Python JointState: {n}/{args.count} received")
    print(f"Rust query -> Python describe: platform={reply.get('platform')!r}")
    bus.close()
    bus.session.close()
    ok = n == args.count and reply.get("platform") == "demo" and pub.returncode == 0
    print(json.dumps({"demo": "bus-smoke", "received": n, "published": args.count,
                      "describe_ok": reply.get("platform") == "demo",
                      "seconds": round(time.monotonic() - t0, 2), "ok": ok}))
    return 0 if ok else 1
