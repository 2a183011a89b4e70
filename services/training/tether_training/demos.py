"""Scripted demonstrations recorded through the real stack (`tether demos`).

Per task: the MuJoCo gateway, the Rust smoother (`--source scripted`), the MCAP recorder and
the scripted chunk source run as separate processes over loopback Zenoh. `pick`: the scripted
demonstrator (`python -m tether_sim.scripted --pattern pick --episodes N`) resets, plans from
the privileged object poses, executes and returns home for every episode. `sinusoid` (smoke
data): one reset + smoother restart per episode. The recorder splits episodes on the gateway's
episode/status.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

from tether_training.procs import Stack, loopback, smoother_binary

log = logging.getLogger("tether.training.demos")

UR5E_TASKS = ("pick_cube", "pick_red_cube", "pick_green_cube", "pick_blue_cube")
ALOHA_TASKS = ("transfer_cube",)
PATTERNS = ("pick", "sinusoid")


def embodiment_for(task: str) -> str:
    if task in UR5E_TASKS:
        return "ur5e"
    if task in ALOHA_TASKS:
        return "aloha"
    raise ValueError(f"unknown task {task!r}; known: {', '.join(UR5E_TASKS + ALOHA_TASKS)}")


# s per episode by default: the sinusoid's length, and the pick demonstrator's budget. Measured
# (docs/demonstrator.md): UR5e picks take 11-16 s, ALOHA transfers 18.7-23.4 s, a deliberate
# miss and its retry 5-6 s more.
SINUSOID_S = 20.0
PICK_S = {"ur5e": 20.0, "aloha": 30.0}
RETRY_EXTRA_S = 10.0


def default_episode_s(task: str, pattern: str, miss_fraction: float = 0.0) -> float:
    """The per-episode timeout `tether demos` uses without --episode-timeout."""
    if pattern != "pick":
        return SINUSOID_S
    return PICK_S[embodiment_for(task)] + (RETRY_EXTRA_S if miss_fraction > 0 else 0.0)


@dataclass(frozen=True)
class DemoConfig:
    task: str
    episodes: int
    out: Path
    pattern: str = "pick"
    seed: int = 0
    # timeout per episode (sinusoid: its fixed length); None: `default_episode_s`
    episode_s: float | None = None
    robot_id: str = "demo0"
    cameras: bool = True
    miss_fraction: float = 0.0   # pick: episodes whose first grasp is aimed off, then retried
    settle_s: float = 0.0        # pick: hold still at the grasp point this long before a close
    correct_fraction: float = 0.0  # pick: episodes whose approach ends off, then corrects
    recentre_fraction: float = 0.0  # pick: episodes whose descent ends beside, then re-centres
    # pick, ALOHA: episodes whose hand-off lowers the cube beside the point, then moves it over
    handoff_recentre_fraction: float = 0.0
    # pick, ALOHA: episodes whose right arm goes home alone after the release, the left after
    handoff_stall_fraction: float = 0.0

    @property
    def timeout_s(self) -> float:
        return (default_episode_s(self.task, self.pattern, self.miss_fraction)
                if self.episode_s is None else self.episode_s)

    def __post_init__(self) -> None:
        embodiment_for(self.task)
        if self.pattern not in PATTERNS:
            raise ValueError(f"pattern {self.pattern!r}: expected one of {PATTERNS}")
        if self.episodes < 1 or not self.timeout_s > 0:   # NaN too
            raise ValueError("episodes >= 1 and episode_s > 0 required")
        # each perturbation's share of episodes: the pick demonstrator's; hand-offs ALOHA's
        for name, aloha_only in (("miss_fraction", False), ("correct_fraction", False),
                                 ("recentre_fraction", False),
                                 ("handoff_recentre_fraction", True),
                                 ("handoff_stall_fraction", True)):
            f = getattr(self, name)
            if not 0.0 <= f <= 1.0:
                raise ValueError(f"{name} {f}: expected 0..1")
            if f > 0 and aloha_only and (self.pattern != "pick"
                                         or embodiment_for(self.task) != "aloha"):
                raise ValueError(f"{name} needs the pick demonstrator on an ALOHA task "
                                 "(a hand-off)")
            if f > 0 and self.pattern != "pick":
                raise ValueError(f"{name} needs the pick demonstrator")
        from tether_sim.scripted import MAX_SETTLE_S   # the demonstrator's own bound
        if not 0.0 <= self.settle_s <= MAX_SETTLE_S:
            raise ValueError(f"settle_s {self.settle_s}: expected 0..{MAX_SETTLE_S:g} s")
        if self.settle_s > 0 and self.pattern != "pick":
            raise ValueError("settle_s needs the pick demonstrator")


@dataclass(frozen=True)
class DemoEpisode:
    seed: int
    success: bool
    duration_s: float


def record_demos(cfg: DemoConfig) -> tuple[Path, list[DemoEpisode]]:
    """Record `cfg.episodes` episodes into one MCAP file; returns it and per-episode results."""
    from tether_bus import Bus, TransportConfig, open_session

    sm_bin = smoother_binary()
    if not sm_bin.exists():
        raise FileNotFoundError(f"{sm_bin}: build the smoother (cargo build --release)")
    out_dir = Path(cfg.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    mcap = out_dir / f"{cfg.task}-{cfg.pattern}-s{cfg.seed}.mcap"
    rid = cfg.robot_id
    sim_ep, sm_ep = loopback(), loopback()
    with Stack(out_dir / "logs" / f"{cfg.task}-s{cfg.seed}") as stack:
        sim_args = ["--robot-id", rid, "--embodiment", embodiment_for(cfg.task), "--task",
                    cfg.task, "--seed", str(cfg.seed), "--listen", sim_ep]
        if not cfg.cameras:
            sim_args.append("--no-cameras")
        sim = stack.python("sim", "tether_sim", *sim_args)
        stack.need(sim, "ready", 90)
        session = open_session(TransportConfig(mode="peer", connect=(sim_ep,)))
        bus = Bus(session, name="demos", robot_id=rid)
        try:
            if cfg.pattern == "pick":
                results = _run_pick(cfg, stack, bus, sm_bin, sim_ep, sm_ep, mcap)
            else:
                results = _run_sinusoid(cfg, stack, bus, sm_bin, sim_ep, sm_ep, mcap)
        finally:
            bus.close()
            session.close()
    return mcap, results


def _start_recorder(stack: Stack, rid: str, mcap: Path, sim_ep: str, sm_ep: str) -> None:
    rec = stack.python("recorder", "tether_recorder", "--robot-id", rid, "--out", str(mcap),
                       "--connect", sim_ep, "--connect", sm_ep)
    stack.need(rec, "RECORDING", 30)


def _start_smoother(stack: Stack, sm_bin: Path, rid: str, sim_ep: str, sm_ep: str):
    sm = stack.start("smoother", [
        str(sm_bin), "--robot-id", rid, "--source", "scripted", "--execution-horizon", "5",
        "--d-init", "2", "--connect", sim_ep, "--listen", sm_ep], env={"RUST_LOG": "info"})
    stack.need(sm, "described", 30)
    return sm


def _run_pick(cfg: DemoConfig, stack: Stack, bus, sm_bin: Path, sim_ep: str, sm_ep: str,
              mcap: Path) -> list[DemoEpisode]:
    """The demonstrator runs all episodes itself (reset with seed+i, plan from the privileged
    object poses, execute, return home) and prints one JSON line per episode."""
    import json

    rid = cfg.robot_id
    _start_smoother(stack, sm_bin, rid, sim_ep, sm_ep)
    _start_recorder(stack, rid, mcap, sim_ep, sm_ep)
    src = stack.python("demonstrator", "tether_sim.scripted", "--robot-id", rid, "--pattern",
                       "pick", "--episodes", str(cfg.episodes), "--seed", str(cfg.seed),
                       "--task", cfg.task, "--horizon", "32",
                       "--miss-fraction", str(cfg.miss_fraction), "--settle", str(cfg.settle_s),
                       "--correct-fraction", str(cfg.correct_fraction),
                       "--recentre-fraction", str(cfg.recentre_fraction),
                       "--handoff-recentre-fraction", str(cfg.handoff_recentre_fraction),
                       "--handoff-stall-fraction", str(cfg.handoff_stall_fraction),
                       "--connect", sim_ep,
                       "--connect", sm_ep)
    deadline = time.monotonic() + cfg.episodes * cfg.timeout_s + 30
    while src.alive and time.monotonic() < deadline:
        time.sleep(0.5)
    if src.alive:
        log.warning("demonstrator still running after %.0f s: stopped", cfg.episodes *
                    cfg.timeout_s + 30)
    stack.stop(src)
    out = []
    for line in src.text().splitlines():
        if line.startswith("{"):
            r = json.loads(line)
            out.append(DemoEpisode(int(r["seed"]), bool(r["success"]),
                                   float(r.get("duration_s", 0.0))))
            log.info("episode seed %d: %s (first grasp %s%s%s), success=%s", r["seed"],
                     r.get("result"), r.get("first_grasp"),
                     ", aimed off" if r.get("missed") else "",
                     ", corrected" if r.get("corrected") else "", r["success"])
    return out


def _run_sinusoid(cfg: DemoConfig, stack: Stack, bus, sm_bin: Path, sim_ep: str, sm_ep: str,
                  mcap: Path) -> list[DemoEpisode]:
    """Smoke data: per episode reset, then the sinusoid source for episode_s seconds. The
    smoother restarts per episode because the reset teleports the arm home."""
    from tether_schemas import EpisodeStatus, ResetRequest

    rid = cfg.robot_id
    out = []
    for ep in range(cfg.episodes):
        seed = cfg.seed + ep
        st = bus.query("episode_reset", ResetRequest(seed=seed, task=cfg.task), EpisodeStatus,
                       timeout_s=10.0, robot=rid)
        log.info("episode %d/%d seed %d: %s", ep + 1, cfg.episodes, seed, st.instruction)
        if ep == 0:
            _start_recorder(stack, rid, mcap, sim_ep, sm_ep)
        sm = _start_smoother(stack, sm_bin, rid, sim_ep, sm_ep)
        src = stack.python("scripted", "tether_sim.scripted", "--robot-id", rid, "--pattern",
                           "sinusoid", "--duration", str(cfg.timeout_s), "--connect", sim_ep,
                           "--connect", sm_ep)
        t0 = time.monotonic()
        while src.alive and time.monotonic() - t0 < cfg.timeout_s + 10:
            time.sleep(0.25)
        stack.stop(src)
        stack.stop(sm)
        out.append(DemoEpisode(seed, False, time.monotonic() - t0))
    return out
