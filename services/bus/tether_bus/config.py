"""One way to open a Zenoh session, shared by every tether process (same flags everywhere).

Multicast scouting is always off: tether only contacts endpoints it is told about
(loopback by default). A config file that turns multicast scouting on is rejected.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class TransportConfigError(ValueError):
    """The transport flags or config file are unusable."""


@dataclass(frozen=True)
class TransportConfig:
    """Zenoh session settings. `config_file` is a Zenoh JSON5 file applied first."""

    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    extra: dict = field(default_factory=dict)  # json path -> value, applied last

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client", "router"):
            raise TransportConfigError(f"--mode must be peer, client or router, not {self.mode!r}")
        for ep in (*self.connect, *self.listen):
            if "/" not in ep:
                raise TransportConfigError(f"endpoint {ep!r} is not '<proto>/<addr>:<port>'")

    def to_zenoh(self) -> zenoh.Config:
        if self.config_file:
            path = Path(self.config_file)
            if not path.exists():
                raise TransportConfigError(f"--config {path}: no such file")
            conf = zenoh.Config.from_file(str(path))
            if conf.get_json("scouting/multicast/enabled") == "true":
                raise TransportConfigError(
                    f"--config {path}: scouting/multicast/enabled is true; tether never "
                    "multicasts, give explicit endpoints instead")
        else:
            conf = zenoh.Config.from_json5("{}")
        # Never multicast: the default would send scouting traffic to the LAN.
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("mode", json.dumps(self.mode))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        elif self.mode != "router":
            # No listener unless asked: peers reach each other through explicit connects.
            conf.insert_json5("listen/endpoints", "[]")
        for path, value in self.extra.items():
            conf.insert_json5(path, json.dumps(value))
        if conf.get_json("scouting/multicast/enabled") != "false":
            raise TransportConfigError("multicast scouting must stay disabled")
        return conf

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "TransportConfig":
        return cls(mode=args.mode, connect=tuple(args.connect or ()),
                   listen=tuple(args.listen or ()), config_file=args.config)


def add_transport_args(parser: argparse.ArgumentParser) -> None:
    """The flags of every tether process: --mode --connect --listen --config."""
    g = parser.add_argument_group("transport (Zenoh)")
    g.add_argument("--mode", default=os.environ.get("TETHER_ZENOH_MODE", "peer"),
                   choices=["peer", "client", "router"], help="Zenoh mode (default: peer)")
    g.add_argument("--connect", action="append", metavar="ENDPOINT",
                   default=_env_list("TETHER_ZENOH_CONNECT"),
                   help=f"endpoint to connect to, repeatable (e.g. {DEFAULT_ENDPOINT})")
    g.add_argument("--listen", action="append", metavar="ENDPOINT",
                   default=_env_list("TETHER_ZENOH_LISTEN"),
                   help="endpoint to listen on, repeatable (e.g. tcp/127.0.0.1:0)")
    g.add_argument("--config", metavar="FILE", default=os.environ.get("TETHER_ZENOH_CONFIG"),
                   help="Zenoh JSON5 config file (multicast scouting is forced off)")


def _env_list(name: str) -> list[str] | None:
    v = os.environ.get(name)
    return [x for x in v.split(",") if x] if v else None


def open_session(cfg: TransportConfig) -> zenoh.Session:
    return zenoh.open(cfg.to_zenoh())
