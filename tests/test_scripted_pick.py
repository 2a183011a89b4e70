"""The scripted demonstrator end to end over loopback Zenoh: MuJoCo gateway + tether-smoother
(scripted source) + `python -m tether_sim.scripted --pattern pick`, as separate processes.
The task succeeds (episode/status) within a bounded time, the demonstrator's JSON line says
so, and every commanded setpoint stays inside the description's position, velocity and
acceleration limits (finite differences).

Needs the release binary ($CARGO_TARGET_DIR/release/tether-smoother; `cargo build --release`).
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from conftest import loopback_endpoint
from tether_schemas import EmbodimentDescription, EpisodeStatus, SmootherStatus
from test_smoother_e2e import ROBOT, SMOOTHER, Recorder, check_limits, start_scripted_stack

pytestmark = [pytest.mark.skipif(not SMOOTHER.exists(), reason=f"{SMOOTHER} not built"),
              pytest.mark.timeout(90)]
EPISODE_TIMEOUT_S = 45.0


def _json_lines(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.startswith("{")]


def run_demo(launch, embodiment: str, task: str, seed: int, episodes: int = 1,
             timeout_s: float = EPISODE_TIMEOUT_S, extra: tuple[str, ...] = ()) -> dict:
    sim_ep, sm_ep, smoother = start_scripted_stack(
        launch, ROBOT, embodiment, ("--task", task, "--seed", str(seed)))

    from tether_bus import Bus, TransportConfig, open_session
    session = open_session(TransportConfig(mode="peer", connect=(sim_ep, sm_ep)))
    bus = Bus(session, name="test")
    try:
        rec = Recorder(bus)
        desc = bus.query("describe", None, EmbodimentDescription, timeout_s=5.0, robot=ROBOT)
        source = launch.python_module(
            "demo", "tether_sim.scripted", "--robot-id", ROBOT, "--pattern", "pick",
            "--episodes", str(episodes), "--seed", str(seed), "--horizon", "32",
            "--connect", sim_ep, "--connect", sm_ep, *extra)
        t0 = time.monotonic()
        while source.alive() and time.monotonic() - t0 < timeout_s:
            time.sleep(0.2)
        elapsed = time.monotonic() - t0
        assert not source.alive(), f"no result in {timeout_s} s: {source.log_text()[-3000:]}"
        assert source.proc.returncode == 0, source.log_text()[-3000:]
        lines = _json_lines(source.log_text())
        status = bus.query("episode_status", None, EpisodeStatus, timeout_s=5.0, robot=ROBOT)
        with rec.lock:
            commands = list(rec.commands)
            resets = list(rec.resets)
            chunk_ids = [c.model_id for _, c in rec.chunks]   # as the smoother re-published
        last: SmootherStatus | None = rec.last_status()
        return dict(desc=desc, lines=lines, status=status, commands=commands, resets=resets,
                    last=last, elapsed=elapsed, log=source.log_text(), chunk_ids=chunk_ids)
    finally:
        bus.close()
        session.close()


def assert_demo_ok(r: dict, seed: int, episodes: int = 1) -> None:
    assert len(r["lines"]) == episodes, r["log"][-3000:]
    for i, line in enumerate(r["lines"]):
        assert line["seed"] == seed + i and line["result"] == "done", line
        assert line["success"], (line, r["log"][-3000:])
    assert r["status"].success, r["log"][-3000:]
    assert len(r["commands"]) > 2000, "the smoother streamed setpoints the whole episode"
    assert len(r["resets"]) == episodes, "every episode's reset announced"
    check_limits(r["commands"], r["desc"], r["resets"])
    assert r["last"].limit_violations == 0 and r["last"].chunks_rejected == 0, r["last"]
    q = np.stack([c[1] for c in r["commands"]])
    assert np.ptp(q, axis=0).max() > 0.3, "the arm moved"
    print(f"seeds {seed}..{seed + episodes - 1}: success in {r['elapsed']:.1f} s, "
          f"{len(r['commands'])} setpoints")


def assert_leading_perturbation(ids: list[str]) -> None:
    """The episode's first chunks (at least 3), and only those, carry the perturbation id."""
    from tether_sim.demonstrator import PERTURBATION_MODEL_ID

    n = ids.count(PERTURBATION_MODEL_ID)
    assert n >= 3 and ids[:n] == [PERTURBATION_MODEL_ID] * n, ids[:n + 3]
    assert len(ids) > n + 10 and set(ids[n:]) == {"scripted"}, set(ids[n:])


def test_ur5e_pick_succeeds_within_limits(launch) -> None:
    from tether_sim.demonstrator import PERTURBATION_MODEL_ID

    seed = 3
    r = run_demo(launch, "ur5e", "pick_cube", seed)
    assert_demo_ok(r, seed)
    assert r["chunk_ids"] and PERTURBATION_MODEL_ID not in r["chunk_ids"]


def test_ur5e_deliberate_miss_is_retried(launch) -> None:
    """`--miss-fraction 1`: the first grasp is aimed off the cube and closes on nothing; the
    demonstrator reopens, rises and picks the cube where it lies, within the limits. With
    `--settle 0.5` the arm stands still before both closes."""
    seed = 3
    r = run_demo(launch, "ur5e", "pick_cube", seed,
                 extra=("--miss-fraction", "1", "--settle", "0.5"))
    assert_demo_ok(r, seed)
    line = r["lines"][0]
    assert line["missed"] and line["first_grasp"] == "empty", line
    assert "grasp closed on nothing; retrying" in r["log"]
    # The gripper command closed twice (miss, grasp): the dataset's missed-grasp rule sees it.
    g = [j.name for j in r["desc"].joints].index(r["desc"].arms[0].gripper_joint)
    grip = np.array([c[1][g] for c in r["commands"]])
    closed = grip < grip[0] - 0.01
    onsets = np.flatnonzero(closed[1:] & ~closed[:-1]) + 1
    assert len(onsets) == 2, "closes: miss, then the grasp"
    arm = [i for i, j in enumerate(r["desc"].joints) if j.name in r["desc"].arms[0].arm_joints]
    t = np.array([c[3] for c in r["commands"]])
    q = np.stack([c[1][arm] for c in r["commands"]])
    for k in onsets:
        # The close starts where the gripper command last left its open value. Without the
        # settle the descent (6-12 cm) is still a quarter from its end 0.3 s before that:
        # centimetres of travel, far above this bound.
        k0 = np.flatnonzero(np.abs(grip[:k] - grip[0]) < 1e-4)[-1]
        before = q[(t >= t[k0] - 0.3) & (t <= t[k0])]
        moved = float(np.ptp(before, axis=0).max())
        assert moved < 2e-3, f"the arm moved {moved:.4f} rad in the 0.3 s before {t[k0]:.2f}"


def test_ur5e_correction_demonstration_succeeds(launch) -> None:
    """`--correct-fraction 1`: the approach ends off the grasp point and is corrected before
    the descent (the geometry: test_demonstrator_correction.py); the pick still succeeds
    within the limits in one grasp. The approach's chunks, as the smoother re-published them
    (so as the recorder files them), are marked as the perturbation; all later ones are not."""
    seed = 3
    r = run_demo(launch, "ur5e", "pick_cube", seed, extra=("--correct-fraction", "1"))
    assert_demo_ok(r, seed)
    line = r["lines"][0]
    assert line["corrected"] and not line["missed"] and line["first_grasp"] == "done", line
    assert_leading_perturbation(r["chunk_ids"])


def test_ur5e_recentre_demonstration_succeeds(launch) -> None:
    """`--recentre-fraction 1`: the descent ends beside the grasp point and the hand moves
    over low before the close (the geometry: test_demonstrator_recentre.py); the pick still
    succeeds within the limits in one grasp, and the chunks up to the re-centring are marked
    as the perturbation, none after."""
    seed = 4
    r = run_demo(launch, "ur5e", "pick_cube", seed, extra=("--recentre-fraction", "1"))
    assert_demo_ok(r, seed)
    line = r["lines"][0]
    assert line["recentred"] and not line["missed"] and line["first_grasp"] == "done", line
    assert_leading_perturbation(r["chunk_ids"])


def test_unsupported_fractions_are_refused_on_aloha(launch) -> None:
    """ALOHA has no re-centring demonstrator for the grasp: --recentre-fraction exits 2 with
    a message, as does any fraction outside 0..1."""
    sim_ep = loopback_endpoint()
    sim = launch.python_module(
        "sim", "tether_sim", "--robot-id", ROBOT, "--embodiment", "aloha", "--task",
        "transfer_cube", "--no-cameras", "--listen", sim_ep)
    assert sim.wait_for_log("ready", 60), sim.log_text()
    for flag, frac, want in (("--miss-fraction", "1.5", "expected 0..1"),
                             ("--correct-fraction", "-1", "expected 0..1"),
                             ("--recentre-fraction", "0.5", "no re-centring demonstrator"),
                             ("--recentre-fraction", "2", "expected 0..1"),
                             ("--handoff-recentre-fraction", "2", "expected 0..1"),
                             ("--handoff-stall-fraction", "-0.5", "expected 0..1")):
        src = launch.python_module(
            f"demo{flag}{frac}", "tether_sim.scripted", "--robot-id", ROBOT, "--pattern",
            "pick", flag, frac, "--connect", sim_ep)
        t0 = time.monotonic()
        while src.alive() and time.monotonic() - t0 < 30:
            time.sleep(0.1)
        assert src.proc.returncode == 2 and want in src.log_text(), src.log_text()[-2000:]


def test_aloha_correction_demonstration_succeeds(launch) -> None:
    """`--correct-fraction 1` on ALOHA: the right arm's approach ends beside above the cube
    and is corrected before the descent (the geometry: test_demonstrator_aloha_correction.py);
    the transfer still succeeds within the limits with one grasp per arm, and only the leading
    approach's chunks are marked as the perturbation."""
    seed = 2
    r = run_demo(launch, "aloha", "transfer_cube", seed,
                 extra=("--correct-fraction", "1", "--handoff-recentre-fraction", "1"))
    assert_demo_ok(r, seed)
    line = r["lines"][0]
    assert line["corrected"] and not line["missed"] and line["first_grasp"] == "done", line
    # a correction excludes the hand-off re-centring, even at fraction 1
    assert not line["handoff_recentred"], line
    assert "grasp failed" not in r["log"], r["log"][-3000:]
    assert_leading_perturbation(r["chunk_ids"])


def test_aloha_stall_demonstration_succeeds(launch) -> None:
    """`--handoff-stall-fraction 1` on ALOHA: after the release the right arm goes home alone,
    both arms hold, and only then does the left arm pick the cube (the geometry:
    test_demonstrator_aloha_stall.py); the transfer succeeds within the limits with one grasp
    per arm, and the chunks up to the stall's end, the pick and hand-off included, are marked
    as the perturbation."""
    seed = 2
    r = run_demo(launch, "aloha", "transfer_cube", seed,
                 extra=("--handoff-stall-fraction", "1", "--handoff-recentre-fraction", "1"))
    assert_demo_ok(r, seed)
    line = r["lines"][0]
    assert line["handoff_stalled"] and line["first_grasp"] == "done", line
    # a stall excludes the hand-off re-centring, even at fraction 1
    assert not line["handoff_recentred"] and not line["corrected"], line
    assert_leading_perturbation(r["chunk_ids"])
    from tether_sim.demonstrator import PERTURBATION_MODEL_ID
    # the right arm's pick and hand-off (~9 s at 10 chunks/s) are inside the perturbation
    assert r["chunk_ids"].count(PERTURBATION_MODEL_ID) > 60, len(r["chunk_ids"])
    assert _closes(r, 0) == 1 and _closes(r, 1) == 1


def test_aloha_transfer_succeeds_within_limits(launch) -> None:
    """Two hand-off episodes in one demonstrator run (~19 s each): both grasp gates settle
    (the chatter of docs/demonstrator.md is gone) and the cube ends in the target zone."""
    seed = 0
    r = run_demo(launch, "aloha", "transfer_cube", seed, episodes=2, timeout_s=60.0)
    assert_demo_ok(r, seed, episodes=2)
    assert "grasp failed" not in r["log"], r["log"][-3000:]


def _closes(r, arm: int) -> int:
    """How many times an arm's commanded gripper closes (by a quarter of its range)."""
    desc = r["desc"]
    j = [j.name for j in desc.joints].index(desc.arms[arm].gripper_joint)
    lim = desc.joints[j]
    grip = np.array([c[1][j] for c in r["commands"]])
    closed = grip < grip[0] - 0.25 * (lim.max_position - lim.min_position)
    return int(closed[0]) + len(np.flatnonzero(closed[1:] & ~closed[:-1]))


def test_aloha_deliberate_miss_is_retried(launch) -> None:
    """`--miss-fraction 1` on ALOHA: the right arm's first grasp, aimed beside the cube,
    closes on nothing at the gate; the retry reopens, rises, picks the cube and hands it off,
    and the transfer succeeds within the limits. The right gripper command closes twice (the
    dataset's missed-grasp rule sees it), the left one once."""
    seed = 1
    r = run_demo(launch, "aloha", "transfer_cube", seed, timeout_s=60.0,
                 extra=("--miss-fraction", "1"))
    assert_demo_ok(r, seed)
    line = r["lines"][0]
    assert line["missed"] and line["first_grasp"] == "empty", line
    assert not line["handoff_recentred"], line
    assert "grasp closed on nothing; retrying" in r["log"], r["log"][-3000:]
    assert (_closes(r, 1), _closes(r, 0)) == (2, 1)


def test_aloha_handoff_recentre_demonstration_succeeds(launch) -> None:
    """`--handoff-recentre-fraction 1`: the right arm lowers the cube beside the hand-off
    point and moves it over before the release (the geometry:
    test_demonstrator_handoff.py); the transfer still succeeds within the limits, and the
    chunks up to the move over are marked as the perturbation, none after."""
    seed = 2
    r = run_demo(launch, "aloha", "transfer_cube", seed, timeout_s=45.0,
                 extra=("--handoff-recentre-fraction", "1"))
    assert_demo_ok(r, seed)
    line = r["lines"][0]
    assert line["handoff_recentred"] and line["first_grasp"] == "done", line
    assert_leading_perturbation(r["chunk_ids"])
