"""Smoother benchmark: tether-smoother at 500 Hz against the MuJoCo UR5e gateway (cameras
rendering) and the scripted sinusoid source, for --seconds; then, on the same host with the
gateway still running, a bare Rust sleep+spin 500 Hz loop (`tether-smoother --bare-loop`) as
the baseline. Period jitter = |actual period - 2 ms|. Prints a table and, as the last line,
one JSON object.

    ./tether bench smoother [--seconds 15]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TARGET = Path(os.environ.get("CARGO_TARGET_DIR", Path.home() / ".cache/tether/cargo-target"))
SMOOTHER = TARGET / "release" / "tether-smoother"
ROBOT = "bench0"


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def start(argv: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen(argv, stdout=open(log, "wb"), stderr=subprocess.STDOUT, cwd=ROOT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"}, start_new_session=True)


def stop(p: subprocess.Popen, timeout: float = 10.0) -> int | None:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout)
    return p.returncode


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--spin-us", type=int, default=300)
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "bench-smoother",
                    help="where result.json and jitter.png go")
    args = ap.parse_args()
    if not SMOOTHER.exists():
        print(f"{SMOOTHER} missing: cargo build --release", file=sys.stderr)
        return 2
    sys.path[:0] = [str(ROOT / p) for p in ("schemas/python", "services/bus")]
    from tether_bus import Bus, TransportConfig, open_session
    from tether_schemas import SmootherState, SmootherStatus

    logs = Path(tempfile.mkdtemp(prefix="bench-smoother-"))
    sim_ep, sm_ep = free_endpoint(), free_endpoint()
    procs: list[subprocess.Popen] = []
    try:
        sim = start([sys.executable, "-m", "tether_sim", "--robot-id", ROBOT, "--embodiment",
                     "ur5e", "--listen", sim_ep], logs / "sim.log")
        procs.append(sim)
        deadline = time.monotonic() + 60
        while b"ready" not in (logs / "sim.log").read_bytes():
            if time.monotonic() > deadline or sim.poll() is not None:
                raise RuntimeError(f"gateway did not start, see {logs / 'sim.log'}")
            time.sleep(0.1)
        smoother = start([str(SMOOTHER), "--robot-id", ROBOT, "--source", "scripted",
                          "--spin-us", str(args.spin_us), "--connect", sim_ep, "--listen", sm_ep],
                         logs / "smoother.log")
        procs.append(smoother)
        session = open_session(TransportConfig(mode="peer", connect=(sim_ep, sm_ep)))
        bus = Bus(session, name="bench")
        last: list[SmootherStatus] = []
        done = threading.Event()
        bus.subscribe("status", SmootherStatus,
                      lambda m: (last.append(m), m.state == SmootherState.SMOOTHER_STATE_STOPPED
                                 and done.set()), robot=ROBOT)
        procs.append(start([sys.executable, "-m", "tether_sim.scripted", "--robot-id", ROBOT,
                            "--pattern", "sinusoid", "--connect", sim_ep, "--connect", sm_ep],
                           logs / "scripted.log"))
        time.sleep(args.seconds)
        running = [s for s in last if s.state == SmootherState.SMOOTHER_STATE_RUNNING]
        rc = stop(smoother)
        done.wait(3.0)
        if not last:
            raise RuntimeError(f"no status from the smoother, see {logs}")
        final = last[-1]
        bare = subprocess.run([str(SMOOTHER), "--bare-loop", str(args.seconds), "--spin-us",
                               str(args.spin_us)], capture_output=True, text=True, timeout=args.seconds + 30)
        base = json.loads(bare.stdout.strip().splitlines()[-1])
        bus.close()
        session.close()
    finally:
        for p in reversed(procs):
            stop(p)
    lp = final.loop
    result = {
        "rate_hz": round(lp.rate_hz, 2),
        "period_jitter_p50_us": lp.period_jitter_p50_us,
        "period_jitter_p99_us": lp.period_jitter_p99_us,
        "ruckig_update_p99_us": lp.ruckig_update_p99_us,
        "overruns": lp.overruns,
        "ticks": lp.ticks,
        "limit_violations": final.limit_violations,
        "chunks_received": final.chunks_received,
        "chunks_rejected": final.chunks_rejected,
        "running_statuses": len(running),
        "smoother_exit_code": rc,
        "final_state": SmootherState.Name(final.state),
        "bare_loop_rate_hz": round(base["rate_hz"], 2),
        "bare_loop_jitter_p50_us": base["period_jitter_p50_us"],
        "bare_loop_jitter_p99_us": base["period_jitter_p99_us"],
        "bare_loop_overruns": base["overruns"],
        "seconds": args.seconds,
        "cpus": os.cpu_count(),
        "logs": str(logs),
    }
    print(f"{'':28}{'smoother':>12}{'bare loop':>12}")
    print(f"{'rate (Hz)':28}{result['rate_hz']:>12.1f}{result['bare_loop_rate_hz']:>12.1f}")
    print(f"{'period jitter p50 (us)':28}{lp.period_jitter_p50_us:>12.1f}{base['period_jitter_p50_us']:>12.1f}")
    print(f"{'period jitter p99 (us)':28}{lp.period_jitter_p99_us:>12.1f}{base['period_jitter_p99_us']:>12.1f}")
    print(f"{'overruns (> 1 period late)':28}{lp.overruns:>12d}{base['overruns']:>12d}")
    print(f"{'ruckig update p99 (us)':28}{lp.ruckig_update_p99_us:>12.1f}{'-':>12}")
    print(f"{'limit violations':28}{final.limit_violations:>12d}{'-':>12}")
    print(f"{'chunks received / rejected':28}{final.chunks_received:>8d} / {final.chunks_rejected}")
    args.out.mkdir(parents=True, exist_ok=True)
    result["plot"] = str(args.out / "jitter.png")
    plot(result, args.out / "jitter.png")
    (args.out / "result.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result))
    return 0


def plot(result: dict, path: Path) -> None:
    """Period jitter p50/p99 of the smoother next to the bare loop measured in the same run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, a = plt.subplots(figsize=(5.5, 3.6))
    for i, q in enumerate(("p50", "p99")):
        vals = [result[f"period_jitter_{q}_us"], result[f"bare_loop_jitter_{q}_us"]]
        a.bar([x + 0.38 * i for x in range(2)], vals, width=0.36, label=q)
    a.set_xticks([0.19, 1.19], ["smoother", "bare loop"])
    a.set_ylabel("period jitter (us, log)")
    a.set_yscale("log")
    a.legend()
    a.set_title(f"{result['rate_hz']:.0f} Hz, ruckig p99 {result['ruckig_update_p99_us']:.0f} us, "
                f"{result['limit_violations']} limit violations", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
