"""Closed-loop evaluation of a checkpoint through the full distributed stack (`tether eval`).

Processes over loopback Zenoh: MuJoCo gateway, VLM encoder, action expert (the checkpoint),
optionally the link emulator between the smoother and the policy, and the Rust smoother with
`--source policy`. The smoother takes the instruction on its command line only, so it is
restarted for every episode (which also re-anchors it at the reset pose: a reset teleports
the arm home). Per episode: reset with a seed, start the smoother with the wording, poll
episode/status until success or the timeout. Reported per task and per wording kind (the
recorded instruction, seen training paraphrases, held-out paraphrases): success rate with a
95 % Wilson interval, and time to success.
"""

from __future__ import annotations

import logging
import math
import random
import time
from dataclasses import dataclass, field
from pathlib import Path

from tether_training.demos import embodiment_for
from tether_training.paraphrase import held_out_wordings, training_wordings
from tether_training.procs import Stack, loopback, smoother_binary

log = logging.getLogger("tether.training.eval")

KINDS = ("original", "seen", "held_out")


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95 % Wilson score interval for a binomial proportion (well-behaved at 0/n and n/n)."""
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise ValueError(f"successes {successes} not in [0, {n}]")
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    # At 0/n and n/n the bound is exactly 0 or 1 (rounding would leave 1e-16 off).
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


@dataclass(frozen=True)
class EvalConfig:
    checkpoint: Path
    tasks: tuple[str, ...]
    episodes: int = 5               # per task and wording kind
    seed: int = 1000                # seeds disjoint from the demonstrations' 0.. by default
    timeout_s: float = 30.0
    kinds: tuple[str, ...] = KINDS
    link_profile: str = ""          # "" = direct; else a linkemu profile (wifi-good, ...)
    method: str = "rtc_identity"
    model_id: str = "tiny"
    robot_id: str = "eval0"
    log_dir: Path = Path("runs/eval-logs")

    def __post_init__(self) -> None:
        for t in self.tasks:
            embodiment_for(t)
        bad = [k for k in self.kinds if k not in KINDS]
        if bad or not self.kinds:
            raise ValueError(f"kinds {bad}: expected some of {KINDS}")
        if self.episodes < 1 or self.timeout_s <= 0:
            raise ValueError("episodes >= 1 and timeout_s > 0 required")


@dataclass
class EpisodeResult:
    task: str
    kind: str
    instruction: str
    seed: int
    success: bool
    time_to_success_s: float | None


@dataclass
class Cell:
    task: str
    kind: str
    results: list[EpisodeResult] = field(default_factory=list)

    def summary(self) -> dict:
        n = len(self.results)
        k = sum(r.success for r in self.results)
        lo, hi = wilson_interval(k, n)
        times = sorted(r.time_to_success_s for r in self.results if r.success)
        return {"task": self.task, "wording": self.kind, "episodes": n, "successes": k,
                "rate": k / n if n else 0.0, "ci95": [round(lo, 4), round(hi, 4)],
                "time_to_success_s_median": times[len(times) // 2] if times else None}


def pick_wording(instruction: str, kind: str, rng: random.Random) -> str:
    if kind == "original":
        return instruction
    if kind == "seen":
        ws = [w for w in training_wordings(instruction) if w != instruction]
    else:
        ws = held_out_wordings(instruction)
    return rng.choice(ws) if ws else instruction


def _start_policy(stack: Stack, cfg: EvalConfig) -> str:
    """VLM encoder + action expert; returns the endpoint the smoother must connect to."""
    vlm_ep, pol_ep = loopback(), loopback()
    ck = str(cfg.checkpoint)
    vlm = stack.python("vlm_encoder", "tether_vlm", "--model", cfg.model_id, "--checkpoint", ck,
                       "--threads", "1", "--listen", vlm_ep)
    stack.need(vlm, "ready", 120)
    exp = stack.python("action_expert", "tether_expert", "--model", cfg.model_id,
                       "--checkpoint", ck, "--vlm-model", cfg.model_id, "--threads", "1",
                       "--connect", vlm_ep, "--listen", pol_ep)
    stack.need(exp, "ready", 120)
    if not cfg.link_profile:
        return pol_ep
    link_port = loopback().rsplit(":", 1)[1]
    stack.python("linkemu", "tether_orchestration.linkemu", "--listen", f"127.0.0.1:{link_port}",
                 "--forward", pol_ep.removeprefix("tcp/"), "--profile", cfg.link_profile)
    time.sleep(0.5)
    return f"tcp/127.0.0.1:{link_port}"


def evaluate(cfg: EvalConfig) -> list[Cell]:
    from tether_bus import Bus, TransportConfig, open_session

    sm_bin = smoother_binary()
    if not sm_bin.exists():
        raise FileNotFoundError(f"{sm_bin}: build the smoother (cargo build --release)")
    rid = cfg.robot_id
    cells: list[Cell] = []
    rng = random.Random(cfg.seed)
    with Stack(Path(cfg.log_dir)) as stack:
        policy_ep = _start_policy(stack, cfg)
        for task in cfg.tasks:
            sim_ep = loopback()
            sim = stack.python(f"sim-{task}", "tether_sim", "--robot-id", rid, "--embodiment",
                               embodiment_for(task), "--task", task, "--seed", str(cfg.seed),
                               "--listen", sim_ep)
            stack.need(sim, "ready", 90)
            session = open_session(TransportConfig(mode="peer", connect=(sim_ep,)))
            bus = Bus(session, name="eval", robot_id=rid)
            try:
                for kind in cfg.kinds:
                    cell = Cell(task, kind)
                    cells.append(cell)
                    for i in range(cfg.episodes):
                        seed = cfg.seed + i   # the same scenes for every wording kind
                        cell.results.append(_episode(stack, bus, sm_bin, cfg, task, kind, seed,
                                                     sim_ep, policy_ep, rng))
            finally:
                bus.close()
                session.close()
                stack.stop(sim)
    return cells


def _episode(stack: Stack, bus, sm_bin: Path, cfg: EvalConfig, task: str, kind: str, seed: int,
             sim_ep: str, policy_ep: str, rng: random.Random) -> EpisodeResult:
    from tether_schemas import EpisodeStatus, ResetRequest

    rid = cfg.robot_id
    st = bus.query("episode_reset", ResetRequest(seed=seed, task=task), EpisodeStatus,
                   timeout_s=10.0, robot=rid)
    wording = pick_wording(st.instruction, kind, rng)
    # One log per episode: the smoother's log is the record of what the policy did.
    sm = stack.start(f"smoother-{task}-{kind}-{seed}", [
        str(sm_bin), "--robot-id", rid, "--source", "policy", "--model", cfg.model_id,
        "--method", cfg.method, "--execution-horizon", "10", "--d-init", "3",
        "--policy-timeout-ms", "2000", "--instruction", wording, "--connect", sim_ep,
        "--connect", policy_ep], env={"RUST_LOG": "info"})
    ok, tts = False, None
    try:
        stack.need(sm, "described", 30)
        t0 = time.monotonic()
        while time.monotonic() - t0 < cfg.timeout_s:
            s = bus.query("episode_status", None, EpisodeStatus, timeout_s=5.0, robot=rid)
            if s.success:
                ok, tts = True, time.monotonic() - t0
                break
            if not sm.alive:
                log.warning("smoother exited during the episode: %s", sm.text()[-1000:])
                break
            time.sleep(0.25)
    finally:
        stack.stop(sm)
    log.info("%s seed %d [%s] %r: %s", task, seed, kind, wording,
             f"success after {tts:.1f} s" if ok else "no success")
    return EpisodeResult(task, kind, wording, seed, ok, tts)


def format_table(cells: list[Cell]) -> str:
    rows = [("task", "wording", "n", "success", "rate", "95% CI", "t_success (median)")]
    for c in cells:
        s = c.summary()
        t = s["time_to_success_s_median"]
        rows.append((s["task"], s["wording"], str(s["episodes"]), str(s["successes"]),
                     f"{s['rate']:.2f}", f"[{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}]",
                     "-" if t is None else f"{t:.1f} s"))
    w = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(v.ljust(w[i]) for i, v in enumerate(r)) for r in rows)
