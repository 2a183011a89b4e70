"""A Zenoh router in-process (eclipse-zenoh, `mode: router`): `python -m tether_orchestration.router`.

No `zenohd` binary is needed. Takes the usual transport flags (or TETHER_ZENOH_* from the
launcher); TLS, authentication and access control come from `--config FILE`. Declares the
liveliness token `tether/alive/router/<id>` once listening, and exits cleanly on SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import logging
import os

from tether_bus import Bus, TransportConfig, add_transport_args, open_session
from tether_bus.process import stop_on_signals

log = logging.getLogger("tether.router")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tether_orchestration.router",
                                description=__doc__.splitlines()[0])
    add_transport_args(p)
    p.set_defaults(mode=os.environ.get("TETHER_ZENOH_MODE", "router"))
    args = p.parse_args(argv)
    logging.basicConfig(level=os.environ.get("TETHER_LOG", "info").upper(),
                        format="%(asctime)s %(levelname).1s %(name)s: %(message)s")
    if args.mode != "router":
        p.error("the router runs in --mode router")
    cfg = TransportConfig.from_args(args)
    if not cfg.listen and not cfg.config_file:
        p.error("a router needs a --listen endpoint (or listen/endpoints in --config)")
    stop = stop_on_signals(log)
    session = open_session(cfg)
    bus = Bus(session, name="router")
    bus.liveliness_token("router", str(session.info.zid()))
    log.info("router %s listening on %s", session.info.zid(), ", ".join(cfg.listen) or "(from --config)")
    stop.wait()
    log.info("router stopping")
    bus.close()
    session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
