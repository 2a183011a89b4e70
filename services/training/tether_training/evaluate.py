"""Closed-loop evaluation of a checkpoint through the full distributed stack (`tether eval`,
`tether bench closed-loop`).

Processes over loopback Zenoh: MuJoCo gateway, VLM encoder, action expert (the checkpoint),
optionally the link emulator between the smoother and the policy, and the Rust smoother with
`--source policy`. The smoother takes the instruction on its command line only, so it is
restarted for every episode (which also re-anchors it at the reset pose: a reset teleports
the arm home); so is the link emulator, so that each episode's link report is its own. The
VLM encoder and the expert start once (`EvalStack`) and serve every episode. Per episode:
reset with a seed, start the link and the smoother with the wording and method, poll
episode/status until success or the timeout. Reported per task and per wording kind (the
recorded instruction, seen training paraphrases, held-out paraphrases): success rate with a
95 % Wilson interval, and time to success.

Every process gets a Zenoh config with multicast and gossip off: with gossip a smoother
learns the expert's own locator through the link and can connect around it.
"""

from __future__ import annotations

import json
import logging
import math
import random
import statistics
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tether_expert.anchor import axes_yaw

from tether_training.demos import embodiment_for
from tether_training.eval_table import format_table  # noqa: F401 (the CLI's import)
from tether_training.eval_table import wilson_interval
from tether_training.host_cpu import OtherCpu
from tether_training.paraphrase import held_out_wordings, training_wordings
from tether_training.procs import Stack, loopback, smoother_binary

log = logging.getLogger("tether.training.eval")

KINDS = ("original", "seen", "held_out")
METHODS = ("sync", "naive", "hard", "rtc_vjp", "rtc_identity")
ZENOH_CONFIG = "{ scouting: { multicast: { enabled: false }, gossip: { enabled: false } } }\n"


@dataclass(frozen=True)
class EvalConfig:
    checkpoint: Path
    tasks: tuple[str, ...]
    episodes: int = 5               # per task and wording kind
    seed: int = 1000                # seeds disjoint from the demonstrations' 0.. by default
    timeout_s: float = 30.0
    kinds: tuple[str, ...] = KINDS
    link_profile: str = ""          # "" = direct; else a linkemu profile (wifi-good, ...)
    link_rtt_ms: float | None = None  # a round trip through the link (LinkSpec.rtt_ms): the
                                      # profile's delay replaced; with no profile, "none"'s
    method: str = "rtc_identity"
    model_id: str = "tiny"
    robot_id: str = "eval0"
    log_dir: Path = Path("runs/eval-logs")
    execution_horizon: int = 10
    d_init: int = 3
    camera_rate_hz: float = 30.0    # the gateway's default
    traces: bool = False            # per episode <name>-trace.json and <name>.png in log_dir
    noise_scale: float | None = None  # the action expert's --noise-scale (None: checkpoint's)
    action_mode: str | None = None    # the action expert's --action-mode (None: checkpoint's)
    target_hold_chunks: int = 3       # the action expert's --target-hold-chunks (0: off)
    flow_steps: int | None = None     # the action expert's --steps (None: checkpoint's)

    def __post_init__(self) -> None:
        for t in self.tasks:
            embodiment_for(t)
        bad = [k for k in self.kinds if k not in KINDS]
        if bad or not self.kinds:
            raise ValueError(f"kinds {bad}: expected some of {KINDS}")
        if self.episodes < 1 or self.timeout_s <= 0:
            raise ValueError("episodes >= 1 and timeout_s > 0 required")
        if self.method not in METHODS:
            raise ValueError(f"method {self.method!r}: expected one of {METHODS}")
        if self.link_profile:
            from tether_orchestration.linkemu import profile

            profile(self.link_profile)   # ValueError naming the profiles (and a near one)
        if self.link_rtt_ms is not None and not (math.isfinite(self.link_rtt_ms)
                                                 and self.link_rtt_ms >= 0):
            raise ValueError(f"link_rtt_ms {self.link_rtt_ms}: a round trip >= 0 ms")
        if self.action_mode not in (None, "joint", "ee"):
            raise ValueError(f"action_mode {self.action_mode!r}: expected joint or ee")
        if self.target_hold_chunks < 0:
            raise ValueError(f"target_hold_chunks {self.target_hold_chunks}: must be >= 0 (0: off)")
        if self.flow_steps is not None and self.flow_steps < 1:
            raise ValueError(f"flow_steps {self.flow_steps}: must be >= 1 (Euler steps)")
        if self.noise_scale is not None:
            from tether_expert.sampling import valid_noise_scale

            if not valid_noise_scale(self.noise_scale):
                raise ValueError(f"noise_scale {self.noise_scale}: must be finite and >= 0")


@dataclass(frozen=True)
class LinkSpec:
    """The link emulator between the smoother and the policy (one per episode).
    `rtt_ms` overrides the profile's delay with a ROUND TRIP: each direction gets rtt/2,
    with uniform jitter of +- `jitter_frac` of that half."""
    profile: str = "none"
    rtt_ms: float | None = None
    jitter_frac: float = 0.1
    seed: int = 1

    def argv(self) -> list[str]:
        a = ["--profile", self.profile, "--seed", str(self.seed)]
        if self.rtt_ms is not None:
            one_way = self.rtt_ms / 2.0
            a += ["--delay-ms", f"{one_way:g}", "--jitter-ms", f"{one_way * self.jitter_frac:g}"]
        return a


@dataclass
class EpisodeResult:
    task: str
    kind: str
    instruction: str
    seed: int
    success: bool
    time_to_success_s: float | None
    method: str = "rtc_identity"                  # the smoother's --method
    rtt_ms: float | None = None                   # injected round trip (None: no override)
    # what the smoother published (tether/<robot>/status), last status of the episode
    chunks_received: int = 0
    stale_chunks: int = 0
    limit_violations: int = 0
    measured_delay_steps_p50: float | None = None  # one sample per answer (last_delay_steps)
    # the link emulator's own report: requests up, answers down
    link_up_bytes: int | None = None
    link_one_way_ms_p50: float | None = None
    # progress short of success (privileged sim state, polled with episode/status): the
    # closest any gripper came to the named object, and how high that object got lifted
    min_target_distance_m: float | None = None
    target_lift_m: float | None = None
    # where the gripper first closed (Progress): its horizontal distance to the named object
    # and which cube was nearest, which tells a wrong-cube grasp from an imprecise one
    first_close_named_m: float | None = None
    first_close_nearest: str | None = None
    # how fast that tool was moving then (over the poll before): a grasp that closes while
    # the arm still converges on the cube closes short of it (docs/training-history-14-28.md)
    first_close_speed_m_s: float | None = None
    # that tool's horizontal miss split along the line from where it started to the target
    # (positive: past the target, negative: short of it) and across it (signed, positive to
    # the left of the travel): a policy that is unsure where the target is shrinks its reach
    # and stops short, one that picks the wrong place misses across (Progress)
    first_close_along_m: float | None = None
    first_close_across_m: float | None = None
    # that tool's yaw against the named object's faces (0-45 deg, a cube's quarter-turn
    # symmetry), from its turn since the episode's start: the demonstrator turns the wrist to
    # within 5 deg of it, and a gripper that closes 30-45 deg off presses on the cube's edges
    # (session 41: the shipped ALOHA policy's failed first closes a median 31 deg off)
    first_close_yaw_off_deg: float | None = None
    closes: int = 0                               # gripper closes, all arms together
    # closes after each arm's first, summed (Progress.closes_by_arm): a retry makes it 1+.
    # Not `closes - 1`: ALOHA's hand-off closes each arm once, so a clean transfer has 2.
    regrasps: int = 0
    # the arms (kinematics' indices) that held the target aloft (Progress.lifted_by): on
    # ALOHA's transfer both do, so a lift by the reaching arm alone is a failed hand-off
    lifted_by: tuple[int, ...] = ()
    target: str | None = None                     # the named object (the reset's instruction)
    # with traces, for a policy with a target input: the VLM target the expert was served
    # before the first close, against the named object (`served_target`)
    served_target_chunks: int | None = None
    served_target_error_first_m: float | None = None
    served_target_error_m: float | None = None    # median
    served_target_along_m: float | None = None    # median, along the tool's travel
    served_target_yaw_deg: float | None = None    # median yaw error (0-45 deg)
    # cores' worth of CPU the host spent outside the stack's processes during the episode
    # (host_cpu.OtherCpu): results move with it (Cell.summary), so every episode says it
    other_cpu_cores: float | None = None


LIFTED_M = 0.03      # a target raised this much off its start has been grasped
CLOSED_FRACTION = 0.1  # a gripper this fraction of its range below its start has closed
REOPENED_FRACTION = 0.05  # ... and has opened again once back within this fraction of it
ON_TARGET_M = 0.03   # a first close this near (horizontally) the named object is "on" it
BUSY_HOST_CORES = 0.25  # an episode with more CPU than this spent beside it gets a warning
HELD_M = 0.05        # a closed tool this near a lifted target holds it (ALOHA's holding arm
                     # measured 0.5-4.1 cm from the cube's centre, the other 10-29 cm)


def target_object(status):
    """The object the status's instruction names, else None."""
    from tether_training.dataset import named_object

    return named_object(status.instruction, status.objects)


def tool_yaw(rot: np.ndarray) -> float:
    """Yaw (rad) of a tool frame about the base z axis, modulo a quarter turn
    (`tether_expert.anchor.axes_yaw`). Not its x axis alone: ALOHA's points straight down at
    a grasp, and its yaw there read a demonstrated grasp as 29-39 deg off the faces (sessions
    40-41's measure until this)."""
    return axes_yaw(rot[:, 0], rot[:, 1])


class Progress:
    """Closest gripper-to-target distance, target lift, and where a gripper first closed
    (horizontal distance to the target, nearest cube) over one episode."""

    def __init__(self, kin, instruction_status) -> None:
        self.kin = kin
        t = target_object(instruction_status)
        self.name = t.name if t is not None else None
        self.z0 = t.pose.translation.z if t is not None else None
        self.d_min: float | None = None
        self.lift = 0.0
        self._g0: dict[int, float] = {}
        self.first_close_named_m: float | None = None
        self.first_close_nearest: str | None = None
        self.first_close_speed_m_s: float | None = None
        self.first_close_along_m: float | None = None
        self.first_close_across_m: float | None = None
        self.first_close_yaw_off_deg: float | None = None
        self._closing: int | None = None           # the arm of the first close
        self.first_close_t: float | None = None    # the poll's time (update's clock)
        self.closes_by_arm: dict[int, int] = {}
        self._closed: dict[int, bool] = {}
        self.lifted_by: set[int] = set()         # arms that held the target aloft
        self._last: tuple[float, dict[int, np.ndarray]] | None = None  # previous poll's tools
        self.tool0: dict[int, np.ndarray] = {}   # each tool where the episode started
        self.yaw0: dict[int, float] = {}         # and its yaw (tool_yaw) then

    def update(self, status, q, t: float | None = None) -> None:
        """One status poll; `t` is its time in seconds (default: now)."""
        now = time.monotonic() if t is None else t
        obj = next((o for o in status.objects if o.name == self.name), None)
        if obj is None:
            return
        p = np.array([obj.pose.translation.x, obj.pose.translation.y, obj.pose.translation.z])
        self.lift = max(self.lift, float(p[2] - self.z0))
        if q is None or self.kin is None:
            return
        poses = {i: self.kin.fk(i, q) for i in self.kin.arms}
        tools = {i: pose[0] for i, pose in poses.items()}
        for i, (xyz, rot) in poses.items():
            self.tool0.setdefault(i, xyz)
            self.yaw0.setdefault(i, tool_yaw(rot))
        d = min(float(np.linalg.norm(t - p)) for t in tools.values())
        self.d_min = d if self.d_min is None else min(self.d_min, d)
        if self.first_close_nearest is None:
            self._first_close(status, q, tools, p, now)
            if self.first_close_nearest is not None:
                self._yaw_off(obj, poses)
        self._count_closes(q)
        if p[2] - self.z0 >= LIFTED_M:
            self.lifted_by.update(i for i, xyz in tools.items()
                                  if self._closed.get(i) and np.linalg.norm(xyz - p) <= HELD_M)
        self._last = (now, tools)

    def _count_closes(self, q) -> None:
        """Closes of any gripper, with hysteresis: closed below CLOSED_FRACTION of its range
        under where it started, open again above REOPENED_FRACTION under it."""
        for i, arm in self.kin.arms.items():
            g = float(q[arm.gripper])
            g0 = self._g0.setdefault(i, g)
            span = float(self.kin.upper[arm.gripper] - self.kin.lower[arm.gripper])
            was = self._closed.get(i, False)
            now = g < g0 - CLOSED_FRACTION * span if not was else \
                g < g0 - REOPENED_FRACTION * span
            if now and not was:
                self.closes_by_arm[i] = self.closes_by_arm.get(i, 0) + 1
            self._closed[i] = now

    @property
    def closes(self) -> int:
        """Gripper closes, all arms together."""
        return sum(self.closes_by_arm.values())

    @property
    def regrasps(self) -> int:
        """Closes after each arm's first (EpisodeResult.regrasps)."""
        return sum(n - 1 for n in self.closes_by_arm.values())

    def _split_miss(self, arm: int, xy: np.ndarray, target_xy: np.ndarray) -> None:
        """The miss `xy - target` along and across the travel from the tool's start to the
        target; none when the tool started within a centimetre of it (no direction)."""
        travel = target_xy - self.tool0[arm][:2]
        n = float(np.hypot(*travel))
        if n < 0.01:
            return
        u = travel / n
        miss = xy - target_xy
        self.first_close_along_m = float(miss @ u)
        self.first_close_across_m = float(u[0] * miss[1] - u[1] * miss[0])

    def _yaw_off(self, obj, poses) -> None:
        """At the first close: the closing tool's yaw turn since the start against the named
        object's yaw, modulo a quarter turn (`EpisodeResult.first_close_yaw_off_deg`). The
        start is the zero of the demonstrator's grasp yaw (`demonstrator.grasp_yaw`)."""
        from tether_sim.demonstrator import grasp_yaw, quat_yaw

        r, i = obj.pose.rotation, self._closing
        turn = tool_yaw(poses[i][1]) - self.yaw0[i]
        off = grasp_yaw(turn - quat_yaw(r.w, r.x, r.y, r.z))
        self.first_close_yaw_off_deg = float(np.degrees(abs(off)))

    def _first_close(self, status, q, tools, target, now: float) -> None:
        """At the first poll where some gripper is CLOSED_FRACTION of its range below where
        it started: that tool's horizontal distance to the target, the nearest cube, and the
        tool's speed since the poll before."""
        for i, arm in self.kin.arms.items():
            g = float(q[arm.gripper])
            g0 = self._g0.setdefault(i, g)
            span = float(self.kin.upper[arm.gripper] - self.kin.lower[arm.gripper])
            if g < g0 - CLOSED_FRACTION * span:
                xy = tools[i][:2]
                cubes = {o.name: np.hypot(o.pose.translation.x - xy[0],
                                          o.pose.translation.y - xy[1])
                         for o in status.objects if o.name.endswith("_cube")}
                self.first_close_named_m = float(np.hypot(*(target[:2] - xy)))
                self.first_close_t = now
                self._closing = i
                self.first_close_nearest = min(cubes, key=cubes.get) if cubes else ""
                self._split_miss(i, xy, target[:2])
                if self._last is not None and now > self._last[0]:
                    step = np.linalg.norm(tools[i] - self._last[1][i])
                    self.first_close_speed_m_s = float(step / (now - self._last[0]))
                return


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
        dists = [r.min_target_distance_m for r in self.results
                 if r.min_target_distance_m is not None]
        closes = [r for r in self.results if r.first_close_named_m is not None]
        speeds = [r.first_close_speed_m_s for r in closes if r.first_close_speed_m_s is not None]
        along = [r.first_close_along_m for r in closes if r.first_close_along_m is not None]
        across = [abs(r.first_close_across_m) for r in closes
                  if r.first_close_across_m is not None]
        yaw_off = [r.first_close_yaw_off_deg for r in closes
                   if r.first_close_yaw_off_deg is not None]
        return {"task": self.task, "wording": self.kind, "episodes": n, "successes": k,
                "rate": k / n if n else 0.0, "ci95": [round(lo, 4), round(hi, 4)],
                "time_to_success_s_median": times[len(times) // 2] if times else None,
                "lifted": sum((r.target_lift_m or 0.0) >= LIFTED_M for r in self.results),
                "min_target_distance_m_median":
                    round(statistics.median(dists), 4) if dists else None,
                # the first grasp: how many closed at all, how many on the named object
                # (within ON_TARGET_M), and how many nearest to it of all the cubes
                "closed": len(closes),
                "first_close_on_named": sum(r.first_close_named_m <= ON_TARGET_M
                                            for r in closes),
                "first_close_nearest_named": sum(r.first_close_nearest == r.target
                                                 for r in closes),
                "first_close_named_m_median": round(statistics.median(
                    r.first_close_named_m for r in closes), 4) if closes else None,
                "first_close_speed_m_s_median": round(statistics.median(speeds), 4)
                if speeds else None,
                # the miss split (EpisodeResult): median along (signed; < 0 is short of it)
                # and median |across|
                "first_close_along_m_median": round(statistics.median(along), 4)
                if along else None,
                "first_close_across_abs_m_median": round(statistics.median(across), 4)
                if across else None,
                # and how far the closing tool's yaw was from the object's faces (0-45 deg)
                "first_close_yaw_off_deg_median": round(statistics.median(yaw_off), 1)
                if yaw_off else None,
                # episodes that closed a gripper again after opening it (a retry, or a
                # normal release and a stray close), and how many of those succeeded
                # the VLM target the expert was served, where logged (traces)
                "served_target_error_m_median": _median(
                    [r.served_target_error_m for r in self.results]),
                "served_target_along_m_median": _median(
                    [r.served_target_along_m for r in self.results]),
                "served_target_yaw_deg_median": _median(
                    [r.served_target_yaw_deg for r in self.results]),
                "regrasped": sum(r.regrasps >= 1 for r in self.results),
                "regrasped_successes": sum(r.regrasps >= 1 and r.success for r in self.results),
                # per arm, the episodes in which it held the target aloft
                "lifted_by_arm": {str(a): sum(a in r.lifted_by for r in self.results)
                                  for a in sorted({a for r in self.results
                                                   for a in r.lifted_by})},
                # how the stack ran: the same weights scored 3/8 with slow inference (a
                # build beside the evaluation; the arm ran out of chunk and held) and 0/8 on
                # an idle host (session 27), so every result says how fast chunks came
                "chunks_received_mean": round(statistics.mean(
                    r.chunks_received for r in self.results), 1) if n else None,
                "measured_delay_steps_median": _median(
                    [r.measured_delay_steps_p50 for r in self.results]),
                "stale_chunks": sum(r.stale_chunks for r in self.results),
                "limit_violations": sum(r.limit_violations for r in self.results),
                # the most CPU any episode of the cell had running beside it (host_cpu)
                "other_cpu_cores_max": _max([r.other_cpu_cores for r in self.results])}


def _max(vals: list[float | None]) -> float | None:
    v = [x for x in vals if x is not None]
    return round(max(v), 2) if v else None


def _median(vals: list[float | None]) -> float | None:
    v = [x for x in vals if x is not None]
    return round(statistics.median(v), 4) if v else None


def _round(v: float | None) -> float | None:
    return None if v is None else round(v, 4)


def pick_wording(instruction: str, kind: str, rng: random.Random) -> str:
    if kind == "original":
        return instruction
    if kind == "seen":
        ws = [w for w in training_wordings(instruction) if w != instruction]
    else:
        ws = held_out_wordings(instruction)
    return rng.choice(ws) if ws else instruction


class StatusWatch:
    """Keeps the smoother's last SmootherStatus and one measured delay per answer (when
    chunks_received grew by exactly one between two statuses)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.last = None
        self.delays: list[float] = []

    def chunks(self) -> int:
        with self.lock:
            return int(self.last.chunks_received) if self.last is not None else 0

    def __call__(self, st) -> None:
        with self.lock:
            if self.last is not None and st.chunks_received - self.last.chunks_received == 1:
                self.delays.append(float(st.last_delay_steps))
            self.last = st


class EvalStack:
    """VLM encoder + action expert once for the whole run; a gateway per task (`use_task`);
    per `episode` a fresh link emulator (when asked) and smoother."""

    def __init__(self, cfg: EvalConfig) -> None:
        self.cfg = cfg
        self.log_dir = Path(cfg.log_dir)
        self.sm_bin = smoother_binary()
        self.stack = Stack(self.log_dir)
        self.zenoh_config = self.log_dir / "zenoh.json5"
        self.policy_ep = ""
        self.task = ""
        self.sim = self.sim_ep = self.session = self.bus = None
        self.kin = None
        self._q = None       # the gateway's latest joint positions (for Progress)
        self._trace = None   # the running episode's EpisodeTrace (cfg.traces)
        self._early = None   # (task, proc, endpoint): the first gateway, started early
        # traces: the expert's per-chunk log of the VLM target it sampled with
        self.target_log = self.log_dir / "served-targets.jsonl" if cfg.traces else None

    def __enter__(self) -> "EvalStack":
        if not self.sm_bin.exists():
            raise FileNotFoundError(f"{self.sm_bin}: build the smoother (cargo build --release)")
        if not (Path(self.cfg.checkpoint) / "config.json").exists():
            raise FileNotFoundError(f"{self.cfg.checkpoint}: not a checkpoint (no config.json)")
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.zenoh_config.write_text(ZENOH_CONFIG)
        if self.target_log is not None:
            self.target_log.unlink(missing_ok=True)   # an earlier run's lines
        try:
            if self.cfg.tasks:   # the first gateway starts while the policy loads
                self._early = (self.cfg.tasks[0], *self._spawn_gateway(self.cfg.tasks[0]))
            self._start_policy()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.stop_gateway()
        self.stack.close()

    def _py(self, name: str, module: str, *args: str):
        return self.stack.python(name, module, *args, "--config", str(self.zenoh_config))

    def _session(self, endpoint: str):
        from tether_bus import TransportConfig, open_session

        return open_session(TransportConfig(mode="peer", connect=(endpoint,),
                                            config_file=str(self.zenoh_config)))

    def _start_policy(self) -> None:
        """VLM encoder + action expert; the smoother (or a link) connects to `policy_ep`."""
        cfg, ck = self.cfg, str(self.cfg.checkpoint)
        vlm_ep, self.policy_ep = loopback(), loopback()
        vlm = self._py("vlm_encoder", "tether_vlm", "--model", cfg.model_id, "--checkpoint", ck,
                       "--threads", "1", "--listen", vlm_ep)
        self.stack.need(vlm, "ready", 120)
        exp = self._py("action_expert", "tether_expert", "--model", cfg.model_id,
                       "--checkpoint", ck, "--vlm-model", cfg.model_id, "--threads", "1",
                       *(["--noise-scale", f"{cfg.noise_scale:g}"]
                         if cfg.noise_scale is not None else []),
                       *(["--action-mode", cfg.action_mode] if cfg.action_mode else []),
                       *(["--target-log", str(self.target_log)] if self.target_log else []),
                       "--target-hold-chunks", str(cfg.target_hold_chunks),
                       *(["--steps", str(cfg.flow_steps)] if cfg.flow_steps else []),
                       "--connect", vlm_ep, "--listen", self.policy_ep)
        self.stack.need(exp, "ready", 120)

    def _spawn_gateway(self, task: str):
        cfg, ep = self.cfg, loopback()
        proc = self._py(f"sim-{task}", "tether_sim", "--robot-id", cfg.robot_id, "--embodiment",
                        embodiment_for(task), "--task", task, "--seed", str(cfg.seed),
                        "--camera-rate", f"{cfg.camera_rate_hz:g}", "--listen", ep)
        return proc, ep

    def use_task(self, task: str) -> None:
        """The gateway for `task` (the previous task's gateway is stopped)."""
        from tether_bus import Bus
        from tether_schemas import JointState

        if task == self.task:
            return
        self.stop_gateway()
        early, self._early = self._early, None
        if early is not None and early[0] == task and early[1].alive:
            self.sim, self.sim_ep = early[1], early[2]
        else:
            if early is not None:
                self.stack.stop(early[1])
            self.sim, self.sim_ep = self._spawn_gateway(task)
        self.stack.need(self.sim, "ready", 90)
        cfg = self.cfg
        self.session = self._session(self.sim_ep)
        self.bus = Bus(self.session, name="eval", robot_id=cfg.robot_id)
        self.task = task
        self.kin, self._q = self._kinematics(), None
        self.bus.subscribe("state", JointState, self._on_state, robot=cfg.robot_id)

    def _on_state(self, m) -> None:
        self._q = np.asarray(m.position, float)
        trace = self._trace
        if trace is not None:
            trace.on_state(self._q)

    def _pids(self) -> list[int]:
        """The stack's live processes (gateway, encoder, expert, link, smoother)."""
        return [p.popen.pid for p in self.stack.procs if p.alive]

    def _kinematics(self):
        """The sim's own FK for progress metrics; None where it has none (no metric)."""
        from tether_schemas import EmbodimentDescription

        try:
            from tether_sim.ik import Kinematics

            desc = self.bus.query("describe", None, EmbodimentDescription, timeout_s=10.0,
                                  robot=self.cfg.robot_id)
            return Kinematics(desc)
        except Exception as e:  # progress is optional; success is what counts
            log.warning("no kinematics for progress metrics: %s", e)
            return None

    def stop_gateway(self) -> None:
        """Stop the current gateway (the next episode starts its task's gateway again)."""
        if self.bus is not None:
            self.bus.close()
            self.session.close()
        if self.sim is not None:
            self.stack.stop(self.sim)
        self.sim = self.sim_ep = self.session = self.bus = None
        self.task = ""

    def _start_link(self, name: str, link: LinkSpec):
        report = self.log_dir / f"{name}.json"
        report.unlink(missing_ok=True)
        port = loopback().rsplit(":", 1)[1]
        proc = self.stack.python(name, "tether_orchestration.linkemu", "--listen",
                                 f"127.0.0.1:{port}", "--forward",
                                 self.policy_ep.removeprefix("tcp/"), *link.argv(),
                                 "--report", str(report))
        self.stack.need(proc, "link ready", 30)
        return proc, f"tcp/127.0.0.1:{port}", report

    def episode(self, task: str, seed: int, *, kind: str = "original", method: str | None = None,
                link: LinkSpec | None = None, rng: random.Random | None = None,
                tag: str | None = None, timeout_s: float | None = None,
                until_chunks: int | None = None) -> EpisodeResult:
        """Reset to `seed`, run the smoother (through `link` when given) until success, the
        timeout (default cfg.timeout_s) or, with `until_chunks`, that many chunks received.
        `tag` names the logs (default: the wording kind)."""
        from tether_bus import Bus
        from tether_schemas import EpisodeStatus, ResetRequest, SmootherStatus

        cfg, rid = self.cfg, self.cfg.robot_id
        method = method or cfg.method
        self.use_task(task)
        bus = self.bus
        st = bus.query("episode_reset", ResetRequest(seed=seed, task=task), EpisodeStatus,
                       timeout_s=10.0, robot=rid)
        wording = pick_wording(st.instruction, kind, rng or random.Random(seed))
        progress = Progress(self.kin, st)
        name = f"{task}-{tag or kind}-{seed}"
        trace = None
        link_proc = report = None
        watch, sm_session, sm_bus, sm = StatusWatch(), None, None, None
        ok, tts = False, None
        cpu, other_cpu = None, None
        try:
            policy_ep = self.policy_ep
            if link is not None:
                link_proc, policy_ep, report = self._start_link(f"link-{name}", link)
            sm_ep = loopback()
            # One log per episode: the smoother's log is the record of what the policy did.
            sm = self.stack.start(f"smoother-{name}", [
                str(self.sm_bin), "--robot-id", rid, "--source", "policy", "--model",
                cfg.model_id, "--method", method, "--execution-horizon",
                str(cfg.execution_horizon), "--d-init", str(cfg.d_init),
                "--policy-timeout-ms", "2000", "--instruction", wording, "--connect",
                self.sim_ep, "--connect", policy_ep, "--listen", sm_ep, "--config",
                str(self.zenoh_config)], env={"RUST_LOG": "info"})
            self.stack.need(sm, "described", 30)
            t0, w0 = time.monotonic(), time.time()
            cpu = OtherCpu(self._pids)
            cpu.start()
            if cfg.traces and tag != "warmup":
                from tether_training.trace import EpisodeTrace

                trace = EpisodeTrace(self.kin, st, asked=wording)   # clock: the smoother's
            self._trace = trace
            sm_session = self._session(sm_ep)
            sm_bus = Bus(sm_session, name="eval-status", robot_id=rid)
            sm_bus.subscribe("status", SmootherStatus, watch, robot=rid)
            while time.monotonic() - t0 < (timeout_s or cfg.timeout_s):
                if until_chunks is not None and watch.chunks() >= until_chunks:
                    break
                s = bus.query("episode_status", None, EpisodeStatus, timeout_s=5.0, robot=rid)
                progress.update(s, self._q)
                if trace is not None:
                    trace.on_status(s)
                if s.success:
                    ok, tts = True, time.monotonic() - t0
                    break
                if not sm.alive:
                    log.warning("smoother exited during the episode: %s", sm.text()[-1000:])
                    break
                time.sleep(0.25)
        finally:
            self._trace = None
            w1 = time.time()
            if cpu is not None:
                other_cpu = cpu.stop()   # before the smoother and the link stop
            if sm_bus is not None:
                sm_bus.close()
                sm_session.close()
            if sm is not None:
                self.stack.stop(sm)
            if link_proc is not None:
                self.stack.stop(link_proc)   # writes its report on SIGTERM
        r = EpisodeResult(task, kind, wording, seed, ok, tts, method=method,
                          rtt_ms=link.rtt_ms if link is not None else None,
                          min_target_distance_m=_round(progress.d_min),
                          target_lift_m=round(progress.lift, 4),
                          first_close_named_m=_round(progress.first_close_named_m),
                          first_close_nearest=progress.first_close_nearest,
                          first_close_speed_m_s=_round(progress.first_close_speed_m_s),
                          first_close_along_m=_round(progress.first_close_along_m),
                          first_close_across_m=_round(progress.first_close_across_m),
                          first_close_yaw_off_deg=None if progress.first_close_yaw_off_deg
                          is None else round(progress.first_close_yaw_off_deg, 1),
                          closes=progress.closes, regrasps=progress.regrasps,
                          target=progress.name,
                          lifted_by=tuple(sorted(progress.lifted_by)),
                          other_cpu_cores=None if other_cpu is None else round(other_cpu, 2))
        if self.target_log is not None and trace is not None:
            fc = progress.first_close_t
            self._served_targets(r, st, progress, None if fc is None else w0 + (fc - t0), w0, w1)
        with watch.lock:
            if watch.last is not None:
                r.chunks_received = int(watch.last.chunks_received)
                r.stale_chunks = int(watch.last.stale_chunks)
                r.limit_violations = int(watch.last.limit_violations)
            if watch.delays:
                r.measured_delay_steps_p50 = float(statistics.median(watch.delays))
        if report is not None and report.exists():
            up = json.loads(report.read_text()).get("up", {})
            r.link_up_bytes = int(up.get("bytes", 0))
            r.link_one_way_ms_p50 = up.get("delay_ms_p50")
        log.info("%s seed %d [%s %s] %r: %s (%d chunks)", task, seed, tag or kind, method,
                 wording, f"success after {tts:.1f} s" if ok else "no success",
                 r.chunks_received)
        if other_cpu is not None and other_cpu > BUSY_HOST_CORES and tag != "warmup":
            log.warning("%s seed %d: %.2f cores busy beside the evaluation's processes; "
                        "closed-loop results move with host load (docs/evaluation.md)", task,
                        seed, other_cpu)
        if trace is not None:
            verdict = f"success after {tts:.1f} s" if ok else "no success"
            d = r.min_target_distance_m
            closest = "-" if d is None else f"{100 * d:.1f} cm"
            try:
                png = trace.write(self.log_dir, name,
                                  f"{name}: {wording!r} ({method}): {verdict}, closest "
                                  f"{closest}, lift {100 * (r.target_lift_m or 0):.1f} cm")
                log.info("trace: %s", png)
            except (OSError, ValueError, RuntimeError) as e:   # a plot must not lose the result
                log.warning("trace of %s not written: %s", name, e)
        return r

    def _served_targets(self, r: EpisodeResult, st, progress: Progress,
                        first_close_wall: float | None, w0: float, w1: float) -> None:
        """The episode's served targets against the named object where it started."""
        from tether_training import served_target

        obj = target_object(st)
        if obj is None:
            return
        from tether_sim.demonstrator import quat_yaw

        true_xy = (obj.pose.translation.x, obj.pose.translation.y)
        q = obj.pose.rotation
        # along the travel only for one arm (which arm reaches is the policy's choice)
        tool0 = next(iter(progress.tool0.values())) if len(progress.tool0) == 1 else None
        s = served_target.summarise(
            served_target.read_lines(self.target_log, self.cfg.robot_id, w0, w1), true_xy,
            None if tool0 is None else tool0[:2], first_close_wall,
            quat_yaw(q.w, q.x, q.y, q.z))
        if s is None:
            return
        r.served_target_chunks = s.chunks
        r.served_target_error_first_m = _round(s.error_first_m)
        r.served_target_error_m = _round(s.error_median_m)
        r.served_target_along_m = _round(s.along_median_m)
        r.served_target_yaw_deg = round(s.yaw_median_deg, 1)
        log.info("%s seed %d: served target %.1f cm off at the first chunk, %.1f cm and yaw "
                 "%.0f deg (medians) over %d chunks before the first close", r.task, r.seed,
                 100 * s.error_first_m, 100 * s.error_median_m, s.yaw_median_deg, s.chunks)

    def warm_up(self, task: str, chunks: int = 2, timeout_s: float = 90.0) -> EpisodeResult:
        """One uncounted episode (no link) until the policy has answered `chunks` times. The
        expert's first requests pay lazy imports and allocations (seconds on a loaded host,
        past the smoother's 2 s policy timeout), which would otherwise fall on the first
        counted episode."""
        r = self.episode(task, self.cfg.seed, tag="warmup", timeout_s=timeout_s,
                         until_chunks=chunks)
        if r.chunks_received < 1:
            raise RuntimeError(f"warm-up: the policy sent no chunk in {timeout_s:.0f} s "
                               f"(logs in {self.log_dir})")
        return r


def _kinds_for(task: str, instruction: str, kinds: tuple[str, ...]) -> tuple[str, ...]:
    """Paraphrase kinds only where the task's instruction has paraphrases (`paraphrase.parse`:
    UR5e's pick, ALOHA's transfer); for others a `seen` or `held_out` cell would repeat the
    original wording."""
    if held_out_wordings(instruction):
        return kinds
    out = tuple(k for k in kinds if k == "original")
    log.info("%s: %r has no paraphrases; wording kinds %s only", task, instruction,
             ", ".join(out) or "none")
    return out


def evaluate(cfg: EvalConfig) -> list[Cell]:
    cells: list[Cell] = []
    rng = random.Random(cfg.seed)
    link = (LinkSpec(profile=cfg.link_profile or "none", rtt_ms=cfg.link_rtt_ms)
            if cfg.link_profile or cfg.link_rtt_ms is not None else None)
    with EvalStack(cfg) as es:
        for task in cfg.tasks:
            es.use_task(task)
            # The expert's cold first requests must not fail episode 1; the warm-up episode
            # (seed cfg.seed, original wording) also tells the task's instruction.
            warm = es.warm_up(task)
            for kind in _kinds_for(task, warm.instruction, cfg.kinds):
                cell = Cell(task, kind)
                cells.append(cell)
                for i in range(cfg.episodes):
                    seed = cfg.seed + i   # the same scenes for every wording kind
                    cell.results.append(es.episode(task, seed, kind=kind, link=link, rng=rng))
    return cells
