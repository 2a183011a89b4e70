"""Scripted chunk source: publishes ActionChunks on `tether/<robot>/scripted_chunk` for a
smoother run with `--source scripted` (tests, benchmarks, demonstrations; no policy).

    python -m tether_sim.scripted --robot-id r0 --pattern sinusoid --duration 20 \
        --connect tcp/127.0.0.1:7447
    python -m tether_sim.scripted --robot-id r0 --pattern pick --episodes 10 --seed 0 \
        --connect tcp/127.0.0.1:7447 --connect tcp/127.0.0.1:7448

`pick` is the scripted demonstrator (`tether_sim.demonstrator`): per episode it resets the sim
with seed `--seed + i`, plans from the privileged object poses of the reset reply and prints
one JSON line per episode ({"episode", "seed", "task", "success", ...}) on stdout.

Chunks carry step k = the smoother's current policy step (read from `tether/<robot>/status`)
and native waypoints [H, n_joints] at the policy rate that are a function of the absolute
step, so consecutive chunks agree wherever they overlap. Canonical actions are zeros with an
all-false mask: this source knows nothing of the canonical space.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import threading
import time

import numpy as np
from tether_bus import Bus, BusError, TransportConfig, add_transport_args, open_session
from tether_bus.process import stop_on_signals
from tether_schemas import (
    ActionChunk, EmbodimentDescription, EpisodeStatus, JointState, ResetRequest, SmootherStatus,
)
from tether_schemas.tensors import to_tensor

log = logging.getLogger("tether.scripted")
PATTERNS = ("sinusoid", "pick")
MAX_SETTLE_S = 3.0     # s, pick: longer holds only slow the recording down


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m tether_sim.scripted",
                                description=__doc__.split("\n")[0])
    p.add_argument("--robot-id", required=True)
    p.add_argument("--pattern", choices=PATTERNS, default="sinusoid")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--horizon", type=int, default=30, help="chunk length H in policy steps")
    p.add_argument("--every", type=int, default=5, help="publish a chunk every N policy steps")
    p.add_argument("--amplitude", type=float, default=0.25,
                   help="sinusoid amplitude as a fraction of each joint's half range (capped)")
    p.add_argument("--period", type=float, default=4.0, help="sinusoid period in s")
    p.add_argument("--episodes", type=int, default=1,
                   help="pick: episodes to run, each reset with the next seed")
    p.add_argument("--seed", type=int, default=0,
                   help="pick: seed of the first episode (scene and demonstration variety)")
    p.add_argument("--task", default="", help="pick: task to reset with (default: the sim's)")
    p.add_argument("--miss-fraction", type=float, default=0.0, metavar="F",
                   help="pick: in this fraction of episodes aim the first grasp off the "
                        "cube (UR5e 3.2-4.5 cm, ALOHA's right arm 4.5-5.5 cm), then reopen and "
                        "retry (demonstrations of the recovery)")
    p.add_argument("--correct-fraction", type=float, default=0.0, metavar="F",
                   help="pick: in this fraction of episodes end the approach beside the "
                        "grasp point (UR5e: 2-9 cm short of it and up to 4 cm to a side; "
                        "ALOHA's right arm: 1.5-4.5 cm in any direction, no deliberate miss "
                        "or hand-off re-centring with it), then correct above it before the "
                        "descent (demonstrations of arriving before descending)")
    p.add_argument("--recentre-fraction", type=float, default=0.0, metavar="F",
                   help="pick: in this fraction of episodes (not those with a deliberate "
                        "miss) end the descent 1.5-3 cm beside the grasp point, 0.5-2 cm "
                        "above it, then move over low before the close (demonstrations of "
                        "re-centring)")
    p.add_argument("--handoff-recentre-fraction", type=float, default=0.0, metavar="F",
                   help="pick, ALOHA: in this fraction of episodes (not those with a "
                        "deliberate miss) the right arm lowers the cube 1.5-4 cm beside the "
                        "hand-off point, then moves it over, low, before the release "
                        "(demonstrations of arriving before releasing)")
    p.add_argument("--handoff-stall-fraction", type=float, default=0.0, metavar="F",
                   help="pick, ALOHA: in this fraction of episodes (not those with a "
                        "deliberate miss, a corrected approach or a hand-off re-centring) the "
                        "right arm goes home alone after the release and both arms hold "
                        "there 0.2-1.5 s before the left arm starts (demonstrations of the "
                        "left arm going from there)")
    p.add_argument("--settle", type=float, default=0.0, metavar="S",
                   help="pick: hold still at the grasp point S seconds before each close "
                        "(0..%g; default 0)" % MAX_SETTLE_S)
    add_transport_args(p)
    return p.parse_args(argv)


class Sinusoid:
    """q_j(step) = q0_j + A_j sin(2 pi (step - step0) dt / T + phase_j), with A_j small enough
    that the velocity and acceleration stay well inside the joint limits."""

    def __init__(self, desc: EmbodimentDescription, q0: np.ndarray, amplitude: float,
                 period: float) -> None:
        lo = np.array([j.min_position for j in desc.joints])
        hi = np.array([j.max_position for j in desc.joints])
        vmax = np.array([j.max_velocity for j in desc.joints])
        amax = np.array([j.max_acceleration for j in desc.joints])
        w = 2 * math.pi / period
        room = np.minimum(q0 - lo, hi - q0)          # stay inside the limits around q0
        a = np.minimum.reduce([amplitude * (hi - lo) / 2, 0.9 * room, 0.4 * vmax / w,
                               0.4 * amax / w ** 2])
        self.q0, self.a, self.w = q0, np.maximum(a, 0.0), w
        self.phase = np.linspace(0, math.pi / 2, len(q0))
        self.lo, self.hi = lo, hi
        self.step0: int | None = None

    def waypoints(self, k: int, h: int, dt: float) -> np.ndarray:
        if self.step0 is None:
            self.step0 = k
        s = (np.arange(k, k + h) - self.step0)[:, None] * dt
        # Starting at phase 0 relative to each joint's phase keeps q(step0) = q0; the
        # amplitude ramps in over one period so the first motion starts gently from rest.
        ramp = np.clip(s / (2 * math.pi / self.w), 0.0, 1.0)
        ramp = ramp * ramp * (3 - 2 * ramp)
        q = self.q0 + self.a * ramp * (np.sin(self.w * s + self.phase) - np.sin(self.phase))
        return np.clip(q, self.lo, self.hi)


class Source:
    def __init__(self, bus: Bus, robot: str) -> None:
        self.bus, self.robot = bus, robot
        self.state: JointState | None = None
        self.status: SmootherStatus | None = None
        self._lock = threading.Lock()
        bus.subscribe("state", JointState, self._on_state, robot=robot)
        bus.subscribe("status", SmootherStatus, self._on_status, robot=robot)
        self.pub = bus.publisher("scripted_chunk", ActionChunk, robot=robot)

    def _on_state(self, m: JointState) -> None:
        with self._lock:
            self.state = m

    def _on_status(self, m: SmootherStatus) -> None:
        with self._lock:
            self.status = m

    def describe(self, retries: int = 60) -> EmbodimentDescription:
        for attempt in range(retries):
            try:
                return self.bus.query("describe", None, EmbodimentDescription, timeout_s=1.0,
                                      robot=self.robot)
            except BusError as e:
                log.info("describe not answered yet (attempt %d): %s", attempt, e)
                time.sleep(0.5)
        raise TimeoutError(f"no description from tether/{self.robot}/describe")

    def wait_state(self, timeout_s: float = 20.0) -> np.ndarray:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            with self._lock:
                if self.state is not None:
                    return np.array(self.state.position)
            time.sleep(0.02)
        raise TimeoutError("no joint state")

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            m = self.state
        return np.array(m.position), np.array(m.velocity)

    def reset(self, seed: int, task: str) -> EpisodeStatus:
        return self.bus.query("episode_reset", ResetRequest(seed=seed, task=task), EpisodeStatus,
                              timeout_s=5.0, robot=self.robot)

    def episode_status(self) -> EpisodeStatus:
        return self.bus.query("episode_status", None, EpisodeStatus, timeout_s=5.0,
                              robot=self.robot)

    def smoother_step(self, dt: float) -> int | None:
        """The smoother's policy step now: its last status, aged by the time since it was
        stamped (same host, so the stamps are comparable)."""
        with self._lock:
            s = self.status
        if s is None:
            return None
        age = max(0.0, time.time_ns() - s.header.stamp_ns) * 1e-9
        return int(s.policy_step + math.floor(age / dt))

    def publish(self, k: int, wp: np.ndarray, dt: float, model_id: str = "scripted") -> None:
        h = wp.shape[0]
        msg = ActionChunk(step=k, dt=dt, model_id=model_id)
        msg.waypoints.CopyFrom(to_tensor(np.ascontiguousarray(wp, dtype=np.float64)))
        msg.canonical.CopyFrom(to_tensor(np.zeros((h, 80), dtype=np.float32)))
        msg.mask.CopyFrom(to_tensor(np.zeros(80, dtype=bool)))
        self.pub.put(msg)


def run(args: argparse.Namespace, stop: threading.Event) -> int:
    session = open_session(TransportConfig.from_args(args))
    bus = Bus(session, name="scripted", robot_id=args.robot_id)
    try:
        src = Source(bus, args.robot_id)
        desc = src.describe()
        dt = 1.0 / desc.policy_rate_hz
        q0 = src.wait_state()
        if args.pattern == "pick":
            return run_demonstrations(args, src, desc, stop)
        pattern = Sinusoid(desc, q0, args.amplitude, args.period)
        t_end = None if args.duration is None else time.monotonic() + args.duration
        sent = 0
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            k = src.smoother_step(dt)
            if k is None:
                time.sleep(0.05)     # smoother not up yet
                continue
            src.publish(k, pattern.waypoints(k, args.horizon, dt), dt)
            sent += 1
            if sent % 50 == 1:
                log.info("chunk %d at step %d", sent, k)
            stop.wait(args.every * dt)
        log.info("published %d chunks", sent)
        return 0
    finally:
        bus.close()


def wait_at(src: Source, q: np.ndarray, stop: threading.Event, tol: float = 0.02,
            timeout_s: float = 5.0) -> bool:
    """Wait until the measured joints are within tol of q (a reset teleports the robot to
    home: it must already be there, or the commanded arm would jump back)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not stop.is_set():
        if np.abs(src.joint_state()[0] - q).max() < tol:
            return True
        stop.wait(0.05)
    return False


def run_demonstrations(args: argparse.Namespace, src: Source, desc: EmbodimentDescription,
                       stop: threading.Event) -> int:
    # Imported here: the sinusoid needs no MuJoCo scene, the demonstrator builds one for IK.
    from tether_sim import demonstrator as demo
    from tether_sim.ik import IkError, Kinematics

    planner = demo.PLANNERS.get((desc.platform, args.pattern))
    if planner is None:
        log.error("no %s demonstrator for %s", args.pattern, desc.platform)
        return 2
    retry = demo.RETRY_PLANNERS.get((desc.platform, args.pattern))
    if not 0.0 <= args.miss_fraction <= 1.0:
        log.error("--miss-fraction %s: expected 0..1", args.miss_fraction)
        return 2
    if not 0.0 <= args.settle <= MAX_SETTLE_S:
        log.error("--settle %s: expected 0..%g s", args.settle, MAX_SETTLE_S)
        return 2
    if args.miss_fraction > 0 and retry is None:
        log.error("--miss-fraction: no retry demonstrator for %s", desc.platform)
        return 2
    if not 0.0 <= args.correct_fraction <= 1.0:
        log.error("--correct-fraction %s: expected 0..1", args.correct_fraction)
        return 2
    if args.correct_fraction > 0 and (desc.platform, args.pattern) not in \
            demo.CORRECTING | demo.APPROACH_CORRECTING:
        log.error("--correct-fraction: no correcting demonstrator for %s", desc.platform)
        return 2
    if not 0.0 <= args.recentre_fraction <= 1.0:
        log.error("--recentre-fraction %s: expected 0..1", args.recentre_fraction)
        return 2
    if args.recentre_fraction > 0 and (desc.platform, args.pattern) not in demo.CORRECTING:
        log.error("--recentre-fraction: no re-centring demonstrator for %s", desc.platform)
        return 2
    if not 0.0 <= args.handoff_recentre_fraction <= 1.0:
        log.error("--handoff-recentre-fraction %s: expected 0..1",
                  args.handoff_recentre_fraction)
        return 2
    if args.handoff_recentre_fraction > 0 and \
            (desc.platform, args.pattern) not in demo.HANDOFF_RECENTRING:
        log.error("--handoff-recentre-fraction: no hand-off demonstrator for %s",
                  desc.platform)
        return 2
    if not 0.0 <= args.handoff_stall_fraction <= 1.0:
        log.error("--handoff-stall-fraction %s: expected 0..1", args.handoff_stall_fraction)
        return 2
    if args.handoff_stall_fraction > 0 and \
            (desc.platform, args.pattern) not in demo.HANDOFF_RECENTRING:
        log.error("--handoff-stall-fraction: no hand-off demonstrator for %s", desc.platform)
        return 2
    kin = Kinematics(desc)
    home = kin.scene.home
    for i in range(args.episodes):
        if stop.is_set():
            break
        seed = args.seed + i
        if not wait_at(src, home, stop):
            log.warning("episode %d: the arm is not home; resetting anyway", i)
        status = src.reset(seed, args.task)
        stop.wait(0.3)    # the objects settle on the table after the teleport
        t0 = time.monotonic()
        q0 = src.joint_state()[0]
        rng = np.random.default_rng(seed)
        # Its own generator: runs without misses plan exactly as before.
        miss_rng = np.random.default_rng([seed, 1])
        miss = miss_rng if miss_rng.random() < args.miss_fraction else None
        correct_rng = np.random.default_rng([seed, 2])
        correct = correct_rng if correct_rng.random() < args.correct_fraction else None
        recentre_rng = np.random.default_rng([seed, 3])
        recentre = (recentre_rng if miss is None
                    and recentre_rng.random() < args.recentre_fraction else None)
        handoff_rng = np.random.default_rng([seed, 4])
        # ALOHA's corrected approach marks its own perturbation (the pick's start): not with a
        # miss, nor a hand-off re-centring, whose perturbation would run past the correction.
        alone = (desc.platform, args.pattern) in demo.APPROACH_CORRECTING
        if alone and miss is not None:
            correct = None
        # A stall's perturbation runs past the others' lessons: drawn only without them.
        stall_rng = np.random.default_rng([seed, 5])
        stall = (stall_rng if miss is None and correct is None
                 and stall_rng.random() < args.handoff_stall_fraction else None)
        handoff = (handoff_rng if miss is None and (correct is None or not alone)
                   and stall is None
                   and handoff_rng.random() < args.handoff_recentre_fraction else None)
        extra = {**({} if miss is None else {"miss": miss}),
                 **({} if stall is None else {"stall": stall}),
                 **({} if correct is None else {"correct": correct}),
                 **({} if recentre is None else {"recentre": recentre}),
                 **({} if handoff is None else {"handoff_recentre": handoff})}
        try:
            plan = planner(desc, kin, status, q0, rng, settle_s=args.settle, **extra)
        except (demo.DemoError, IkError) as e:
            log.error("episode %d (seed %d): no plan: %s", i, seed, e)
            print(json.dumps({"episode": i, "seed": seed, "task": status.task,
                              "success": False, "result": "no_plan"}), flush=True)
            continue
        log.info("episode %d (seed %d): %s; plan of %d waypoints (%.1f s), gates %s", i, seed,
                 status.instruction, len(plan.waypoints), len(plan.waypoints) * plan_dt(desc),
                 [g for g, _ in plan.gates])
        result, q_hold = demo.execute(plan, src, desc, kin, horizon=args.horizon,
                                      every=args.every, stop=stop)
        first = result
        if miss is not None and result == "done":
            # The aimed-off grasp held the cube after all (an edge pinch): the episode would
            # teach a grasp off the cube, so it is abandoned and reported unsuccessful.
            log.info("episode %d: the deliberate miss held the cube; abandoned", i)
            result = "empty"
        elif result == "empty" and retry is not None:
            try:
                plan = retry(desc, kin, src.episode_status(), q_hold, rng,
                             settle_s=args.settle)
            except (demo.DemoError, IkError) as e:
                log.error("episode %d (seed %d): no retry plan: %s", i, seed, e)
            else:
                log.info("episode %d: grasp closed on nothing; retrying", i)
                result, q_hold = demo.execute(plan, src, desc, kin, horizon=args.horizon,
                                              every=args.every, stop=stop)
        if result == "empty":
            demo.execute(demo.plan_recovery(desc, kin, q_hold), src, desc, kin,
                         horizon=args.horizon, every=args.every, stop=stop)
        wait_at(src, home, stop)
        final = src.episode_status()
        print(json.dumps({"episode": i, "seed": seed, "task": final.task,
                          "instruction": final.instruction, "success": final.success,
                          "result": result, "first_grasp": first,
                          "missed": miss is not None, "corrected": correct is not None,
                          "recentred": recentre is not None,
                          "handoff_recentred": handoff is not None,
                          "handoff_stalled": stall is not None,
                          "duration_s": round(time.monotonic() - t0, 2)}),
              flush=True)
        log.info("episode %d (seed %d): %s, success %s", i, seed, result, final.success)
    return 0


def plan_dt(desc: EmbodimentDescription) -> float:
    return 1.0 / desc.policy_rate_hz


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    stop = stop_on_signals(log)
    try:
        return run(args, stop)
    except TimeoutError as e:
        log.error("%s", e)
        return 1


if __name__ == "__main__":
    sys.exit(main())
