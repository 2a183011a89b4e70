"""RTC benchmark across a real network hop: the MuJoCo ALOHA gateway, tether-smoother
(`--source policy`), the tiny VLM encoder and action expert as separate processes over
loopback Zenoh, with the user-space link emulator between the smoother and the expert.
Sweeps injected round-trip delay x method, restarting only the smoother and the link per
configuration. Prints a table and, as the last line, one JSON object (results + goals).

    ./tether bench rtc [--quick] [--delays 0,100,200,300] [--methods sync,naive,...]
                       [--seconds 18] [--out runs/bench-rtc]

The injected delay is the round trip: the link delays each direction by half of it (plus
uniform jitter of +-10 % of that half). The metrics come from what the smoother publishes
(`tether/<robot>/status`, `.../chunk`, `.../command`), never from the configured values.
`tests/test_rtc_e2e.py` uses the same rig.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
TARGET = Path(os.environ.get("CARGO_TARGET_DIR", Path.home() / ".cache/tether/cargo-target"))
SMOOTHER = TARGET / "release" / "tether-smoother"
ROBOT = "rtc0"
H = 32                    # chunk length of the tiny preset
METHODS = ("sync", "naive", "hard", "rtc_vjp", "rtc_identity")
CONTROL_RATE_HZ = 500.0
# Every session of the rig: no multicast, and no gossip either, so that the smoother and
# the expert cannot learn each other's direct locators and bypass the link emulator.
ZENOH_CONFIG = "{ scouting: { multicast: { enabled: false }, gossip: { enabled: false } } }\n"

log = logging.getLogger("tether.bench.rtc")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


class Proc:
    """A child process in its own process group, output in a log file; `stop` never orphans."""

    def __init__(self, name: str, argv: list[str], log_dir: Path, env: dict | None = None):
        self.name, self.log = name, log_dir / f"{name}.log"
        full = {**os.environ, "PYTHONUNBUFFERED": "1", "HF_HUB_OFFLINE": "1",
                "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), **(env or {})}
        self._out = open(self.log, "ab")
        self.p = subprocess.Popen(argv, stdout=self._out, stderr=subprocess.STDOUT, env=full,
                                  cwd=ROOT, start_new_session=True)

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_log(self, needle: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if needle in self.text():
                return
            if self.p.poll() is not None:
                break
            time.sleep(0.1)
        raise RuntimeError(f"{self.name} not ready ({needle!r}) within {timeout_s} s "
                           f"(exit {self.p.poll()}):\n{self.text()[-3000:]}")

    def alive(self) -> bool:
        return self.p.poll() is None

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM to the group, then SIGKILL; the exit code (None when it had to be killed)."""
        if self.p.poll() is None:
            try:
                os.killpg(self.p.pid, signal.SIGTERM)
                self.p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(self.p.pid, signal.SIGKILL)
                self.p.wait(5)
                self._out.close()
                return None
            except ProcessLookupError:
                pass
        self._out.close()
        return self.p.returncode


# ----------------------------------------------------------------------------- recording


@dataclass
class ChunkRec:
    step: int                 # k as re-published (sync: the request step, before rebasing)
    waypoints: np.ndarray     # [H, n_joints] native units
    sample_ms: float
    rtc_method: int
    recv_s: float


@dataclass
class Trace:
    """Everything one configuration published, in arrival order per key."""
    commands: list = field(default_factory=list)   # (tick, position, recv_s, sent_s)
    statuses: list = field(default_factory=list)   # SmootherStatus
    status_recv_s: list = field(default_factory=list)
    chunks: list[ChunkRec] = field(default_factory=list)
    link: dict = field(default_factory=dict)       # the emulator's own report


class Recorder:
    def __init__(self, bus, robot: str) -> None:
        from tether_schemas import ActionChunk, JointCommand, SmootherStatus

        self.lock = threading.Lock()
        self.trace = Trace()
        self.recording = False
        self._subs = [bus.subscribe("command", JointCommand, self._cmd, robot=robot),
                      bus.subscribe("status", SmootherStatus, self._status, robot=robot),
                      bus.subscribe("chunk", ActionChunk, self._chunk, robot=robot)]

    def _cmd(self, m) -> None:
        if self.recording:
            q = np.array(m.position)
            with self.lock:
                # sent_s: the smoother's publish stamp (wall clock), to tell its own gaps
                # from a late callback here.
                self.trace.commands.append((m.tick, q, time.monotonic(),
                                            m.header.stamp_ns / 1e9))

    def _status(self, m) -> None:
        with self.lock:
            self.trace.statuses.append(m)
            self.trace.status_recv_s.append(time.monotonic())

    def _chunk(self, m) -> None:
        from tether_schemas.tensors import from_tensor

        rec = ChunkRec(int(m.step), from_tensor(m.waypoints).astype(np.float64),
                       float(m.timings.sample_ms), int(m.rtc_method), time.monotonic())
        with self.lock:
            self.trace.chunks.append(rec)

    def last_status(self):
        with self.lock:
            return self.trace.statuses[-1] if self.trace.statuses else None

    def snapshot(self) -> Trace:
        with self.lock:
            t = self.trace
            return Trace(list(t.commands), list(t.statuses), list(t.status_recv_s),
                         list(t.chunks), dict(t.link))


# ----------------------------------------------------------------------------- the rig


def make_checkpoint(out: Path) -> Path:
    subprocess.run([sys.executable, "-m", "tether_expert.checkpoint", "--init", "tiny", "--out",
                    str(out), "--seed", "0"], check=True, cwd=ROOT, capture_output=True,
                   env={**os.environ, "HF_HUB_OFFLINE": "1"})
    return out


class Rig:
    """One gateway + VLM encoder + action expert for the whole run; `run_config` starts a
    link emulator and a smoother per configuration and records what the smoother publishes."""

    def __init__(self, log_dir: Path, camera_rate_hz: float = 10.0) -> None:
        self.log_dir, self.camera_rate_hz = log_dir, camera_rate_hz
        self.procs: list[Proc] = []
        self.config = log_dir / "zenoh.json5"
        self.config.write_text(ZENOH_CONFIG)
        self.gw_port, self.vlm_port, self.ex_port = free_port(), free_port(), free_port()
        self.bus = self.session = None
        self.desc = None

    def py(self, name: str, *args: str) -> Proc:
        p = Proc(name, [sys.executable, "-m", *args, "--config", str(self.config)], self.log_dir,
                 env={"TETHER_LOG": os.environ.get("TETHER_LOG", "debug")})
        self.procs.append(p)
        return p

    def start(self, checkpoint: Path) -> None:
        ck = str(checkpoint)
        sim = ["tether_sim", "--robot-id", ROBOT, "--embodiment", "aloha",
               "--listen", endpoint(self.gw_port)]
        gw = self.py("gateway", *sim, "--camera-rate", str(self.camera_rate_hz))
        # One torch thread each: two shared cores also run physics, rendering and the
        # smoother; more threads only contend.
        vlm = self.py("vlm", "tether_vlm", "--model", "tiny", "--checkpoint", ck,
                      "--threads", "1", "--listen", endpoint(self.vlm_port))
        gw.wait_log("ready", 90)
        vlm.wait_log("ready", 120)
        ex = self.py("expert", "tether_expert", "--model", "tiny", "--checkpoint", ck,
                     "--vlm-model", "tiny", "--threads", "1", "--connect", endpoint(self.vlm_port),
                     "--listen", endpoint(self.ex_port))
        ex.wait_log("ready", 120)
        from tether_bus import Bus, TransportConfig, open_session
        from tether_schemas import EmbodimentDescription

        self.session = open_session(TransportConfig(
            mode="peer", connect=(endpoint(self.gw_port),), config_file=str(self.config)))
        self.bus = Bus(self.session, name="bench-rtc")
        self.desc = self.bus.query("describe", None, EmbodimentDescription, timeout_s=10.0,
                                   robot=ROBOT)

    def close(self) -> None:
        if self.bus is not None:
            self.bus.close()
            self.session.close()
            self.bus = self.session = None
        for p in reversed(self.procs):
            p.stop()
        self.procs.clear()

    def run_config(self, method: str, delay_ms: float, seconds: float, s: int = 10,
                   d_init: int = 5, jitter_frac: float = 0.1, tag: str = "",
                   policy_timeout_ms: int = 3000, until=None) -> Trace:
        """Link (round trip `delay_ms`) + smoother with `method`; record `seconds` after the
        first chunk was executing, or less once `until(trace)` (asked about 10 times a
        second with a snapshot) is true."""
        tag = tag or f"{method}-{int(delay_ms)}"
        one_way = delay_ms / 2.0
        link_port, sm_port = free_port(), free_port()
        report = self.log_dir / f"link-{tag}.json"
        link = Proc(f"link-{tag}", [
            sys.executable, "-m", "tether_orchestration.linkemu", "--listen",
            f"127.0.0.1:{link_port}", "--forward", f"127.0.0.1:{self.ex_port}", "--profile",
            "none", "--delay-ms", str(one_way), "--jitter-ms", str(one_way * jitter_frac),
            "--seed", "1", "--report", str(report)], self.log_dir)
        smoother = rec = session = bus = None
        try:
            link.wait_log("link ready", 30)
            smoother = Proc(f"smoother-{tag}", [
                str(SMOOTHER), "--robot-id", ROBOT, "--source", "policy", "--model", "tiny",
                "--method", method, "--execution-horizon", str(s), "--d-init", str(d_init),
                "--connect", endpoint(self.gw_port), "--connect", endpoint(link_port),
                "--listen", endpoint(sm_port), "--config", str(self.config),
                "--policy-timeout-ms", str(policy_timeout_ms)],
                self.log_dir, env={"RUST_LOG": "info"})
            smoother.wait_log("described", 30)
            from tether_bus import Bus, TransportConfig, open_session
            from tether_schemas import SmootherState

            session = open_session(TransportConfig(
                mode="peer", connect=(endpoint(sm_port),), config_file=str(self.config)))
            bus = Bus(session, name=f"bench-rtc-{tag}")
            rec = Recorder(bus, ROBOT)
            deadline = time.monotonic() + 60
            while True:  # the first chunk (VLM/expert warm-up, routes) is not measured
                st = rec.last_status()
                if st is not None and st.state == SmootherState.SMOOTHER_STATE_RUNNING:
                    break
                if time.monotonic() > deadline or not smoother.alive():
                    raise RuntimeError(f"smoother never ran a chunk:\n{smoother.text()[-3000:]}")
                time.sleep(0.05)
            time.sleep(1.0)  # the first chunk plays out; from here on switches are steady
            with rec.lock:
                rec.trace = Trace()
                rec.recording = True
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                if not smoother.alive():
                    raise RuntimeError(f"smoother exited:\n{smoother.text()[-3000:]}")
                if until is not None and until(rec.snapshot()):
                    break
                time.sleep(0.1)
            rec.recording = False
            trace = rec.snapshot()
        finally:
            if smoother is not None:
                smoother.stop()
            if bus is not None:
                bus.close()
            if session is not None:
                session.close()
            link.stop()
        if report.exists():
            trace.link = json.loads(report.read_text())
        return trace


@contextmanager
def rig(log_dir: Path | None = None, camera_rate_hz: float = 10.0):
    with tempfile.TemporaryDirectory(prefix="tether-rtc-") as tmp:
        d = Path(log_dir or tmp)
        d.mkdir(parents=True, exist_ok=True)
        r = Rig(d, camera_rate_hz=camera_rate_hz)
        try:
            r.start(make_checkpoint(Path(tmp) / "tiny"))
            yield r
        finally:
            r.close()


# ----------------------------------------------------------------------------- analysis


@dataclass
class Switch:
    """One chunk taking over: computed at k, executing from step t (index t - k)."""
    chunk: ChunkRec
    k: int
    t: int                # policy step of the switch = k + measured delay
    delay: int            # t - k as the smoother measured it
    base: int             # absolute step of waypoint 0 as executed (sync: rebased to t)
    length: int           # actions executed at most (sync: s)
    status_t: int         # policy_step of the first status that showed it executing
    prev_status_t: int    # policy_step of the status before (the switch lies in between)
    exact: bool           # delay read from a status with exactly one new arrival
    estimate: int = -1    # the smoother's d estimate just after the request (status)

    def action(self, step: int) -> np.ndarray:
        """The action this chunk plans for absolute `step` (held at its last one after)."""
        i = min(max(step - self.base, 0), self.length - 1)
        return self.chunk.waypoints[i]


def switches(trace: Trace, sync: bool, s: int) -> list[Switch]:
    """Match re-published chunks to the statuses that show them executing. A status carries
    chunk_step (sync: the rebased step t) and the last measured delay t - k."""
    statuses = trace.statuses
    steps = np.array([st.policy_step for st in statuses])

    def estimate_after(k: int) -> int:
        # first status after the request at step k: its estimate is what the request carried
        # (the next arrival is >= 3 steps later, statuses come every 3 steps)
        i = int(np.searchsorted(steps, k, side="right"))
        return int(statuses[i].delay_estimate_steps) if i < len(statuses) else -1

    by_step: dict[int, ChunkRec] = {}
    for c in trace.chunks:
        by_step.setdefault(c.step, c)
    out: list[Switch] = []
    prev = None
    for st in trace.statuses:
        if prev is not None and st.chunk_step != prev.chunk_step and st.chunk_step != 0:
            delay = int(st.last_delay_steps)
            exact = st.chunks_received - prev.chunks_received == 1
            # sync: the executing chunk was rebased to t = k + delay, and executes s actions
            k = int(st.chunk_step) - delay if sync else int(st.chunk_step)
            c = by_step.get(k)
            if c is not None:
                t = int(st.chunk_step) if sync else k + delay
                base = t if sync else k
                length = s if sync else c.waypoints.shape[0]
                out.append(Switch(c, k, t, delay, base, length, int(st.policy_step),
                                  int(prev.policy_step), exact, estimate_after(k)))
        prev = st
    return out


def boundary_jumps(sw: list[Switch]) -> np.ndarray:
    """At each switch: |old chunk's action for step t - new chunk's action for t|, max over
    joints (what the executed reference jumps by at the switch)."""
    return np.array([np.abs(a.action(b.t) - b.action(b.t)).max()
                     for a, b in zip(sw[:-1], sw[1:])])


def executed_steps(sw: list[Switch]) -> int:
    """Chunk actions actually executed between the first and the last switch."""
    return sum(max(0, min(b.t, a.base + a.length) - a.t) for a, b in zip(sw[:-1], sw[1:]))


def policy_rate_wall(trace: Trace) -> float:
    """Policy steps per wall second as the smoother's clock ran (status stamps, one host)."""
    st = trace.statuses
    if len(st) < 2:
        return float("nan")
    dt = (st[-1].header.stamp_ns - st[0].header.stamp_ns) * 1e-9
    return (st[-1].policy_step - st[0].policy_step) / dt if dt > 0 else float("nan")


def command_array(trace: Trace) -> tuple[np.ndarray, np.ndarray]:
    cmds = sorted(trace.commands, key=lambda c: c[0])
    return np.array([c[0] for c in cmds]), np.stack([c[1] for c in cmds])


def jerk_rms(ticks: np.ndarray, q: np.ndarray) -> float:
    """RMS of the third finite difference of consecutive setpoints (unit/s^3, all joints)."""
    dt = 1.0 / CONTROL_RATE_HZ
    ok = (ticks[3:] - ticks[:-3]) == 3
    j = np.diff(q, n=3, axis=0)[ok] / dt ** 3
    return float(np.sqrt(np.mean(j ** 2))) if j.size else float("nan")


def delay_samples(trace: Trace) -> list[int]:
    """One measured delay per answer: last_delay_steps whenever chunks_received grew by one."""
    out = []
    for a, b in zip(trace.statuses[:-1], trace.statuses[1:]):
        if b.chunks_received - a.chunks_received == 1:
            out.append(int(b.last_delay_steps))
    return out


def metrics(trace: Trace, method: str, delay_ms: float, s: int) -> dict:
    sw = switches(trace, method == "sync", s)
    jumps = boundary_jumps(sw)
    # switches whose chunk came later than the delay estimate the request carried: the
    # executed index then lies past the frozen prefix, where guidance is weaker or absent
    late = np.array([method != "sync" and b.delay > b.estimate >= 0 for b in sw[1:]],
                    dtype=bool)
    ticks, q = command_array(trace) if trace.commands else (np.zeros(0), np.zeros((0, 1)))
    rate = policy_rate_wall(trace)
    span = sw[-1].t - sw[0].t if len(sw) > 1 else 0
    last = trace.statuses[-1] if trace.statuses else None
    delays = delay_samples(trace)
    samples = [c.sample_ms for c in trace.chunks if c.sample_ms > 0]
    return {
        "delay_ms": delay_ms, "method": method,
        "switches": len(sw),
        "boundary_jump_p95": float(np.percentile(jumps, 95)) if jumps.size else float("nan"),
        "boundary_jump_p50": float(np.percentile(jumps, 50)) if jumps.size else float("nan"),
        "late_switches": int(late.sum()),
        "boundary_jump_p95_on_time": (float(np.percentile(jumps[~late], 95))
                                      if (~late).any() else float("nan")),
        "jerk_rms": jerk_rms(ticks, q) if len(ticks) > 4 else float("nan"),
        "steps_per_s": executed_steps(sw) / span * rate if span else float("nan"),
        "measured_delay_steps_p50": float(np.median(delays)) if delays else float("nan"),
        "measured_delay_steps_max": int(max(delays)) if delays else -1,
        "delay_samples": delays,
        "stale_chunks": int(last.stale_chunks) if last else -1,
        "limit_violations": int(last.limit_violations) if last else -1,
        "sample_ms_p50": float(np.median(samples)) if samples else float("nan"),
        "link_one_way_ms_p50": trace.link.get("up", {}).get("delay_ms_p50"),
    }


def evaluate_goals(results: list[dict]) -> dict:
    def get(delay, method, key):
        for r in results:
            if r["delay_ms"] == delay and r["method"] == method:
                return r[key]
        return None

    goals = {}
    for rtc in ("rtc_vjp", "rtc_identity"):
        j0, j300 = get(0, rtc, "boundary_jump_p95"), get(300, rtc, "boundary_jump_p95")
        naive = get(300, "naive", "boundary_jump_p95")
        if j0 is not None and j300 is not None:
            goals[f"{rtc}_jump_300_vs_0"] = {"ratio": j300 / j0 if j0 else None, "limit": 1.2,
                                             "met": bool(j0 and j300 / j0 <= 1.2)}
        if naive is not None and j300 is not None:
            goals[f"{rtc}_jump_300_vs_naive"] = {"ratio": j300 / naive if naive else None,
                                                 "limit": 0.3,
                                                 "met": bool(naive and j300 / naive <= 0.3)}
        v, sv = get(200, rtc, "steps_per_s"), get(200, "sync", "steps_per_s")
        if v is not None and sv is not None:
            goals[f"{rtc}_speed_200_vs_sync"] = {"ratio": v / sv if sv else None, "limit": 1.2,
                                                 "met": bool(sv and v / sv >= 1.2)}
    return goals


# ----------------------------------------------------------------------------- output


def table(results: list[dict]) -> str:
    cols = [("delay_ms", "delay ms", "{:.0f}"), ("method", "method", "{}"),
            ("switches", "switches", "{}"), ("boundary_jump_p95", "jump p95 rad", "{:.4f}"),
            ("late_switches", "late", "{}"),
            ("boundary_jump_p95_on_time", "on-time p95", "{:.4f}"),
            ("jerk_rms", "jerk rms", "{:.0f}"), ("steps_per_s", "steps/s", "{:.1f}"),
            ("measured_delay_steps_p50", "d p50", "{:.1f}"), ("stale_chunks", "stale", "{}"),
            ("sample_ms_p50", "sample ms", "{:.1f}"), ("limit_violations", "viol", "{}"),
            ("loadavg_1m", "load", "{:.1f}")]
    rows = [[h for _, h, _ in cols]]
    for r in results:
        rows.append([f.format(r[k]) if r[k] is not None else "-" for k, _, f in cols])
    w = [max(len(row[i]) for row in rows) for i in range(len(cols))]
    return "\n".join("  ".join(c.rjust(w[i]) for i, c in enumerate(row)) for row in rows)


def plots(results: list[dict], out: Path) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    fig, ax = plt.subplots(figsize=(6, 4))
    for m in METHODS:
        rs = sorted((r for r in results if r["method"] == m), key=lambda r: r["delay_ms"])
        if rs:
            line, = ax.plot([r["delay_ms"] for r in rs], [r["boundary_jump_p95"] for r in rs],
                            "o-", label=f"{m} p95")
            ax.plot([r["delay_ms"] for r in rs], [r["boundary_jump_p50"] for r in rs], "x--",
                    color=line.get_color(), alpha=0.6)
    ax.set_xlabel("injected round-trip delay (ms)")
    ax.set_ylabel("boundary jump (rad, max over joints); p50 dashed")
    ax.set_yscale("log")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "boundary_jump.png", dpi=100)
    files.append(str(out / "boundary_jump.png"))
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4))
    delays = sorted({r["delay_ms"] for r in results})
    for dm in delays:
        xs = [x for r in results if r["delay_ms"] == dm for x in r["delay_samples"]]
        if xs:
            ax.hist(xs, bins=np.arange(0, max(xs) + 2) - 0.5, alpha=0.5, label=f"{dm:.0f} ms")
    ax.set_xlabel("measured delay d (policy steps, all methods)")
    ax.set_ylabel("answers")
    ax.legend(title="injected")
    fig.tight_layout()
    fig.savefig(out / "measured_delay.png", dpi=100)
    files.append(str(out / "measured_delay.png"))
    plt.close(fig)
    return files


def main() -> int:
    ap = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: delays 0,200, methods sync,naive,rtc_identity, 6 s each")
    ap.add_argument("--delays", default="0,100,200,300", help="round-trip ms, comma-separated")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--seconds", type=float, default=18.0, help="recorded seconds per config")
    ap.add_argument("--execution-horizon", type=int, default=10)
    ap.add_argument("--d-init", type=int, default=5)
    ap.add_argument("--camera-rate", type=float, default=10.0,
                    help="gateway camera rate in Hz (the expert needs every camera; rendering "
                         "three views on llvmpipe at 30 Hz takes most of a core here)")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "bench-rtc")
    args = ap.parse_args()
    logging.basicConfig(level=os.environ.get("TETHER_LOG", "info").upper(),
                        format="%(asctime)s %(levelname).1s %(name)s: %(message)s")
    if not SMOOTHER.exists():
        print(f"{SMOOTHER} missing: cargo build --release", file=sys.stderr)
        return 2
    if args.quick:
        delays, methods, seconds = [0.0, 200.0], ["sync", "naive", "rtc_identity"], 6.0
    else:
        delays = [float(x) for x in args.delays.split(",") if x]
        methods = [m for m in args.methods.split(",") if m]
        seconds = args.seconds
    bad = [m for m in methods if m not in METHODS]
    if bad:
        print(f"unknown method(s) {bad}; choose from {', '.join(METHODS)}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    configs = [(d, m) for d in delays for m in methods]
    t0 = time.monotonic()
    with rig(args.out / "logs", camera_rate_hz=args.camera_rate) as r:
        log.info("stack up in %.0f s; %d configurations x %.0f s", time.monotonic() - t0,
                 len(configs), seconds)
        for i, (d, m) in enumerate(configs):
            trace = r.run_config(m, d, seconds, s=args.execution_horizon, d_init=args.d_init)
            res = metrics(trace, m, d, args.execution_horizon)
            # the host is shared: inference time (hence d) follows its load, so keep it
            res["loadavg_1m"] = round(os.getloadavg()[0], 2)
            results.append(res)
            log.info("[%d/%d] %4.0f ms %-12s switches %d jump p95 %.4f steps/s %.1f d p50 %.1f "
                     "stale %d (%.0f s elapsed)", i + 1, len(configs), d, m, res["switches"],
                     res["boundary_jump_p95"], res["steps_per_s"],
                     res["measured_delay_steps_p50"], res["stale_chunks"],
                     time.monotonic() - t0)
    print(table(results))
    files = plots(results, args.out)
    out = {"results": results, "goals": evaluate_goals(results),
           "config": {"execution_horizon": args.execution_horizon, "d_init": args.d_init,
                      "seconds": seconds, "camera_rate_hz": args.camera_rate,
                      "delay": "round trip; each direction delay/2 +- 10 %"},
           "plots": files}
    (args.out / "results.json").write_text(json.dumps(out, indent=2))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
