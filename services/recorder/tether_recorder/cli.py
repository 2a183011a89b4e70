"""Command line of the recorder service (shared by `python -m tether_recorder` and
`tether record`): the same transport flags as every tether process."""

from __future__ import annotations

import argparse
import logging
import os
import time

log = logging.getLogger("tether.recorder")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from tether_bus import add_transport_args

    p.add_argument("--robot-id", required=True, help="robot whose keys to record (aloha0)")
    p.add_argument("--out", required=True, metavar="FILE.mcap", help="MCAP file to write")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--task", default="", help="mark an episode with this task at start")
    p.add_argument("--instruction", default="", help="instruction of that episode")
    p.add_argument("--seed", type=int, default=0, help="seed of that episode")
    p.add_argument("--compression", default="zstd", choices=["zstd", "lz4", "none"])
    p.add_argument("--chunk-size", type=int, default=256 * 1024, metavar="BYTES",
                   help="MCAP chunk size; a crash loses at most the open chunk")
    p.add_argument("--no-episode-poll", action="store_true",
                   help="do not poll tether/<robot>/episode/status")
    add_transport_args(p)


def run(args: argparse.Namespace) -> int:
    from tether_bus import Bus, TransportConfig, TransportConfigError, open_session
    from tether_bus.process import stop_on_signals

    from tether_recorder.recorder import Recorder, RecorderConfig, RecorderError
    from tether_recorder.mcap_sink import SinkError

    try:
        cfg = RecorderConfig(robot_id=args.robot_id, out=args.out, duration_s=args.duration,
                             chunk_size=args.chunk_size, compression=args.compression,
                             episode_poll_s=0.0 if args.no_episode_poll else 0.5)
        transport = TransportConfig.from_args(args)
    except (RecorderError, SinkError, TransportConfigError, KeyError) as e:
        log.error("bad configuration: %s", e)
        return 2
    stop = stop_on_signals(log)
    session = open_session(transport)
    bus = Bus(session, name="recorder", robot_id=cfg.robot_id)
    rec = Recorder(cfg, bus)
    try:
        rec.start()
    except SinkError as e:
        log.error("%s", e)
        bus.close()
        session.close()
        return 1
    try:
        if args.task or args.instruction:
            rec.record_episode(args.task, args.instruction, args.seed)
        print(f"RECORDING {cfg.out}", flush=True)   # readiness line for scripts and tests
        deadline = None if cfg.duration_s is None else time.monotonic() + cfg.duration_s
        while not stop.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                log.info("duration %.1f s elapsed: stopping", cfg.duration_s)
                break
            stop.wait(0.2)
    finally:
        rec.stop()
        bus.close()
        session.close()
    print(f"wrote {cfg.out}: {sum(rec.stats.messages.values())} messages on "
          f"{len(rec.stats.messages)} channels", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tether_recorder",
                                description="Record one robot's tether keys to MCAP.")
    add_arguments(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=os.environ.get("TETHER_LOG", "INFO").upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return run(args)
