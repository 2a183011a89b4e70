"""Simulated WiFi link: a TCP relay adding delay/jitter, TCP-style loss, bandwidth and cuts.

`tether link --listen 127.0.0.1:A --forward 127.0.0.1:B --profile wifi-busy` (profiles:
none, wifi-good 5 ± 2 ms, wifi-busy 30 ± 15 ms with 1 % "drops" and 50 Mbit/s). Point Zenoh
at A instead of B. Reports the delay it actually applied on exit (Ctrl-C).
"""

from __future__ import annotations


def add_arguments(p) -> None:
    from tether_orchestration.linkemu import add_arguments as link_args

    link_args(p)


def run(args) -> int:
    import asyncio

    from tether_orchestration.linkemu import build, serve

    try:
        emu = build(args)
    except ValueError as e:
        print(f"error: {e}")
        return 2
    asyncio.run(serve(emu, args))
    return 0
