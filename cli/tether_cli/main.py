"""`tether` command line: one entry point, one module per subcommand (tether_cli.commands).

Command modules import nothing heavy at module level so that `tether --help` stays instant.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import signal
import sys

# (name, module in tether_cli.commands, one-line help)
COMMANDS: list[tuple[str, str, str]] = [
    ("demo", "demo", "run the main demo (sim robot + smoother + policy), print a summary"),
    ("test", "test", "run every test: schema freshness, Rust tests, Python tests"),
    ("schemas", "schemas", "regenerate (or --check) generated schema code and golden vectors"),
    ("bench", "bench", "benchmarks: print a table and, as the last line, one JSON object"),
    ("sim", "sim", "run a MuJoCo sim gateway (python -m tether_sim)"),
    ("smoother", "smoother", "run the Rust trajectory smoother"),
    ("chunks", "chunks", "scripted chunk source (sinusoid / scripted pick), not the policy"),
    ("record", "record", "record a robot's keys to MCAP (protobuf schemas, crash-safe)"),
    ("view", "view", "Rerun view of a recording or a live robot (--save out.rrd)"),
    ("up", "up", "start a deployment file's services for one host, supervise, stop safely"),
    ("ps", "ps", "show the services started by `tether up`"),
    ("certs", "certs", "create a development CA + router and client TLS certificates"),
    ("link", "link", "simulated WiFi link (TCP relay with delay, jitter, loss, bandwidth, cuts)"),
    ("demos", "demos", "record scripted demonstrations to MCAP through the real stack"),
    ("scene-views", "scene_views",
     "render many seeded scenes' first views + cube positions (localisation training data)"),
    ("train", "train", "train the tiny policy on recorded episodes (checkpoint + loss curve)"),
    ("train-target", "train_target",
     "fine-tune a checkpoint's VLM target head (where and how turned the named object is)"),
    ("train-yaw-reader", "train_yaw_reader",
     "add a yaw reader to a checkpoint's VLM (the named object's yaw from the pixels)"),
    ("eval", "eval", "closed-loop success rate of a checkpoint through the distributed stack"),
    ("eval-offline", "eval_offline",
     "offline fit of a checkpoint: served chunks vs recorded demonstrations, in seconds"),
]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="tether",
        description="tether: deploy Vision-Language-Action policies over Zenoh",
        epilog="Logging level: TETHER_LOG=debug|info|warning (default info).")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, module, help_ in COMMANDS:
        mod = importlib.import_module(f"tether_cli.commands.{module}")
        sp = sub.add_parser(name, help=help_, description=(mod.__doc__ or help_).strip())
        mod.add_arguments(sp)
        sp.set_defaults(_run=mod.run)
    return p


def _exit_on_sigterm() -> None:
    """SIGTERM unwinds like Ctrl-C: `with` blocks and `finally` clauses run, so the child
    processes of `tether eval`, `demos` and `bench` (each in its own session, which the signal
    does not reach) are stopped instead of orphaned. Python's default would end the process
    at once and leave the sim, smoother and policy running. A second SIGTERM while that
    cleanup runs is ignored; the cleanup is bounded (SIGKILL 8 s after a child's SIGTERM).
    Commands that handle signals themselves (`demo`, `up`, `view`) install their own."""
    def on_term(signum: int, _frame) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        logging.getLogger("tether").warning("SIGTERM: stopping")
        raise SystemExit(128 + signum)
    signal.signal(signal.SIGTERM, on_term)


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=os.environ.get("TETHER_LOG", "info").upper(),
                        format="%(asctime)s %(levelname).1s %(name)s: %(message)s",
                        datefmt="%H:%M:%S")
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 0
    if rest and not getattr(args, "_passthrough", False):
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    args._rest = rest
    _exit_on_sigterm()
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
