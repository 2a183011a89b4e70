"""Record one robot's tether keys (state, command, cameras, requests, chunks, status) to an
MCAP file with protobuf schemas: `tether record --robot-id aloha0 --out run.mcap`."""

from __future__ import annotations


def add_arguments(p) -> None:
    from tether_recorder.cli import add_arguments as add

    add(p)


def run(args) -> int:
    from tether_recorder.cli import run as run_recorder

    return run_recorder(args)
