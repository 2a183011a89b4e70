"""Rerun view of a run: `tether view run.mcap [--save out.rrd]` or
`tether view --live --robot-id aloha0 [--save out.rrd]`. Camera frames, joint positions vs
commands, each chunk's future trajectory, chunk arrivals and delays on one timeline. Without
--save a Rerun viewer is spawned (needs a display)."""

from __future__ import annotations

import logging

log = logging.getLogger("tether.viewer")


def add_arguments(p) -> None:
    from tether_bus import add_transport_args

    p.add_argument("file", nargs="?", metavar="FILE.mcap", help="recording to view")
    p.add_argument("--live", action="store_true", help="view a running robot instead")
    p.add_argument("--robot-id", help="robot to view live (with --live)")
    p.add_argument("--save", metavar="OUT.rrd", help="write an .rrd file instead of a viewer")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="with --live: stop after S seconds (default: until Ctrl-C)")
    add_transport_args(p)


def run(args) -> int:
    if args.live == bool(args.file):
        log.error("give either FILE.mcap or --live --robot-id R")
        return 2
    from tether_recorder.viewer import view_file, view_live

    if args.file:
        from tether_recorder.reader import RecordingError

        try:
            counts = view_file(args.file, save=args.save)
        except RecordingError as e:
            log.error("%s", e)
            return 1
        print(f"logged {sum(counts.values())} messages: {counts}"
              + (f"; wrote {args.save}" if args.save else ""))
        return 0
    if not args.robot_id:
        log.error("--live needs --robot-id")
        return 2
    from tether_bus import Bus, TransportConfig, TransportConfigError, open_session
    from tether_bus.process import stop_on_signals

    try:
        transport = TransportConfig.from_args(args)
    except TransportConfigError as e:
        log.error("bad transport flags: %s", e)
        return 2
    stop = stop_on_signals(log)
    session = open_session(transport)
    bus = Bus(session, name="viewer", robot_id=args.robot_id)
    try:
        counts = view_live(bus, args.robot_id, save=args.save, duration_s=args.duration,
                           stop=stop)
    finally:
        bus.close()
        session.close()
    print(f"logged {sum(counts.values())} messages: {counts}"
          + (f"; wrote {args.save}" if args.save else ""))
    return 0
