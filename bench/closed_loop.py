"""Closed-loop benchmark: success rate and time to success of a policy checkpoint through the
full distributed stack, for sync / naive / RTC execution at injected round-trip delays.

    ./tether bench closed-loop [--checkpoint checkpoints/ur5e] [--task pick_cube]
                               [--episodes 10] [--delays [direct,]0,200]
                               [--methods sync,naive,rtc]
                               [--rtc-method rtc_identity|rtc_vjp] [--seed 1000]
                               [--timeout 30] [--noise-scale S] [--quick]
                               [--out runs/bench-closed-loop]

The stack is `tether_training.evaluate.EvalStack`: the MuJoCo gateway (one per task), the VLM
encoder and action expert on the checkpoint (started once for the whole run), and per
episode a fresh link emulator and Rust smoother (`--source policy --method M`). Every
episode goes through the link, 0 ms included, so that only the delay differs between
cells; `direct` in --delays adds cells without the link (the smoother connects to the
expert itself, as `tether eval` does by default), to measure what the hop itself changes.
The injected delay is the ROUND TRIP: the link delays each direction by half of it,
with uniform jitter of +-10 % of that half. Every method and delay sees the same scenes
(seeds --seed .. --seed + N - 1), so the comparison is paired; the configurations are run
interleaved per seed, in an order rotated by one per seed, so host-load drift and the
policy's warm-up do not fall on one cell. An episode succeeds when the gateway's
episode/status reports success before --timeout; time to success counts from the
smoother's start (it then asks for its first chunk). Prints a table, writes
results.json, closed_loop.png and logs/ under --out, and, as the last line, one JSON object
{"results": [...], ...}.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import statistics
import sys
import time
from pathlib import Path

from tether_training.eval_table import wilson_interval
from tether_training.evaluate import EpisodeResult, EvalConfig, EvalStack, LinkSpec

ROOT = Path(__file__).resolve().parent.parent
# pick_cube (the default task) is the UR5e's: its one-robot policy (checkpoints/ur5e/README.md)
DEFAULT_CHECKPOINT = ROOT / "checkpoints" / "ur5e"
METHODS = ("sync", "naive", "rtc")           # bench names
RTC_METHODS = ("rtc_identity", "rtc_vjp")     # what `rtc` runs as in the smoother
JITTER_FRAC = 0.1
DIRECT = "direct"   # --delays entry: no link emulator (a cell's delay is then None)
QUICK_TIMEOUT_S = 10.0

log = logging.getLogger("tether.bench.closed_loop")


def smoother_method(method: str, rtc_method: str = "rtc_identity") -> str:
    """Bench method -> the smoother's --method."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    return rtc_method if method == "rtc" else method


def bench_method(smoother: str) -> str:
    """The smoother's --method -> bench method name."""
    return "rtc" if smoother.startswith("rtc") else smoother


# ----------------------------------------------------------------------------- arguments


def _csv(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="tether bench closed-loop",
                                 description=" ".join(__doc__.split("\n\n")[0].split()))
    ap.add_argument("--checkpoint", type=Path, default=None,
                    help="policy checkpoint directory (default checkpoints/ur5e)")
    ap.add_argument("--task", action="append", default=None,
                    help="sim task, repeatable (default pick_cube)")
    ap.add_argument("--episodes", type=int, default=None,
                    help="episodes per task x method x delay (default 10; --quick: 1)")
    ap.add_argument("--delays", default="0,200",
                    help="round-trip delays in ms through the link emulator, comma-separated; "
                         f"'{DIRECT}' adds cells without the link (default 0,200)")
    ap.add_argument("--methods", default=",".join(METHODS),
                    help=f"comma-separated, of {', '.join(METHODS)}")
    ap.add_argument("--rtc-method", default=RTC_METHODS[0], choices=RTC_METHODS,
                    help="the smoother method that `rtc` runs")
    ap.add_argument("--seed", type=int, default=1000,
                    help="seed of the first episode's scene (then +1); the same for every cell")
    ap.add_argument("--timeout", type=float, default=None, metavar="S",
                    help=f"episode timeout (default 30; --quick: {QUICK_TIMEOUT_S:g})")
    ap.add_argument("--noise-scale", type=float, default=None, metavar="S",
                    help="the action expert's initial flow noise x S, as in `tether eval` "
                         "(0: deterministic; default: the checkpoint's noise_scale)")
    ap.add_argument("--quick", action="store_true",
                    help=f"smoke run: 1 episode per cell, {QUICK_TIMEOUT_S:g} s timeout")
    ap.add_argument("--execution-horizon", type=int, default=10, help="smoother s (policy steps)")
    ap.add_argument("--d-init", type=int, default=3, help="smoother initial delay estimate")
    ap.add_argument("--camera-rate", type=float, default=30.0, metavar="HZ",
                    help="gateway camera rate (the demonstrations were recorded at 30)")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "bench-closed-loop",
                    help="results.json, closed_loop.png and logs/ go here")
    return ap


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Parse and validate; errors exit with status 2 and a message (argparse's `error`)."""
    from tether_training.demos import embodiment_for

    ap = build_parser()
    a = ap.parse_args(argv)
    a.tasks = a.task or ["pick_cube"]
    for t in a.tasks:
        try:
            embodiment_for(t)
        except ValueError as e:
            ap.error(str(e))
    a.episodes = a.episodes if a.episodes is not None else (1 if a.quick else 10)
    a.timeout = a.timeout if a.timeout is not None else (QUICK_TIMEOUT_S if a.quick else 30.0)
    if a.episodes < 1:
        ap.error(f"--episodes {a.episodes}: at least 1")
    if not a.timeout > 0:
        ap.error(f"--timeout {a.timeout}: must be > 0")
    if a.noise_scale is not None and not (math.isfinite(a.noise_scale) and a.noise_scale >= 0):
        ap.error(f"--noise-scale {a.noise_scale}: must be finite and >= 0")
    try:
        a.delay_list = [None if x == DIRECT else float(x) for x in _csv(a.delays)]
    except ValueError:
        ap.error(f"--delays {a.delays!r}: comma-separated round-trip ms, or '{DIRECT}'")
    if not a.delay_list or any(d is not None and not (math.isfinite(d) and d >= 0)
                               for d in a.delay_list):
        ap.error(f"--delays {a.delays!r}: one or more round-trip delays >= 0 ms (or "
                 f"'{DIRECT}')")
    a.method_list = _csv(a.methods)
    bad = [m for m in a.method_list if m not in METHODS]
    if bad or not a.method_list:
        ap.error(f"--methods {a.methods!r}: unknown {bad}; choose from {', '.join(METHODS)}")
    if len(set(a.method_list)) != len(a.method_list) or len(set(a.delay_list)) != len(a.delay_list):
        ap.error("--methods and --delays must not repeat a value")
    if a.checkpoint is None:
        a.checkpoint = DEFAULT_CHECKPOINT
        if not (a.checkpoint / "config.json").exists():
            ap.error(f"no checkpoint at {a.checkpoint}. Record demonstrations and train one:\n"
                     "  ./tether demos --task pick_cube --episodes 20 --out runs/demos\n"
                     "  ./tether train --episodes 'runs/demos/*.mcap' --out checkpoints/ur5e "
                     "--steps 800\nor pass --checkpoint DIR")
    elif not (a.checkpoint / "config.json").exists():
        ap.error(f"--checkpoint {a.checkpoint}: not a checkpoint directory (no config.json); "
                 "train one with ./tether train --episodes 'runs/demos/*.mcap' --out DIR")
    return a


# ----------------------------------------------------------------------------- plan + summary


def plan(tasks: list[str], seeds: list[int], delays: list[float | None], methods: list[str]
         ) -> list[tuple[str, int, float | None, str]]:
    """(task, seed, delay, method) in run order: all configurations for one seed before the
    next seed, their order rotated by one per seed. A delay of None is a direct cell."""
    configs = [(d, m) for d in delays for m in methods]
    out = []
    for task in tasks:
        for i, seed in enumerate(seeds):
            r = i % len(configs)
            out += [(task, seed, d, m) for d, m in configs[r:] + configs[:r]]
    return out


def _median(xs: list[float]) -> float | None:
    return float(statistics.median(xs)) if xs else None


def _r(x: float | None, nd: int = 3) -> float | None:
    return None if x is None else round(x, nd)


def delay_label(delay: float | None) -> str:
    """A cell's delay as the table and the plot show it."""
    return DIRECT if delay is None else f"{delay:g}"


def row_label(r: dict) -> str:
    """A summary row's delay label."""
    return delay_label(r["delay_ms"] if r["link"] else None)


def summarize(episodes: list[EpisodeResult], methods: tuple[str, ...] | list[str] = METHODS
              ) -> list[dict]:
    """One row per task x method x delay: success rate, Wilson 95 % CI, median time to success
    over the successes (None without any), and what the smoother and the link reported.
    Episodes without a link (rtt_ms None) form their own `direct` rows: delay_ms 0 and
    `link` false."""
    cells: dict[tuple[str, str, float | None], list[EpisodeResult]] = {}
    for e in episodes:
        d = None if e.rtt_ms is None else float(e.rtt_ms)
        cells.setdefault((e.task, bench_method(e.method), d), []).append(e)
    tasks = list(dict.fromkeys(e.task for e in episodes))
    order = {m: i for i, m in enumerate(methods)}
    keys = sorted(cells, key=lambda k: (tasks.index(k[0]), -1.0 if k[2] is None else k[2],
                                        order.get(k[1], len(order))))
    rows = []
    for task, method, delay in keys:
        es = cells[(task, method, delay)]
        n, k = len(es), sum(e.success for e in es)
        lo, hi = wilson_interval(k, n)
        times = [e.time_to_success_s for e in es if e.success]
        d = [e.measured_delay_steps_p50 for e in es if e.measured_delay_steps_p50 is not None]
        ow = [e.link_one_way_ms_p50 for e in es if e.link_one_way_ms_p50 is not None]
        rows.append({
            "task": task, "method": method, "smoother_method": es[0].method,
            "delay_ms": 0.0 if delay is None else delay, "link": delay is not None,
            "episodes": n, "successes": k,
            "success_rate": round(k / n, 4), "ci95": [round(lo, 4), round(hi, 4)],
            "time_to_success_s": _r(_median(times)),
            "times_to_success_s": [round(t, 3) for t in times],
            "seeds": [e.seed for e in es],
            "chunks_received_mean": round(statistics.fmean(e.chunks_received for e in es), 1),
            "measured_delay_steps_p50": _r(_median(d), 1),
            "link_one_way_ms_p50": _r(_median(ow), 1),
            "stale_chunks": sum(e.stale_chunks for e in es),
            "limit_violations": sum(e.limit_violations for e in es),
            "other_cpu_cores_max": _r(max((e.other_cpu_cores for e in es
                                           if e.other_cpu_cores is not None), default=None), 2),
        })
    return rows


def table(rows: list[dict]) -> str:
    head = ("task", "method", "delay ms", "n", "succ", "rate", "95% CI", "t_success med",
            "chunks/ep", "d p50", "link ms", "stale", "viol", "other cpu")
    out = [head]
    for r in rows:
        t = r["time_to_success_s"]
        out.append((r["task"], f"{r['method']} ({r['smoother_method']})"
                    if r["method"] != r["smoother_method"] else r["method"],
                    row_label(r),
                    str(r["episodes"]), str(r["successes"]),
                    f"{r['success_rate']:.2f}", f"[{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}]",
                    "-" if t is None else f"{t:.1f} s", f"{r['chunks_received_mean']:.1f}",
                    "-" if r["measured_delay_steps_p50"] is None
                    else f"{r['measured_delay_steps_p50']:.1f}",
                    "-" if r["link_one_way_ms_p50"] is None else f"{r['link_one_way_ms_p50']:.0f}",
                    str(r["stale_chunks"]), str(r["limit_violations"]),
                    "-" if r["other_cpu_cores_max"] is None
                    else f"{r['other_cpu_cores_max']:.2f}"))
    w = [max(len(row[i]) for row in out) for i in range(len(head))]
    return "\n".join("  ".join(c.ljust(w[i]) for i, c in enumerate(row)) for row in out)


def plot(rows: list[dict], path: Path, timeout_s: float | None = None) -> str:
    """Per task: success rate with Wilson 95 % error bars, and time to success (median bar,
    every success as a dot), grouped by delay, one bar per method."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    fig, axes = plt.subplots(len(tasks), 2, figsize=(10, 3.6 * len(tasks)), squeeze=False)
    for ti, task in enumerate(tasks):
        rs = [r for r in rows if r["task"] == task]
        delays = list(dict.fromkeys(row_label(r) for r in rs))   # rows come sorted, direct 1st
        methods = [m for m in METHODS if any(r["method"] == m for r in rs)]   # fixed order
        width = 0.8 / len(methods)
        top = max([t for r in rs for t in r["times_to_success_s"]] + [timeout_s or 1.0]) * 1.05
        ax_s, ax_t = axes[ti]
        handles = []
        for mi, m in enumerate(methods):
            colour = palette[METHODS.index(m) % len(palette)]   # one colour per method
            cr = [r for d in delays for r in rs if r["method"] == m and row_label(r) == d]
            xs = [delays.index(row_label(r)) + (mi - (len(methods) - 1) / 2) * width
                  for r in cr]
            label = f"{m} ({cr[0]['smoother_method']})" if m == "rtc" else m
            handles.append(Patch(color=colour, alpha=0.8, label=label))
            ax_s.bar(xs, [r["success_rate"] for r in cr], width, color=colour, alpha=0.8,
                     yerr=[[r["success_rate"] - r["ci95"][0] for r in cr],
                           [r["ci95"][1] - r["success_rate"] for r in cr]], capsize=4)
            for x, r in zip(xs, cr):
                ax_s.text(x, 0.02, f"{r['successes']}/{r['episodes']}", ha="center", fontsize=8)
                t = r["time_to_success_s"]
                if t is None:
                    ax_t.text(x, top * 0.02, "none", ha="center", va="bottom", fontsize=8,
                              rotation=90, color=colour)
                else:
                    ax_t.bar(x, t, width, color=colour, alpha=0.8)
                    ax_t.plot([x] * len(r["times_to_success_s"]), r["times_to_success_s"], "k.",
                              ms=4)
        for ax in (ax_s, ax_t):
            ax.set_xticks(range(len(delays)), delays)
            ax.set_xlim(-0.5, len(delays) - 0.5)
            ax.set_xlabel("injected round-trip delay (ms)")
            ax.grid(axis="y", alpha=0.3)
            ax.legend(handles=handles, fontsize=8)
        ax_s.set_ylim(0, 1.05)
        ax_t.set_ylim(0, top)
        ax_s.set_ylabel("success rate (Wilson 95 % CI)")
        ax_s.set_title(f"{task}: success (n per bar as k/n)")
        ax_t.set_ylabel("time to success (s): median, dots = episodes")
        ax_t.set_title(f"{task}: time to success")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return str(path)


def result_json(rows: list[dict], episodes: list[EpisodeResult], config: dict,
                plots: list[str]) -> dict:
    eps = [{**vars(e), "bench_method": bench_method(e.method),
            "delay_ms": float(e.rtt_ms or 0.0), "link": e.rtt_ms is not None} for e in episodes]
    return {"results": rows, "config": config, "plots": plots, "episodes": eps}


# ----------------------------------------------------------------------------- run


def run(a: argparse.Namespace) -> tuple[list[EpisodeResult], int]:
    """Every episode of the plan through one EvalStack; an episode whose processes fail to
    start (not a policy failure) is retried once. Returns (episodes, retries)."""
    seeds = [a.seed + i for i in range(a.episodes)]
    todo = plan(a.tasks, seeds, a.delay_list, a.method_list)
    cfg = EvalConfig(checkpoint=a.checkpoint, tasks=tuple(a.tasks), episodes=a.episodes,
                     seed=a.seed, timeout_s=a.timeout, kinds=("original",),
                     method=smoother_method(a.method_list[0], a.rtc_method),
                     log_dir=a.out / "logs", execution_horizon=a.execution_horizon,
                     d_init=a.d_init, camera_rate_hz=a.camera_rate,
                     noise_scale=a.noise_scale)
    episodes: list[EpisodeResult] = []
    retries = 0
    t0 = time.monotonic()
    log.info("%d episodes (%d tasks x %d seeds x %d delays x %d methods), up to %.0f s each",
             len(todo), len(a.tasks), len(seeds), len(a.delay_list), len(a.method_list),
             a.timeout)
    with EvalStack(cfg) as es:
        log.info("VLM encoder + action expert up in %.0f s", time.monotonic() - t0)
        warm: set[str] = set()
        for i, (task, seed, delay, method) in enumerate(todo):
            if task not in warm:
                warm.add(task)
                w = es.warm_up(task)   # uncounted; the gateway stays up for the episodes
                log.info("%s: warm-up episode, %d chunks (%.0f s elapsed)", task,
                         w.chunks_received, time.monotonic() - t0)
                t_run, done = time.monotonic(), i
            sm = smoother_method(method, a.rtc_method)
            link = None if delay is None else LinkSpec(profile="none", rtt_ms=delay,
                                                       jitter_frac=JITTER_FRAC, seed=seed)
            label = delay_label(delay) + ("" if delay is None else "ms")
            for attempt in (1, 2):
                try:
                    e = es.episode(task, seed, method=sm, link=link, tag=f"{sm}-{label}")
                    break
                except Exception as exc:  # a process that did not come up: not the policy
                    if attempt == 2:
                        raise
                    retries += 1
                    log.warning("episode %s seed %d %s %s failed to run (%s); retrying",
                                task, seed, sm, label, str(exc).splitlines()[0])
                    es.stop_gateway()   # the retry starts a fresh gateway too
            episodes.append(e)
            el = time.monotonic() - t0
            eta = (time.monotonic() - t_run) / (i + 1 - done) * (len(todo) - i - 1)
            log.info("[%d/%d] %s seed %d %-5s %6s: %s (%d chunks); %.0f s elapsed, ~%.0f s "
                     "left", i + 1, len(todo), task, seed, method, label,
                     f"success {e.time_to_success_s:.1f} s" if e.success else "no success",
                     e.chunks_received, el, eta)
    return episodes, retries


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    logging.basicConfig(level=os.environ.get("TETHER_LOG", "info").upper(),
                        format="%(asctime)s %(levelname).1s %(name)s: %(message)s",
                        stream=sys.stderr)
    a.out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    try:
        episodes, retries = run(a)
    except (FileNotFoundError, RuntimeError, ValueError) as e:
        log.error("%s", e)
        return 1
    rows = summarize(episodes, a.method_list)
    print(table(rows))
    files = [plot(rows, a.out / "closed_loop.png", a.timeout)]
    config = {"checkpoint": str(a.checkpoint), "tasks": a.tasks, "episodes": a.episodes,
              "seeds": [a.seed, a.seed + a.episodes - 1], "timeout_s": a.timeout,
              "delays_ms": [DIRECT if d is None else d for d in a.delay_list],
              "methods": a.method_list, "rtc_method": a.rtc_method,
              "execution_horizon": a.execution_horizon, "d_init": a.d_init,
              "camera_rate_hz": a.camera_rate, "noise_scale": a.noise_scale,
              "retried_episodes": retries,
              "wall_s": round(time.monotonic() - t0, 1),
              "delay": f"round trip, injected by the link emulator between smoother and "
                       f"policy; each direction delay/2 +- {JITTER_FRAC:.0%} of that"}
    out = result_json(rows, episodes, config, files)
    (a.out / "results.json").write_text(json.dumps(out, indent=2))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
