"""Test double for tests/test_remote.py: one small robot-side or GPU-side role per process.

`python tests/remote_agent.py ROLE [transport flags]`, run inside a network namespace:
  policy    serves tether/policy/tiny/infer (InferenceRequest -> ActionChunk)
  gateway   subscribes tether/aloha0/command; prints `cmd tick=T lat_ms=L t=UNIX` per message
  smoother  publishes JointCommand at --rate Hz and queries the policy every 0.25 s
  intruder  tries to publish JointCommands (ticks from 1000000) and to query the policy
Each line of output is one event; tests read them. Never imported by production code.
"""

from __future__ import annotations

import argparse
import logging
import signal
import time

from tether_bus import (
    Bus, BusError, TransportConfig, add_transport_args, open_session,
)
from tether_bus.process import stop_on_signals
from tether_schemas import ActionChunk, InferenceRequest, JointCommand


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("role", choices=["policy", "gateway", "smoother", "intruder"])
    p.add_argument("--rate", type=float, default=50.0)
    p.add_argument("--duration", type=float, default=120.0)
    add_transport_args(p)
    args = p.parse_args()
    stop = stop_on_signals(logging.getLogger("remote_agent"), signals=(signal.SIGTERM,))
    try:
        session = open_session(TransportConfig.from_args(args))
    except Exception as e:  # the test asserts on this line (no credentials -> no session)
        print(f"open failed: {type(e).__name__}: {e}", flush=True)
        return 3
    bus = Bus(session, name=args.role, robot_id="aloha0")
    print(f"open ok routers={len(session.info.routers_zid())}", flush=True)
    if args.role == "policy":
        def infer(req: InferenceRequest) -> ActionChunk:
            return ActionChunk(step=req.step, dt=0.02)
        bus.queryable("infer", InferenceRequest, ActionChunk, infer, model="tiny")
        bus.liveliness_token("action_expert")
        print("serving", flush=True)
        stop.wait(args.duration)
    elif args.role == "gateway":
        def on_cmd(m: JointCommand) -> None:
            now = time.time_ns()
            print(f"cmd tick={m.tick} lat_ms={(now - m.header.stamp_ns) / 1e6:.3f} "
                  f"t={now / 1e9:.3f}", flush=True)
        bus.subscribe("command", JointCommand, on_cmd, robot="aloha0")
        print("subscribed", flush=True)
        stop.wait(args.duration)
    else:
        base = 1_000_000 if args.role == "intruder" else 0
        pub = bus.publisher("command", JointCommand, robot="aloha0")
        t0, k, next_q = time.monotonic(), 0, 0.0
        while not stop.is_set() and time.monotonic() - t0 < args.duration:
            pub.put(JointCommand(position=[0.0] * 14, tick=base + k))
            k += 1
            if time.monotonic() >= next_q:
                next_q = time.monotonic() + 0.25
                t = time.monotonic()
                try:
                    ch = bus.query("infer", InferenceRequest(step=k), ActionChunk, timeout_s=1.0,
                                   model="tiny")
                    print(f"query ok step={ch.step} rtt_ms={(time.monotonic() - t) * 1e3:.1f}",
                          flush=True)
                except BusError as e:  # timeout, Error reply, or Zenoh's own error reply
                    print(f"query failed: {type(e).__name__}", flush=True)
            stop.wait(1.0 / args.rate)
        print(f"published {k}", flush=True)
    bus.close()
    session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
