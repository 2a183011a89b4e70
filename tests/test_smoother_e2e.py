"""End to end over loopback Zenoh: MuJoCo UR5e gateway + tether-smoother (scripted source) +
the scripted chunk source, as separate processes. The arm follows the chunks, every recorded
setpoint respects the joint limits, losing the source makes the arm decelerate and hold, and
bringing it back resumes motion; SIGTERM stops the smoother cleanly with a final STOPPED.

Needs the release binary ($CARGO_TARGET_DIR/release/tether-smoother; `cargo build --release`).
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import find_free_port, loopback_endpoint
from tether_schemas import (
    ActionChunk, EmbodimentDescription, EpisodeStatus, JointCommand, JointState, SmootherState,
    SmootherStatus,
)
from tether_schemas.tensors import from_tensor

TARGET = Path(os.environ.get("CARGO_TARGET_DIR", "/root/.cache/tether/cargo-target"))
SMOOTHER = TARGET / "release" / "tether-smoother"
ROBOT = "r0"
CONTROL_DT = 1.0 / 500.0

pytestmark = pytest.mark.skipif(not SMOOTHER.exists(), reason=f"{SMOOTHER} not built")


class Recorder:
    """Subscribes to command, state, status and accepted chunks; keeps everything in memory."""

    def __init__(self, bus, robot: str = ROBOT) -> None:
        self.lock = threading.Lock()
        self.commands: list[tuple[int, np.ndarray, np.ndarray, float]] = []  # tick, pos, vel, t
        self.states: list[tuple[float, np.ndarray]] = []               # stamp s, pos
        self.statuses: list[SmootherStatus] = []
        self.chunks: list[tuple[SmootherStatus | None, ActionChunk]] = []
        self.resets: list[float] = []                                  # announcement stamps, s
        bus.subscribe("command", JointCommand, self._cmd, robot=robot)
        bus.subscribe("state", JointState, self._state, robot=robot)
        bus.subscribe("status", SmootherStatus, self._status, robot=robot)
        bus.subscribe("chunk", ActionChunk, self._chunk, robot=robot)
        bus.subscribe("episode_started", EpisodeStatus, self._reset, robot=robot)

    def _cmd(self, m: JointCommand) -> None:
        with self.lock:
            self.commands.append((m.tick, np.array(m.position), np.array(m.velocity),
                                  m.header.stamp_ns * 1e-9))

    def _state(self, m: JointState) -> None:
        with self.lock:
            self.states.append((m.header.stamp_ns * 1e-9, np.array(m.position)))

    def _status(self, m: SmootherStatus) -> None:
        with self.lock:
            self.statuses.append(m)

    def _chunk(self, m: ActionChunk) -> None:
        with self.lock:
            self.chunks.append((self.statuses[-1] if self.statuses else None, m))

    def _reset(self, m: EpisodeStatus) -> None:
        with self.lock:
            self.resets.append(m.header.stamp_ns * 1e-9)

    def last_status(self) -> SmootherStatus | None:
        with self.lock:
            return self.statuses[-1] if self.statuses else None

    def wait_state(self, state: int, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            s = self.last_status()
            if s is not None and s.state == state:
                return True
            time.sleep(0.02)
        return False


# How long after a reset's announcement the smoother's re-anchor may come (bus latency plus a
# tick; measured: a few ms).
REANCHOR_WINDOW_S = 0.2


def check_limits(commands, desc: EmbodimentDescription, resets: list[float] = ()) -> None:
    """Finite-difference velocity/acceleration of consecutive setpoints within the limits.
    At each episode reset (`resets`: the announcements' stamps) the setpoint jumps once, to
    the state the reset teleported the arm to; the series is checked on each side of that one
    jump (the largest step within REANCHOR_WINDOW_S after the announcement), not across it."""
    cuts = []
    for e in resets:
        idx = [i for i in range(1, len(commands))
               if e <= commands[i][3] <= e + REANCHOR_WINDOW_S]
        if idx:
            cuts.append(max(idx, key=lambda i: np.abs(commands[i][1] - commands[i - 1][1]).max()))
    bounds = [0, *sorted(cuts), len(commands)]
    segments = [commands[a:b] for a, b in zip(bounds[:-1], bounds[1:]) if b - a >= 3]
    assert segments, "no setpoints to check"
    for seg in segments:
        _check_segment(seg, desc)
    ticks = np.array([c[0] for c in commands])
    assert (np.diff(ticks) == 1).mean() > 0.9, "most setpoints arrived in order"


def _check_segment(commands, desc: EmbodimentDescription) -> None:
    lo = np.array([j.min_position for j in desc.joints])
    hi = np.array([j.max_position for j in desc.joints])
    vmax = np.array([j.max_velocity for j in desc.joints])
    amax = np.array([j.max_acceleration for j in desc.joints])
    ticks = np.array([c[0] for c in commands])
    q = np.stack([c[1] for c in commands])
    assert np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9), "setpoint outside position limits"
    consecutive = np.diff(ticks) == 1
    v = np.diff(q, axis=0) / CONTROL_DT
    assert np.all(np.abs(v[consecutive]) <= vmax * (1 + 1e-6) + 1e-9), \
        f"velocity {np.abs(v[consecutive]).max(axis=0)} > {vmax}"
    both = consecutive[1:] & consecutive[:-1]
    a = np.diff(v, axis=0) / CONTROL_DT
    assert np.all(np.abs(a[both]) <= amax * (1 + 1e-6) + 1e-6), \
        f"acceleration {np.abs(a[both]).max(axis=0)} > {amax}"


def best_lag_error(t_ref, x_ref, t, x, max_lag_s: float = 0.3) -> float:
    """Smallest mean absolute error of x(t) against x_ref(t - lag) over |lag| <= max (the
    step -> wall-time mapping of the reference is only good to a few ms)."""
    best = np.inf
    for lag in np.arange(-max_lag_s, max_lag_s, 0.005):
        ok = (t - lag >= t_ref[0]) & (t - lag <= t_ref[-1])
        if ok.sum() < 10:
            continue
        ref = np.stack([np.interp(t[ok] - lag, t_ref, x_ref[:, j]) for j in range(x.shape[1])], 1)
        best = min(best, float(np.abs(ref - x[ok]).mean()))
    return best


def start_scripted_stack(launch, robot: str = ROBOT, embodiment: str = "ur5e",
                         sim_args: tuple[str, ...] = ()):
    """The sim gateway (no cameras) and the smoother with `--source scripted`, as separate
    processes: (sim endpoint, smoother endpoint, smoother process)."""
    sim_ep, sm_ep = loopback_endpoint(), loopback_endpoint(find_free_port())
    sim = launch.python_module(
        "sim", "tether_sim", "--robot-id", robot, "--embodiment", embodiment, *sim_args,
        "--no-cameras", "--listen", sim_ep)
    assert sim.wait_for_log("ready", 60), sim.log_text()
    smoother = launch("smoother", [
        str(SMOOTHER), "--robot-id", robot, "--source", "scripted", "--execution-horizon", "5",
        "--d-init", "2", "--connect", sim_ep, "--listen", sm_ep], env={"RUST_LOG": "info"})
    assert smoother.wait_for_log("described", 30), smoother.log_text()
    return sim_ep, sm_ep, smoother


@pytest.fixture(scope="module")
def rig(launch_module):
    sim_ep, sm_ep, smoother = start_scripted_stack(launch_module)

    from tether_bus import Bus, TransportConfig, open_session
    session = open_session(TransportConfig(mode="peer", connect=(sim_ep, sm_ep)))
    bus = Bus(session, name="test")
    rec = Recorder(bus)
    desc = bus.query("describe", None, EmbodimentDescription, timeout_s=5.0, robot=ROBOT)

    def start_source():
        return launch_module.python_module(
            "scripted", "tether_sim.scripted", "--robot-id", ROBOT, "--pattern", "sinusoid",
            "--amplitude", "0.3", "--period", "3", "--connect", sim_ep, "--connect", sm_ep)

    source = start_source()
    yield dict(bus=bus, rec=rec, desc=desc, smoother=smoother, source=source,
               start_source=start_source)
    bus.close()
    session.close()


def test_arm_follows_the_chunks(rig) -> None:
    rec = rig["rec"]
    assert rec.wait_state(SmootherState.SMOOTHER_STATE_RUNNING, 30), rig["smoother"].log_text()[-3000:]
    time.sleep(1.0)   # the source ramps its amplitude in; the start is not the test
    t0 = time.time()
    time.sleep(5.0)
    with rec.lock:
        states = [s for s in rec.states if s[0] >= t0]
        commands = [c for c in rec.commands if c[3] >= t0]
        chunks = list(rec.chunks)
    assert len(chunks) > 10, "accepted chunks are re-published on tether/<robot>/chunk"
    # Waypoint track by absolute policy step (newer chunks overwrite older ones).
    track: dict[int, np.ndarray] = {}
    for _, c in chunks:
        wp = from_tensor(c.waypoints)
        for i in range(wp.shape[0]):
            track[c.step + i] = wp[i]
    steps = np.array(sorted(track))
    x_ref = np.stack([track[k] for k in steps])[:, :6]
    # The policy clock is driven by control ticks: setpoint `tick` is policy time
    # tick * policy_rate / control_rate, exactly, however late the tick ran.
    tau = np.array([c[0] for c in commands]) * CONTROL_DT * rig["desc"].policy_rate_hz
    xc = np.stack([c[1] for c in commands])[:, :6]
    ok = (tau >= steps[0]) & (tau <= steps[-1])
    ref = np.stack([np.interp(tau[ok], steps, x_ref[:, j]) for j in range(6)], 1)
    err_cmd = float(np.abs(ref - xc[ok]).mean())
    tc = np.array([c[3] for c in commands])
    t = np.array([s[0] for s in states])
    x = np.stack([s[1] for s in states])[:, :6]
    moved = np.ptp(x, axis=0).max()
    err_state = best_lag_error(tc, xc, t, x)
    print(f"mean |error|: setpoints vs waypoints {err_cmd:.4f} rad, measured state vs "
          f"setpoints {err_state:.4f} rad; loop {rec.last_status().loop}")
    assert moved > 0.2, f"the arm moved only {moved:.3f} rad"
    assert err_cmd < 0.01, f"setpoints do not track the waypoints: {err_cmd:.4f} rad"
    assert err_state < 0.03, f"measured state does not track the setpoints: {err_state:.4f} rad"


def test_commanded_trajectory_respects_limits(rig) -> None:
    rec = rig["rec"]
    # Standalone too: wait (bounded) for the rig to have streamed a few seconds of setpoints.
    assert rec.wait_state(SmootherState.SMOOTHER_STATE_RUNNING, 30), rig["smoother"].log_text()[-3000:]
    deadline = time.monotonic() + 20.0
    while len(rec.commands) <= 2000 and time.monotonic() < deadline:
        time.sleep(0.2)
    with rec.lock:
        commands = list(rec.commands)
    assert len(commands) > 2000
    check_limits(commands, rig["desc"])
    s = rec.last_status()
    assert s.limit_violations == 0 and s.chunks_rejected == 0
    # The loop runs at its nominal 500 Hz, not a fraction of it. Only a gross bar here: on
    # this shared 2-core VM it has dipped to ~400 Hz under load; its rate and jitter are
    # measured against a bare loop by `./tether bench smoother`.
    assert s.loop.rate_hz > 300, s.loop


def test_losing_the_source_holds_and_restarting_resumes(rig) -> None:
    rec = rig["rec"]
    assert rec.wait_state(SmootherState.SMOOTHER_STATE_RUNNING, 10)
    n0 = len(rec.commands)
    assert rig["source"].stop() == 0
    assert rec.wait_state(SmootherState.SMOOTHER_STATE_HOLDING, 5), "chunk ran out: HOLDING"
    time.sleep(2.0)
    with rec.lock:
        commands = rec.commands[n0:]
    check_limits(commands, rig["desc"])
    assert np.abs(commands[-1][2]).max() < 1e-3, f"commanded velocity -> 0: {commands[-1][2]}"
    last = np.stack([c[1] for c in commands[-100:]])
    assert np.ptp(last, axis=0).max() < 1e-6, "holding still"
    rig["source"] = rig["start_source"]()
    assert rec.wait_state(SmootherState.SMOOTHER_STATE_RUNNING, 20), "resumes when chunks return"
    time.sleep(1.5)
    with rec.lock:
        check_limits(rec.commands[n0:], rig["desc"])


def test_sigterm_decelerates_and_reports_stopped(rig) -> None:
    rec = rig["rec"]
    n0 = len(rec.commands)
    assert rig["smoother"].stop(timeout_s=10) == 0, rig["smoother"].log_text()[-2000:]
    assert rec.wait_state(SmootherState.SMOOTHER_STATE_STOPPED, 3), "final STOPPED status"
    with rec.lock:
        commands = rec.commands[n0:]
    check_limits(commands, rig["desc"])
    assert np.abs(commands[-1][2]).max() < 1e-3


def test_prompt_follows_the_episode_instruction(launch) -> None:
    """Without --instruction the smoother asks the gateway for the episode's instruction before
    every request: after a reset to another task the next requests carry the new wording. No
    policy runs, so each request fails fast and the smoother asks again."""
    from tether_schemas import EpisodeStatus, InferenceRequest, ResetRequest

    robot, sim_ep, sm_ep = "r-instr", loopback_endpoint(), loopback_endpoint(find_free_port())
    sim = launch.python_module("sim", "tether_sim", "--robot-id", robot, "--embodiment", "ur5e",
                               "--no-cameras", "--listen", sim_ep)
    assert sim.wait_for_log("ready", 60), sim.log_text()
    from tether_bus import Bus, TransportConfig, open_session
    session = open_session(TransportConfig(mode="peer", connect=(sim_ep,)))
    bus = Bus(session, name="test")
    seen: list[str] = []
    lock = threading.Lock()

    def on_request(m: InferenceRequest) -> None:
        with lock:
            seen.append(m.prompt.instruction)

    sm_bus = sm_session = None
    try:
        first = bus.query("episode_reset", ResetRequest(seed=1, task="pick_red_cube"),
                          EpisodeStatus, timeout_s=10.0, robot=robot)
        smoother = launch("smoother", [
            str(SMOOTHER), "--robot-id", robot, "--source", "policy", "--policy-timeout-ms",
            "300", "--connect", sim_ep, "--listen", sm_ep], env={"RUST_LOG": "info"})
        assert smoother.wait_for_log("described", 30), smoother.log_text()
        # Peers do not forward for each other: hear the request copies from the smoother.
        sm_session = open_session(TransportConfig(mode="peer", connect=(sm_ep,)))
        sm_bus = Bus(sm_session, name="test-requests")
        sm_bus.subscribe("request", InferenceRequest, on_request, robot=robot)

        def wait_for(text: str, timeout_s: float = 15.0) -> bool:
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                with lock:
                    if text in seen:
                        return True
                time.sleep(0.1)
            return False

        assert "red cube" in first.instruction
        assert wait_for(first.instruction), (seen[-3:], smoother.log_text()[-2000:])
        second = bus.query("episode_reset", ResetRequest(seed=2, task="pick_blue_cube"),
                           EpisodeStatus, timeout_s=10.0, robot=robot)
        assert "blue cube" in second.instruction
        assert wait_for(second.instruction), (seen[-3:], smoother.log_text()[-2000:])
        assert "instruction from the episode" in smoother.log_text()
    finally:
        for b in (sm_bus, bus):
            if b is not None:
                b.close()
                b.session.close()


def test_a_reset_re_anchors_the_smoother_at_the_measured_state(launch) -> None:
    """A sim reset teleports the arm home. The smoother hears `episode/started`, drops its
    chunk and holds at the state measured after the reset, instead of pulling the arm back to
    where the last chunk left it (which it did before: one smoother across the demo's
    episodes started every episode after the first from the previous one's end pose)."""
    from tether_schemas import EpisodeStatus, ResetRequest

    robot = "r-reset"
    sim_ep, sm_ep, smoother = start_scripted_stack(launch, robot)
    from tether_bus import Bus, TransportConfig, open_session
    session = open_session(TransportConfig(mode="peer", connect=(sim_ep, sm_ep)))
    bus = Bus(session, name="test")
    rec = Recorder(bus, robot)
    try:
        desc = bus.query("describe", None, EmbodimentDescription, timeout_s=5.0, robot=robot)
        source = launch.python_module(
            "scripted", "tether_sim.scripted", "--robot-id", robot, "--pattern", "sinusoid",
            "--amplitude", "0.4", "--period", "3", "--connect", sim_ep, "--connect", sm_ep)
        assert rec.wait_state(SmootherState.SMOOTHER_STATE_RUNNING, 20), smoother.log_text()
        time.sleep(1.2)                      # a quarter period out: far from home
        assert source.stop() == 0
        assert rec.wait_state(SmootherState.SMOOTHER_STATE_HOLDING, 5)
        time.sleep(0.5)
        with rec.lock:
            held = rec.commands[-1][1].copy()
        st = bus.query("episode_reset", ResetRequest(seed=3), EpisodeStatus, timeout_s=10.0,
                       robot=robot)
        t_reset = time.time()
        home = np.array(st.state.position)
        assert home.shape == held.shape, "the reset reply carries the measured state"
        assert np.abs(held - home).max() > 0.05, f"the source moved the arm: {held} vs {home}"
        time.sleep(1.0)
        with rec.lock:
            after = [c for c in rec.commands if c[3] > t_reset + 0.05]
            states = [s for s in rec.states if s[0] > t_reset + 0.5]
            status = rec.statuses[-1]
        assert after and states
        q = np.stack([c[1] for c in after])
        # The gripper at home can be measured a hair past its limit (1.3e-5 m seen in CI):
        # the re-anchor is clamped into the limits, and a joint on a limit is held 1e-6
        # inside it.
        lo = np.array([j.min_position for j in desc.joints])
        hi = np.array([j.max_position for j in desc.joints])
        home_in = np.clip(home, lo, hi)
        assert np.abs(q - home_in).max() < 1e-5, \
            f"setpoints left the reset pose towards the old hold: {np.abs(q - home_in).max(axis=0)}"
        assert np.abs(states[-1][1] - home).max() < 5e-3, "the arm stayed home"
        check_limits(after, desc)
        assert status.reanchors == 1 and status.limit_violations == 0, status
        assert "re-anchored at the measured state" in smoother.log_text()

        # Announcements that are not this robot's reset are refused with an error, and the
        # setpoints stay where the arm is: one from another robot's gateway, and one with a
        # state outside the joint limits.
        pub = bus.publisher("episode_started", EpisodeStatus, robot=robot)
        foreign = EpisodeStatus(task=st.task, seed=98, episode=st.episode + 1)
        foreign.header.robot_id = "someone-else"
        foreign.state.position.extend((home + 0.3).tolist())
        outside = EpisodeStatus(task=st.task, seed=99, episode=st.episode + 1)
        outside.state.position.extend((home + 10.0).tolist())
        t_bogus = time.time()
        for m in (foreign, outside):
            pub.put(m)
        time.sleep(1.0)
        with rec.lock:
            q = np.stack([c[1] for c in rec.commands if c[3] > t_bogus])
            status = rec.statuses[-1]
        assert np.abs(q - home_in).max() < 1e-5, "a foreign reset moved the setpoints"
        assert status.reanchors == 1, status
        log = smoother.log_text()
        assert "announced by robot someone-else" in log and "outside its limits" in log, log[-3000:]
    finally:
        bus.close()
        session.close()
