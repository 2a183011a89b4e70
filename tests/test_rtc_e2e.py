"""Real-Time Chunking across a real process boundary: the MuJoCo ALOHA gateway, tether-smoother
(`--source policy --method rtc_identity`, soft mask), the tiny VLM encoder and the action
expert as separate processes over loopback Zenoh, with the link emulator between the smoother
and the expert adding 80 ms +- 10 ms each way (>= 150 ms round trip). Gossip and multicast are
off in every session, so the smoother's queries can only reach the expert through the link.

Runs until >= 20 chunk switches and checks RTC.md's failure modes where they would show:
no limit violation (the smoother's own count and finite differences of the setpoints), no
stall (never HOLDING after the first chunk, the policy clock and ~500 Hz commands keep going),
no backward step (each chunk executes from index t - k = steps actually elapsed, setpoints
follow the chunk by absolute step and not from its start), and a measured delay that covers
the injected one. The rig is bench/rtc.py's (`./tether bench rtc` uses the same one).

Needs the release binary ($CARGO_TARGET_DIR/release/tether-smoother; `cargo build --release`).
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
from conftest import REPO

sys.path.insert(0, str(REPO / "bench"))
import rtc  # noqa: E402  (bench/rtc.py: the multi-process rig and its trace analysis)

from tether_schemas import SmootherState  # noqa: E402
from test_smoother_e2e import check_limits  # noqa: E402

pytestmark = [pytest.mark.skipif(not rtc.SMOOTHER.exists(), reason=f"{rtc.SMOOTHER} not built"),
              pytest.mark.timeout(180)]

RTT_MS = 160.0            # injected round trip: 80 ms each way
JITTER_FRAC = 0.125       # +- 10 ms each way
S = 5                     # execution horizon: H - s = 27 steps before a chunk is stale
MIN_SWITCHES = 20
MAX_RECORD_S = 45.0       # bounded even when inference is slow on a loaded machine
CONTROL_DT = 1.0 / rtc.CONTROL_RATE_HZ
LOOKAHEAD = 3             # tether-smoother --lookahead-steps (default): where each plan aims


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("rtc-e2e")
    with rtc.rig(log_dir) as r:
        def enough(trace) -> bool:
            return len(rtc.switches(trace, False, S)) >= MIN_SWITCHES + 1
        trace = r.run_config("rtc_identity", RTT_MS, MAX_RECORD_S, s=S, d_init=5,
                             jitter_frac=JITTER_FRAC, tag="e2e", until=enough)
        yield dict(trace=trace, desc=r.desc, log_dir=log_dir,
                   switches=rtc.switches(trace, False, S))


def _logs(run) -> str:
    return f"(logs in {run['log_dir']})"


def test_enough_switches_over_the_link(run) -> None:
    sw, trace = run["switches"], run["trace"]
    assert len(sw) >= MIN_SWITCHES, f"only {len(sw)} switches {_logs(run)}"
    # The traffic crossed the emulator (no direct route learnt by gossip): the requests
    # carry three 224x224 JPEG views each (tens of kB), which only the link carried.
    up = trace.link["up"]
    assert trace.link["connections"] >= 1 and up["bytes"] > 20_000 * len(sw), trace.link
    assert up["delay_ms_p50"] >= 0.9 * RTT_MS / 2, trace.link
    assert trace.link["down"]["delay_ms_p50"] >= 0.9 * RTT_MS / 2, trace.link


def test_no_limit_violation(run) -> None:
    trace, desc = run["trace"], run["desc"]
    assert all(st.limit_violations == 0 for st in trace.statuses), trace.statuses[-1]
    assert all(st.chunks_rejected == 0 for st in trace.statuses), trace.statuses[-1].last_error
    ticks, q = rtc.command_array(trace)
    check_limits(list(zip(ticks, q)), desc)


def test_no_stall(run) -> None:
    """Never HOLDING after the first chunk, the policy clock and the commands keep going.

    One request is in flight at a time (RTC.md), so chunk i + 1 is asked for when chunk i
    arrives (or s steps after the last request) and arrives d_{i+1} later: the arm can only
    run out of actions if d_i + d_{i+1} > H - 1, i.e. if inference plus link take more than
    about H / 2 = 16 steps (530 ms). That is not a stall of the smoother but a policy too
    slow for the chunk length; the test tells the two apart and fails only on a real stall
    (a request not sent when it was due, an answer not executed)."""
    trace, sw = run["trace"], run["switches"]
    states = np.array([st.state for st in trace.statuses])
    assert len(states) and set(states) <= {SmootherState.SMOOTHER_STATE_RUNNING,
                                           SmootherState.SMOOTHER_STATE_HOLDING}, set(states)
    steps = np.array([st.policy_step for st in trace.statuses])
    assert np.all(np.diff(steps) > 0), "policy_step keeps increasing"
    # The schedule never idles: the next request leaves at the arrival of the previous answer
    # or s steps after the previous request, whichever is later (+1 step of control latency).
    stale = {st.policy_step: st.stale_chunks for st in trace.statuses}
    for a, b in zip(sw[:-1], sw[1:]):
        if stale.get(b.status_t, 0) != stale.get(a.status_t, 0):
            continue  # a stale answer in between moved the schedule
        assert b.k <= max(a.k + S, a.t) + 1, f"request for step {b.k} late: {a}"
    holding = states == SmootherState.SMOOTHER_STATE_HOLDING
    infeasible = [(a.delay, b.delay) for a, b in zip(sw[:-1], sw[1:])
                  if a.delay + b.delay >= rtc.H - 1]
    print(f"HOLDING in {holding.sum()} of {len(states)} statuses; measured delays "
          f"{[x.delay for x in sw]}; pairs with d_i + d_i+1 >= H - 1: {infeasible}")
    for i in np.flatnonzero(holding):
        st = trace.statuses[i]
        nxt = next((x for x in sw if x.k > st.chunk_step), None)
        cur = next((x for x in sw if x.k == st.chunk_step), None)
        assert cur is not None, f"held at {st.policy_step} in chunk {st.chunk_step}, unrecorded"
        if nxt is None:
            # Recording stopped while the next answer was in flight (on a loaded machine the
            # last delay was 22 steps): no later switch to judge by. Holding is then right only
            # once this chunk has run out (1 step slack: a status reports after its tick).
            ran = st.policy_step - cur.k
            assert ran >= rtc.H - 2, \
                f"HOLDING at step {st.policy_step} with {rtc.H - 1 - ran} actions left: {cur}"
            continue
        assert cur.delay + nxt.delay >= rtc.H - 1, \
            f"HOLDING at step {st.policy_step} though chunks were feasible: {cur} {nxt}"
    # Commands keep flowing at the control rate: the smoother's tick counter against this
    # side's clock, what arrived here (a Python callback on a loaded host may miss a few), and
    # the smoother's own publish stamps. A gap is judged on the stamps: on CI a 0.5 s gap in
    # what this process received (its callback thread starved) was not one in what was sent.
    ticks, _ = rtc.command_array(trace)
    recv = np.array(sorted(c[2] for c in trace.commands))
    sent = np.array([c[3] for c in sorted(trace.commands, key=lambda c: c[0])])
    rate = (len(recv) - 1) / (recv[-1] - recv[0])
    print(f"largest gap: {np.diff(sent).max() * 1e3:.1f} ms sent, "
          f"{np.diff(recv).max() * 1e3:.1f} ms received")
    assert rate > 400, f"commands arrive at {rate:.0f} Hz"
    assert np.diff(sent).max() < 0.25, f"the smoother sent nothing for " \
        f"{np.diff(sent).max() * 1e3:.0f} ms"
    assert (ticks[-1] - ticks[0]) / (recv[-1] - recv[0]) > 450, "the smoother's tick keeps up"
    assert trace.statuses[-1].loop.rate_hz > 450, trace.statuses[-1].loop


def test_switches_execute_from_elapsed_steps(run) -> None:
    """t - k of every switch = the steps the smoother's clock actually advanced between the
    request and the arrival; chunk steps and executed steps only move forward."""
    sw, trace = run["switches"], run["trace"]
    ks = [x.k for x in sw]
    assert all(b > a for a, b in zip(ks, ks[1:])), f"chunk steps not increasing: {ks}"
    for x in sw:
        # The switch step k + (t - k) lies between the status before and the one that first
        # showed the chunk executing (statuses come every 3 policy steps; a status reports the
        # clock after its tick, so the chunk may take over at that very step).
        assert x.prev_status_t <= x.t <= x.status_t, (x.k, x.delay, x.prev_status_t, x.status_t)
        assert x.delay >= 0 and x.t - x.k == x.delay
    for st in trace.statuses:
        assert st.chunk_step + st.chunk_index == st.policy_step, st
    # The executed step index (where in which chunk) is strictly increasing across switches:
    # the new chunk starts at a later absolute step than the old one had reached.
    starts = [x.t for x in sw]
    assert all(b > a for a, b in zip(starts, starts[1:])), starts


def _reference(chunk: rtc.ChunkRec, idx: np.ndarray) -> np.ndarray:
    wp = chunk.waypoints
    i = np.clip(idx, 0, wp.shape[0] - 1)
    return np.stack([np.interp(i, np.arange(wp.shape[0]), wp[:, j])
                     for j in range(wp.shape[1])], 1)


def _plan_path(chunk: rtc.ChunkRec, idx: np.ndarray) -> np.ndarray:
    """The chunk's path over each plan's horizon, averaged: from chunk index idx (now) to
    idx + lookahead (where the plan aims)."""
    return np.mean([_reference(chunk, idx + la) for la in np.linspace(0.0, LOOKAHEAD, 7)], 0)


def test_setpoints_follow_chunks_by_absolute_step(run) -> None:
    """From the commanded trajectory: after each switch the setpoints head for the new chunk
    from index tau - k on (absolute alignment). A smoother that restarted the chunk at its first
    action (the arm "returning a few steps back") would head for it from index tau - t.

    The untrained policy's chunks are not trackable (consecutive actions differ by ~0.4 rad,
    the velocity limit allows 0.1 rad per step), so the setpoints lag far behind and position
    error says little. What they do show is where they are pulled to: the commanded
    acceleration points at the path the plan follows, the chunk from now to the lookahead.
    Its sign agrees with the absolutely aligned path much more often than with the restarted
    one (chance = 0.5), and it does so switch by switch.

    Measured on the 2-core host, 8 runs: 0.70-0.73 against 0.40-0.44, the aligned path ahead
    in 20 of 20 switches every time. (Judged against the aim point alone, tau + lookahead - k,
    the agreement was 0.54-0.58 against 0.44-0.46 and the test failed half the time: a plan
    that must arrive with the chunk's velocity accelerates towards the path before its end.)"""
    sw, trace, desc = run["switches"], run["trace"], run["desc"]
    ticks, q = rtc.command_array(trace)
    tau = ticks * CONTROL_DT * desc.policy_rate_hz   # policy time of each setpoint
    acc = np.gradient(np.gradient(q, axis=0), axis=0)
    arm = [i for i, j in enumerate(desc.joints) if "finger" not in j.name]
    agree = {"abs": [], "back": []}
    for a, b in zip(sw[:-1], sw[1:]):
        m = (tau >= a.t + 1) & (tau < b.t)   # settle one step after the switch
        if m.sum() < 10 or a.delay < 2:
            continue
        for name, start in (("abs", a.k), ("back", a.t)):
            e = _plan_path(a.chunk, tau[m] - start)[:, arm] - q[m][:, arm]
            agree[name].append((np.sign(acc[m][:, arm]) == np.sign(e)).mean())
    judged = len(agree["abs"])
    assert judged >= MIN_SWITCHES // 2
    ab, back = float(np.mean(agree["abs"])), float(np.mean(agree["back"]))
    ahead = int(np.sum(np.array(agree["abs"]) > np.array(agree["back"])))
    print(f"acceleration sign agrees with the chunk from tau - k: {ab:.3f}, from tau - t: "
          f"{back:.3f}; the aligned one ahead in {ahead} of {judged} switches")
    assert ab > 0.6 and ab > back + 0.15, (ab, back)
    assert ahead >= 0.8 * judged, (ahead, judged, agree)


def test_measured_delay_covers_the_injected_one(run) -> None:
    trace, desc = run["trace"], run["desc"]
    delays = rtc.delay_samples(trace)
    injected_steps = RTT_MS / 1e3 * desc.policy_rate_hz
    assert len(delays) >= MIN_SWITCHES
    assert min(delays) >= int(injected_steps), (delays, injected_steps)
    assert np.median(delays) >= injected_steps, (delays, injected_steps)
    est = [st.delay_estimate_steps for st in trace.statuses]
    assert min(est) >= int(injected_steps), est
