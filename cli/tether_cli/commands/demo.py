"""The main demo: the whole system on this machine, split like a robot host and a GPU server.

Runs orchestration/deployments/demo.yaml through the launcher: the MuJoCo ALOHA gateway, the
Rust smoother with asynchronous Real-Time Chunking, the recorder, and (behind a simulated WiFi
link) the VLM encoder and the action expert with the tiny policy. Drives a few seeded
episodes, then prints a summary and, as the last line, one JSON object. The recording (MCAP)
and a Rerun file (.rrd) are written under --out.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from tether_cli.paths import ROOT

log = logging.getLogger("tether.demo")

SHIPPED_CHECKPOINT = ROOT / "checkpoints" / "tiny"
# the shipped ALOHA-only policy (checkpoints/aloha/README.md): the default robot's
SHIPPED_ALOHA_CHECKPOINT = ROOT / "checkpoints" / "aloha"
# the shipped UR5e-only policy (checkpoints/ur5e/README.md)
SHIPPED_UR5E_CHECKPOINT = ROOT / "checkpoints" / "ur5e"
# ALOHA's transfer is two grasps and a hand-off: its successes take 19-25 s, UR5e's pick 10-15 s
DEFAULT_SECONDS = {"aloha": 35.0, "ur5e": 20.0}


def add_arguments(p) -> None:
    p.add_argument("--episodes", type=int, default=3, help="episodes to run (default 3)")
    p.add_argument("--seconds", type=float, default=None,
                   help="time limit of one episode in s (default 35 for aloha, 20 for ur5e)")
    p.add_argument("--embodiment", choices=["aloha", "ur5e"], default=None,
                   help="sim robot (default: aloha with the shipped checkpoints; with "
                        "--checkpoint, ur5e if it was trained for it, else its other platform; "
                        "aloha for an untrained policy)")
    p.add_argument("--seed", type=int, default=1000,
                   help="scene seed of the first episode, then +1 (default 1000: scenes the "
                        "demonstrations, seeds 0..999, never showed)")
    p.add_argument("--link", default="wifi-good",
                   help="simulated WiFi profile: none, wifi-good, wifi-busy (default wifi-good)")
    p.add_argument("--method", default="rtc_identity",
                   choices=["sync", "naive", "hard", "rtc_vjp", "rtc_identity"])
    p.add_argument("--checkpoint", type=Path, default=None,
                   help=f"policy checkpoint (default: {SHIPPED_ALOHA_CHECKPOINT.relative_to(ROOT)}"
                        f" for aloha, {SHIPPED_UR5E_CHECKPOINT.relative_to(ROOT)} for ur5e, "
                        f"else the two-robot {SHIPPED_CHECKPOINT.relative_to(ROOT)}; if none "
                        "is present, a freshly initialized untrained one)")
    p.add_argument("--out", type=Path, default=None,
                   help="output directory (default runs/demo/<time>)")
    p.add_argument("--no-view", action="store_true", help="skip writing the Rerun .rrd file")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _checkpoint(args, out: Path) -> tuple[Path, bool]:
    if args.checkpoint:
        return args.checkpoint.resolve(), (args.checkpoint / "stats.json").exists()
    # each one-robot policy does its task far better than the two-robot one does either
    # (UR5e 1/22, ALOHA 0/6; checkpoints/*/README.md); ALOHA is the default robot, and the
    # two-robot policy is the fallback
    own = SHIPPED_UR5E_CHECKPOINT if args.embodiment == "ur5e" else SHIPPED_ALOHA_CHECKPOINT
    shipped = [own, SHIPPED_CHECKPOINT]
    for ck in shipped:
        if (ck / "config.json").exists():
            return ck, True
    ck = out / "checkpoint-untrained"
    subprocess.run([sys.executable, "-m", "tether_expert.checkpoint", "--init", "tiny", "--out",
                    str(ck), "--seed", "0"], check=True, cwd=ROOT, capture_output=True)
    return ck, False


def _embodiment(args, ck: Path) -> str:
    """--embodiment, else a platform the checkpoint was trained on (config.json `embodiments`;
    UR5e first: the two-robot checkpoint succeeds at its pick_cube and not at ALOHA's
    transfer, docs/training-results.md), else ALOHA."""
    if args.embodiment:
        return args.embodiment
    try:
        trained = json.loads((ck / "config.json").read_text()).get("embodiments") or []
    except (OSError, ValueError):
        trained = []
    names = {"robot_aloha": "aloha", "robot_ur5e": "ur5e"}
    return next((names[p] for p in ("robot_ur5e", "robot_aloha") if p in trained), "aloha")


def _resolve(args, out: Path) -> tuple[Path, bool]:
    """The checkpoint (and whether it is trained); fills in args.embodiment and args.seconds
    where they were left to their defaults."""
    ck, trained = _checkpoint(args, out)
    args.embodiment = _embodiment(args, ck)
    if args.seconds is None:
        args.seconds = DEFAULT_SECONDS[args.embodiment]
    return ck, trained


def _pct(xs: list[float], q: float) -> float | None:
    if not xs:
        return None
    xs = sorted(xs)
    return round(xs[min(len(xs) - 1, int(round(q / 100 * (len(xs) - 1))))], 2)


class _Watch:
    """Robot-side observer: smoother status, request copies and accepted chunks."""

    def __init__(self, bus, robot: str) -> None:
        from tether_schemas import ActionChunk, InferenceRequest, SmootherStatus

        self.lock = threading.Lock()
        self.status = None
        self.sent: dict[int, int] = {}        # request step -> stamp (robot clock)
        self.latency_ms: list[float] = []
        self.chunks = 0
        bus.subscribe("status", SmootherStatus, self._on_status, robot=robot)
        bus.subscribe("request", InferenceRequest, self._on_request, robot=robot)
        bus.subscribe("chunk", ActionChunk, self._on_chunk, robot=robot)

    def _on_status(self, m) -> None:
        with self.lock:
            self.status = m

    def _on_request(self, m) -> None:
        with self.lock:
            self.sent[m.step] = m.header.stamp_ns

    def _on_chunk(self, m) -> None:
        with self.lock:
            self.chunks += 1
            t0 = self.sent.pop(m.step, None)
            if t0 is not None:
                self.latency_ms.append((m.header.stamp_ns - t0) / 1e6)


def run(args) -> int:
    from tether_bus import Bus, QueryTimeout, TransportConfig, open_session
    from tether_bus.process import stop_on_signals
    from tether_orchestration import load
    from tether_orchestration.background import BackgroundLaunch
    from tether_schemas import EpisodeStatus, ResetRequest, SmootherState

    out = (args.out or ROOT / "runs" / "demo" / time.strftime("%Y%m%d-%H%M%S")).resolve()
    out.mkdir(parents=True, exist_ok=True)
    ck, trained = _resolve(args, out)
    ports = {k: str(_free_port()) for k in ("ROBOT", "LINK", "GPU")}
    env = {f"TETHER_DEMO_{k}_PORT": v for k, v in ports.items()}
    env.update(TETHER_DEMO_OUT=str(out), TETHER_CHECKPOINT=str(ck), TETHER_DEMO_LINK=args.link,
               TETHER_DEMO_METHOD=args.method, TETHER_DEMO_EMBODIMENT=args.embodiment)
    os.environ.update(env)
    dep = load(ROOT / "orchestration" / "deployments" / "demo.yaml")
    log_path = out / "launcher.log"
    launch = BackgroundLaunch(dep, "local", out / "launcher", out=open(log_path, "w", buffering=1))
    print(f"tether demo: {args.embodiment} sim + {args.method} smoother | link {args.link} | "
          f"tiny policy ({'trained' if trained else 'UNTRAINED: random motions'}: {ck})")
    print(f"  logs: {log_path}")
    result: dict = {}
    prev = signal.getsignal(signal.SIGINT)
    stop_on_signals(log, launch.sup.stopping)
    bus = None
    episodes: list[dict] = []
    sup = launch.sup
    try:
        launch.start(timeout_s=300, on_ready=lambda n: print(f"  ready: {n}", flush=True))
        print("  all services ready", flush=True)
        bus = Bus(open_session(TransportConfig(mode="client",
                                               connect=(f"tcp/127.0.0.1:{ports['ROBOT']}",),
                                               extra={"scouting/gossip/enabled": False})),
                  name="demo")
        watch = _Watch(bus, "demo0")
        for ep in range(args.episodes):
            if sup.stopping.is_set():
                break
            seed = args.seed + ep
            st = bus.query("episode_reset", ResetRequest(seed=seed), EpisodeStatus, timeout_s=10,
                           robot="demo0")
            t0, success = time.monotonic(), False
            while time.monotonic() - t0 < args.seconds and not sup.stopping.is_set():
                time.sleep(0.5)
                try:
                    now = bus.query("episode_status", ResetRequest(), EpisodeStatus,
                                    timeout_s=2, robot="demo0")
                except QueryTimeout:
                    continue
                if now.success:
                    success = True
                    break
            dt = time.monotonic() - t0
            with watch.lock:
                s = watch.status
                state = SmootherState.Name(s.state) if s else "none"
            episodes.append({"seed": seed, "task": st.task, "instruction": st.instruction,
                             "success": success, "seconds": round(dt, 1)})
            print(f"  episode {ep + 1}/{args.episodes} ({st.task}, seed {seed}): "
                  f"{'SUCCESS' if success else 'no success'} after {dt:.1f} s; "
                  f"smoother {state}, {watch.chunks} chunks so far", flush=True)
    except Exception as e:  # report and still stop everything in order
        print(f"tether demo: {e}", file=sys.stderr)
        result["error"] = str(e)
    finally:
        launch.stop()
        signal.signal(signal.SIGINT, prev)
        if bus is not None:
            bus.close()
            bus.session.close()
    mcap = out / "demo.mcap"
    rrd = out / "demo.rrd"
    if mcap.exists() and not args.no_view:
        subprocess.run([sys.executable, "-m", "tether_cli", "view", str(mcap), "--save",
                        str(rrd)], cwd=ROOT, capture_output=True, timeout=300)
    status = watch.status if "watch" in locals() else None
    lat = watch.latency_ms if "watch" in locals() else []
    n_ok = sum(e["success"] for e in episodes)
    summary = {
        "episodes": len(episodes),
        "success_rate": round(n_ok / len(episodes), 3) if episodes else None,
        "trained_policy": trained,
        "chunks": watch.chunks if "watch" in locals() else 0,
        "e2e_latency_ms_p50": _pct(lat, 50), "e2e_latency_ms_p99": _pct(lat, 99),
        "delay_estimate_steps": round(status.delay_estimate_steps, 2) if status else None,
        "limit_violations": status.limit_violations if status else None,
        "stale_chunks": status.stale_chunks if status else None,
        "chunks_rejected": status.chunks_rejected if status else None,
        # episode resets the smoother followed (one per episode after the first)
        "reanchors": status.reanchors if status else None,
        "method": args.method, "link": args.link,
        "recording": str(mcap) if mcap.exists() else None,
        "visualization": str(rrd) if rrd.exists() else None,
        "logs": str(log_path),
    }
    print(f"\n{'episode':<8}{'task':<16}{'result':<12}{'seconds':>8}")
    for e in episodes:
        print(f"{e['seed']:<8}{e['task']:<16}{'success' if e['success'] else '-':<12}"
              f"{e['seconds']:>8}")
    print(f"chunks {summary['chunks']}, robot-side request->chunk latency p50 "
          f"{summary['e2e_latency_ms_p50']} ms / p99 {summary['e2e_latency_ms_p99']} ms, "
          f"limit violations {summary['limit_violations']}, stale chunks "
          f"{summary['stale_chunks']}")
    if not trained:
        print("note: no trained checkpoint yet, so success is not expected; the system is "
              "real, the policy is untrained")
    if summary["recording"]:
        print(f"recording: {summary['recording']}  (tether view {summary['recording']})")
    print(json.dumps(summary))
    ok = ("error" not in result and len(episodes) == args.episodes
          and summary["chunks"] > 0 and summary["limit_violations"] == 0)
    return 0 if ok else 1
