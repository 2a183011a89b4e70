"""Scripted demonstrations recorded through the real stack (`tether demos`).

Per task: the MuJoCo gateway, the Rust smoother (`--source scripted`), the MCAP recorder and
the scripted chunk source run as separate processes over loopback Zenoh. Each episode: reset
the scene with its seed, (re)start the smoother and the source (a reset teleports the arm home,
and a running smoother would drive it back to its last setpoint), run until the gateway reports
success or the episode times out. The recorder splits episodes on the gateway's episode/status.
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


@dataclass(frozen=True)
class DemoConfig:
    task: str
    episodes: int
    out: Path
    pattern: str = "pick"
    seed: int = 0
    episode_s: float = 20.0      # timeout per episode (sinusoid: its fixed length)
    robot_id: str = "demo0"
    cameras: bool = True

    def __post_init__(self) -> None:
        embodiment_for(self.task)
        if self.pattern not in PATTERNS:
            raise ValueError(f"pattern {self.pattern!r}: expected one of {PATTERNS}")
        if self.episodes < 1 or self.episode_s <= 0:
            raise ValueError("episodes >= 1 and episode_s > 0 required")


@dataclass(frozen=True)
class DemoEpisode:
    seed: int
    success: bool
    duration_s: float


def record_demos(cfg: DemoConfig) -> tuple[Path, list[DemoEpisode]]:
    """Record `cfg.episodes` episodes into one MCAP file; returns it and per-episode results."""
    from tether_bus import Bus, TransportConfig, open_session
    from tether_schemas import EpisodeStatus, ResetRequest

    sm_bin = smoother_binary()
    if not sm_bin.exists():
        raise FileNotFoundError(f"{sm_bin}: build the smoother (cargo build --release)")
    out_dir = Path(cfg.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    mcap = out_dir / f"{cfg.task}-{cfg.pattern}-s{cfg.seed}.mcap"
    rid = cfg.robot_id
    sim_ep, sm_ep = loopback(), loopback()
    results: list[DemoEpisode] = []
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
            # The recorder listens on the smoother's endpoint side: it connects to both.
            rec = None
            for ep in range(cfg.episodes):
                seed = cfg.seed + ep
                st = bus.query("episode_reset", ResetRequest(seed=seed, task=cfg.task),
                               EpisodeStatus, timeout_s=10.0, robot=rid)
                log.info("episode %d/%d seed %d: %s", ep + 1, cfg.episodes, seed, st.instruction)
                if rec is None:
                    # Started after the first reset so the file holds no pre-reset warm-up.
                    rec = stack.python("recorder", "tether_recorder", "--robot-id", rid,
                                       "--out", str(mcap), "--connect", sim_ep, "--connect",
                                       sm_ep)
                    stack.need(rec, "RECORDING", 30)
                sm = stack.start("smoother", [
                    str(sm_bin), "--robot-id", rid, "--source", "scripted",
                    "--execution-horizon", "5", "--d-init", "2", "--connect", sim_ep,
                    "--listen", sm_ep], env={"RUST_LOG": "info"})
                stack.need(sm, "described", 30)
                src_args = ["--robot-id", rid, "--pattern", cfg.pattern, "--connect", sim_ep,
                            "--connect", sm_ep]
                if cfg.pattern == "sinusoid":
                    src_args += ["--duration", str(cfg.episode_s)]
                src = stack.python("scripted", "tether_sim.scripted", *src_args)
                t0 = time.monotonic()
                ok = False
                while time.monotonic() - t0 < cfg.episode_s:
                    st = bus.query("episode_status", None, EpisodeStatus, timeout_s=5.0,
                                   robot=rid)
                    if st.success and cfg.pattern != "sinusoid":
                        ok = True
                        time.sleep(0.5)   # a little settled tail: the end of a demo is data too
                        break
                    if not src.alive:
                        ok = bool(st.success)
                        break
                    time.sleep(0.25)
                dur = time.monotonic() - t0
                stack.stop(src)
                stack.stop(sm)
                results.append(DemoEpisode(seed, ok, dur))
                log.info("episode seed %d: success=%s after %.1f s", seed, ok, dur)
        finally:
            bus.close()
            session.close()
    return mcap, results
