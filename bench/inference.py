"""./tether bench inference [--preset tiny] [-n 50]: one chunk request end to end.

A MuJoCo gateway (ALOHA: 3 camera views, bimanual) provides real observations; the VLM encoder
and the action expert run as separate processes over loopback Zenoh. Each request is the
robot's latest state + 3 JPEG frames; the reply's per-stage timings come from the server.
Prints a table and, as the last line, JSON with encode/sample/codec/e2e milliseconds.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from _stack import policy_stack


def pct(xs, q) -> float:
    return float(np.percentile(np.asarray(xs), q)) if xs else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    ap.add_argument("--preset", default="tiny", choices=["tiny"],
                    help="policy preset (only tiny runs on this CPU)")
    ap.add_argument("-n", type=int, default=50, help="timed requests (default 50)")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--embodiment", default="aloha", choices=["aloha", "ur5e"])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent.parent / "runs"
                    / "bench-inference", help="where result.json and the breakdown PNG go")
    a = ap.parse_args()

    from tether_bus import Bus, TransportConfig, open_session
    from tether_gateway import ObservationCollector
    from tether_schemas import ActionChunk

    print(f"starting gateway ({a.embodiment}) + vlm_encoder + action_expert ...", flush=True)
    with policy_stack(a.embodiment) as st:
        bus = Bus(open_session(TransportConfig(connect=(st["gateway"], st["expert"]))),
                  name="bench")
        obs = ObservationCollector(bus, st["robot_id"])
        desc = obs.start()
        obs.wait_complete(20)
        rows = []
        for i in range(a.warmup + a.n):
            req = obs.request(step=i, instruction="transfer the red cube to the left",
                              timeout_ms=10000)
            t0 = time.perf_counter()
            chunk = bus.query("infer", req, ActionChunk, timeout_s=20, model="tiny")
            e2e = (time.perf_counter() - t0) * 1e3
            if i >= a.warmup:
                t = chunk.timings
                rows.append((e2e, t.encode_ms, t.sample_ms, t.codec_ms, t.decode_ms,
                             t.total_ms))
            if i % 10 == 0:
                print(f"  request {i + 1}/{a.warmup + a.n}: {e2e:.1f} ms", flush=True)
        bus.close()
        bus.session.close()
    cols = list(zip(*rows))
    names = ["e2e", "encode", "sample", "codec", "decode", "server_total"]
    print(f"\ninference, preset {a.preset}, {a.embodiment} ({len(desc.cameras)} views, "
          f"{len(desc.joints)} joints), {a.n} requests")
    print(f"{'stage':<14}{'p50 ms':>10}{'p99 ms':>10}")
    for n, c in zip(names, cols):
        print(f"{n:<14}{pct(c, 50):>10.2f}{pct(c, 99):>10.2f}")
    out = {"preset": a.preset, "embodiment": a.embodiment, "views": len(desc.cameras),
           "requests": a.n,
           "encode_ms_p50": round(pct(cols[1], 50), 2), "sample_ms_p50": round(pct(cols[2], 50), 2),
           "codec_ms_p50": round(pct(cols[3], 50), 2), "e2e_ms_p50": round(pct(cols[0], 50), 2),
           "e2e_ms_p99": round(pct(cols[0], 99), 2),
           "e2e_ms_mean": round(statistics.fmean(cols[0]), 2),
           "goal_e2e_ms": 100, "goal_met": pct(cols[0], 50) <= 100}
    a.out.mkdir(parents=True, exist_ok=True)
    out["plot"] = str(a.out / "latency_breakdown.png")
    breakdown(cols, a.out / "latency_breakdown.png")
    (a.out / "result.json").write_text(json.dumps(out | {"rows_ms": rows}, indent=1))
    print(json.dumps(out))
    return 0


def breakdown(cols, path: Path) -> None:
    """Per-hop p50: request decode, VLM encode hop, sampling, codec, rest of the server, and
    the client<->server transport (up + down) = end to end minus the server's total."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    e2e, enc, smp, codec, dec, total = (np.asarray(c) for c in cols)
    parts = {"transport (up + down)": e2e - total, "decode": dec, "encode (VLM hop)": enc,
             "sample": smp, "codec": codec,
             "other server": np.maximum(total - dec - enc - smp - codec, 0)}
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.8))
    left = 0.0
    for name, v in parts.items():
        m = float(np.median(v))
        a.barh([0], [m], left=left, label=f"{name} {m:.1f} ms")
        left += m
    a.set_yticks([])
    a.set_xlabel("ms (medians)")
    a.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.25), ncol=2)
    a.set_title("latency breakdown per hop")
    b.hist(e2e, bins=30)
    b.set_xlabel("end-to-end ms")
    b.set_title("end-to-end latency")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
