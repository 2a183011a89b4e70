"""User-space link emulator: a TCP relay that behaves like a WiFi hop (the kernel here has no netem).

`python -m tether_orchestration.linkemu --listen 127.0.0.1:A --forward 127.0.0.1:B
--profile wifi-busy` (also `tether link ...`). Each accepted connection is relayed to
`--forward`; every chunk read in either direction is released after `delay ± jitter`, never
before the previous chunk of the same direction (TCP keeps order, so must we).

Loss: bytes cannot be dropped from a TCP stream without breaking it (and Zenoh over TCP/TLS
never sees loss anyway: the kernel retransmits). A "drop" is therefore emulated as what TCP
does about it: that chunk (and, to keep order, everything behind it) waits one extra
retransmission timeout (`rto_ms`, 200 ms like Linux's minimum RTO).

Bandwidth: chunks leave no faster than `bandwidth_mbit` (a serialisation delay per byte).
Cuts: during a cut nothing is forwarded; data waits and flows again when the cut ends (as TCP
would retransmit it), so a cut shorter than Zenoh's lease (10 s) pauses the session without
closing it. Cuts come from `--cut AT:DURATION` (seconds after start) or SIGUSR1
(`--signal-cut` seconds). The delay actually applied (release time minus arrival time) is
measured per direction and reported as JSON (`--report FILE`, and in the log on exit).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import random
import signal
import statistics
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

log = logging.getLogger("tether.link")

CHUNK = 16384  # bytes per read: small enough that bandwidth pacing is smooth


@dataclass(frozen=True)
class LinkProfile:
    delay_ms: float = 0.0
    jitter_ms: float = 0.0   # uniform in [-jitter, +jitter], clipped so delay >= 0
    drop: float = 0.0        # probability that a chunk is "lost" (costs one RTO, see above)
    rto_ms: float = 200.0
    bandwidth_mbit: float | None = None

    def __post_init__(self) -> None:
        if self.delay_ms < 0 or self.jitter_ms < 0 or self.rto_ms < 0:
            raise ValueError("delay, jitter and rto must be >= 0")
        if not 0.0 <= self.drop < 1.0:
            raise ValueError("drop is a probability in [0, 1)")
        if self.bandwidth_mbit is not None and self.bandwidth_mbit <= 0:
            raise ValueError("bandwidth_mbit must be > 0")


PROFILES: dict[str, LinkProfile] = {
    "none": LinkProfile(),
    "wifi-good": LinkProfile(delay_ms=5.0, jitter_ms=2.0),
    "wifi-busy": LinkProfile(delay_ms=30.0, jitter_ms=15.0, drop=0.01, bandwidth_mbit=50.0),
}


def profile(name: str) -> LinkProfile:
    try:
        return PROFILES[name]
    except KeyError:
        import difflib

        near = difflib.get_close_matches(name, PROFILES, n=1)
        hint = f"; did you mean {near[0]!r}?" if near else ""
        raise ValueError(f"no link profile {name!r} (have {', '.join(PROFILES)}){hint}") from None


@dataclass
class DirectionStats:
    chunks: int = 0
    bytes: int = 0
    drops: int = 0
    delays_ms: list[float] = field(default_factory=list)  # applied: written - arrived

    def summary(self) -> dict:
        d = sorted(self.delays_ms)
        if not d:
            return {"chunks": 0, "bytes": 0, "drops": 0}
        q = (lambda f: d[min(len(d) - 1, int(f * len(d)))])
        return {"chunks": self.chunks, "bytes": self.bytes, "drops": self.drops,
                "delay_ms_mean": round(statistics.fmean(d), 3), "delay_ms_p50": round(q(0.5), 3),
                "delay_ms_p95": round(q(0.95), 3), "delay_ms_min": round(d[0], 3),
                "delay_ms_max": round(d[-1], 3)}


class LinkEmulator:
    """Construct (validates only), `await start()` binds, `await stop()` closes everything."""

    def __init__(self, listen: tuple[str, int], forward: tuple[str, int], prof: LinkProfile,
                 *, cuts: tuple[tuple[float, float], ...] = (), seed: int | None = None) -> None:
        self.listen, self.forward, self.profile = listen, forward, prof
        self._rng = random.Random(seed)
        self._t0 = time.monotonic()
        self._cuts: list[tuple[float, float]] = [(self._t0 + a, self._t0 + a + d) for a, d in cuts]
        self.stats = {"up": DirectionStats(), "down": DirectionStats()}  # up: client -> forward
        self.connections = 0
        self.cuts_applied: list[float] = []
        self._server: asyncio.base_events.Server | None = None
        self._port = listen[1]
        self._tasks: set[asyncio.Task] = set()

    @property
    def port(self) -> int:
        return self._port

    def cut(self, duration_s: float) -> None:
        """Stop forwarding from now for `duration_s` (data waits, nothing is lost)."""
        now = time.monotonic()
        self._cuts.append((now, now + duration_s))
        self.cuts_applied.append(duration_s)
        log.warning("link cut for %.1f s", duration_s)

    def _after_cuts(self, t: float) -> float:
        """Earliest time >= t outside every cut window."""
        moved = True
        while moved:
            moved = False
            for a, b in self._cuts:
                if a <= t < b:
                    t, moved = b, True
        return t

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._accept, *self.listen)
        self._port = self._server.sockets[0].getsockname()[1]
        log.info("link %s:%d -> %s:%d profile %s", self.listen[0], self.port, *self.forward,
                 self.profile)

    async def _accept(self, creader: asyncio.StreamReader, cwriter: asyncio.StreamWriter) -> None:
        try:
            freader, fwriter = await asyncio.open_connection(*self.forward)
        except OSError as e:
            log.warning("forward to %s:%d failed: %s", *self.forward, e)
            cwriter.close()
            return
        self.connections += 1
        pipes = [self._direction(creader, fwriter, self.stats["up"]),
                 self._direction(freader, cwriter, self.stats["down"])]
        task = asyncio.current_task()
        if task is not None:
            self._tasks.add(task)
        try:
            await asyncio.gather(*pipes)
        except asyncio.CancelledError:
            pass  # stop(): the connection ends with the emulator
        finally:
            for w in (cwriter, fwriter):
                w.close()
            if task is not None:
                self._tasks.discard(task)

    async def _direction(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                         st: DirectionStats) -> None:
        queue: asyncio.Queue[tuple[float, float, bytes] | None] = asyncio.Queue()

        async def pump_in() -> None:
            last_release = 0.0
            wire_free = 0.0
            p = self.profile
            try:
                while data := await reader.read(CHUNK):
                    now = time.monotonic()
                    d = p.delay_ms + (self._rng.uniform(-p.jitter_ms, p.jitter_ms)
                                      if p.jitter_ms else 0.0)
                    release = now + max(0.0, d) / 1e3
                    if p.drop and self._rng.random() < p.drop:
                        st.drops += 1
                        release += p.rto_ms / 1e3
                    if p.bandwidth_mbit:
                        # the chunk occupies the wire for len*8/bandwidth after the previous one
                        wire_free = max(wire_free, now) + len(data) * 8 / (p.bandwidth_mbit * 1e6)
                        release = max(release, wire_free)
                    release = max(release, last_release)  # per-connection order
                    last_release = release
                    queue.put_nowait((now, release, data))
            except (ConnectionError, OSError):
                pass  # the peer went away: stop this direction, the other end is closed below
            queue.put_nowait(None)

        async def pump_out() -> None:
            try:
                while (item := await queue.get()) is not None:
                    arrived, release, data = item
                    while True:  # a cut may start while we wait: re-check after each sleep
                        at = self._after_cuts(release)
                        wait = at - time.monotonic()
                        if wait <= 0:
                            break
                        await asyncio.sleep(wait)
                        release = at
                    writer.write(data)
                    await writer.drain()
                    st.chunks += 1
                    st.bytes += len(data)
                    st.delays_ms.append((time.monotonic() - arrived) * 1e3)
                if writer.can_write_eof():
                    writer.write_eof()
            except (ConnectionError, OSError):
                pass  # the receiving side closed; nothing left to deliver to

        await asyncio.gather(pump_in(), pump_out())

    def report(self) -> dict:
        return {"listen": f"{self.listen[0]}:{self.port}",
                "forward": f"{self.forward[0]}:{self.forward[1]}",
                "profile": asdict(self.profile), "connections": self.connections,
                "cuts": [{"at_s": round(a - self._t0, 3), "duration_s": round(b - a, 3)}
                         for a, b in self._cuts],
                "up": self.stats["up"].summary(), "down": self.stats["down"].summary()}

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
        for t in list(self._tasks):
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)


def _addr(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"{text!r} is not HOST:PORT")
    return host, int(port)


def _cut(text: str) -> tuple[float, float]:
    at, _, dur = text.partition(":")
    try:
        return float(at), float(dur)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not AT:DURATION (seconds)") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--listen", type=_addr, required=True, help="HOST:PORT to accept on")
    p.add_argument("--forward", type=_addr, required=True, help="HOST:PORT to relay to")
    p.add_argument("--profile", default="wifi-good", help=f"one of {', '.join(PROFILES)}")
    p.add_argument("--delay-ms", type=float, help="override the profile's delay")
    p.add_argument("--jitter-ms", type=float, help="override the profile's jitter")
    p.add_argument("--drop", type=float, help="override the profile's drop probability")
    p.add_argument("--bandwidth-mbit", type=float, help="override the profile's bandwidth")
    p.add_argument("--cut", type=_cut, action="append", default=[], metavar="AT:DURATION",
                   help="stop forwarding DURATION s at AT s after start, repeatable")
    p.add_argument("--signal-cut", type=float, default=2.0, metavar="S",
                   help="SIGUSR1 cuts the link for S seconds (default 2)")
    p.add_argument("--seed", type=int, default=None, help="seed of jitter and drops")
    p.add_argument("--report", type=Path, default=None,
                   help="write the measured delays as JSON here (on exit and on SIGUSR2)")


def build(args: argparse.Namespace) -> LinkEmulator:
    prof = profile(args.profile)
    over = {k: v for k, v in (("delay_ms", args.delay_ms), ("jitter_ms", args.jitter_ms),
                              ("drop", args.drop), ("bandwidth_mbit", args.bandwidth_mbit))
            if v is not None}
    return LinkEmulator(args.listen, args.forward, replace(prof, **over),
                        cuts=tuple(args.cut), seed=args.seed)


async def serve(emu: LinkEmulator, args: argparse.Namespace) -> dict:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGTERM, stop.set)
    loop.add_signal_handler(signal.SIGINT, stop.set)
    loop.add_signal_handler(signal.SIGUSR1, emu.cut, args.signal_cut)

    def dump() -> None:
        if args.report:
            tmp = args.report.with_suffix(".tmp")
            tmp.write_text(json.dumps(emu.report(), indent=2))
            os.replace(tmp, args.report)

    loop.add_signal_handler(signal.SIGUSR2, dump)
    await emu.start()
    print(f"link ready on {emu.listen[0]}:{emu.port}", flush=True)
    await stop.wait()
    await emu.stop()
    dump()
    rep = emu.report()
    log.info("measured: %s", json.dumps(rep))
    return rep


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tether_orchestration.linkemu",
                                description=__doc__.splitlines()[0])
    add_arguments(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=os.environ.get("TETHER_LOG", "info").upper(),
                        format="%(asctime)s %(levelname).1s %(name)s: %(message)s")
    try:
        emu = build(args)
    except ValueError as e:
        p.error(str(e))
    asyncio.run(serve(emu, args))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
