"""ALOHA deliberate misses and retries (`--miss-fraction`, `plan_aloha_retry`): the right arm's
first grasp is aimed beside the cube, across the fingers' closing axis, and the plan ends at that
close; the retry reopens the arm that closed, rises and picks the cube again. Plans with real
MuJoCo kinematics (the demonstrator's IK) on the real ALOHA scene; the closed loop through the
sim, the smoother and the gate is `test_scripted_pick.py`."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_anchor_receiver import _runs, _status, rig  # noqa: F401  (fixture)

LEFT, RIGHT = 0, 1


def _fingers(rig, arm: int, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Midpoint and unit closing axis (horizontal) of an arm's two finger links at q, fingers
    open."""
    m, d = rig.kin.model, rig.kin.data
    side = "left" if arm == LEFT else "right"
    for jn, v in ((f"vx300s_{side}/left_finger", 0.05), (f"vx300s_{side}/right_finger", -0.05)):
        d.qpos[m.jnt_qposadr[m.joint(jn).id]] = v
    rig.kin.fk(arm, q)
    a, b = (d.xpos[m.body(f"vx300s_{side}/{f}_finger_link").id].copy()
            for f in ("left", "right"))
    axis = (a - b)[:2]
    return (a + b)[:2] / 2, axis / np.linalg.norm(axis)


@pytest.mark.parametrize("seed, yaw", [(0, 0.0), (1, 0.5), (2, -1.2)])
def test_miss_is_aimed_across_the_closing_axis_and_ends_at_the_close(rig, seed, yaw) -> None:  # noqa: F811
    from tether_sim import demonstrator as demo

    cube_xy = np.array([0.07 + 0.05 * seed, 0.44 + 0.05 * seed])
    st = _status(tuple(cube_xy))
    st.objects[0].pose.rotation.w, st.objects[0].pose.rotation.z = \
        math.cos(yaw / 2), math.sin(yaw / 2)
    home = rig.scene.home.copy()
    plain = demo.plan_aloha_transfer(rig.desc, rig.kin, st, home, np.random.default_rng(seed))
    plan = demo.plan_aloha_transfer(rig.desc, rig.kin, st, home, np.random.default_rng(seed),
                                    miss=np.random.default_rng([seed, 1]))
    # It ends at the right arm's close, its only gate.
    assert plan.names[-1] == "close" and plan.gates == [(len(plan.names) - 1, (RIGHT,))]
    g = rig.kin.arms[RIGHT].gripper
    assert plan.waypoints[-1, g] == pytest.approx(rig.desc.joints[g].min_position, abs=1e-4)
    # The plain grasp has the cube between the fingers; the miss has it beside them: across
    # the closing axis by more than the cube's half width plus a finger, and centred along it.
    q_close = plain.waypoints[plain.gates[0][0]]
    mid, axis = _fingers(rig, RIGHT, q_close)
    off = cube_xy - mid
    assert np.linalg.norm(off) < 0.01
    mid, axis = _fingers(rig, RIGHT, plan.waypoints[-1])
    off = cube_xy - mid
    along = float(off @ axis)
    across = float(np.linalg.norm(off - along * axis))
    lo, hi = demo.ALOHA_MISS_M
    assert lo - 0.006 <= across <= hi + 0.006, (along, across)
    assert abs(along) < 0.012, (along, across)


def test_a_miss_cannot_also_recentre_the_hand_off(rig) -> None:  # noqa: F811
    from tether_sim import demonstrator as demo

    with pytest.raises(demo.DemoError, match="cannot also re-centre"):
        demo.plan_aloha_transfer(rig.desc, rig.kin, _status((0.1, 0.5)), rig.scene.home.copy(),
                                 np.random.default_rng(0), miss=np.random.default_rng(1),
                                 handoff_recentre=np.random.default_rng(2))


def test_retry_after_the_right_arms_miss_reopens_rises_and_hands_off(rig) -> None:  # noqa: F811
    from tether_sim import demonstrator as demo

    st = _status((0.12, 0.5))
    miss = demo.plan_aloha_transfer(rig.desc, rig.kin, st, rig.scene.home.copy(),
                                    np.random.default_rng(3), miss=np.random.default_rng([3, 1]))
    q = miss.waypoints[-1]
    plan = demo.plan_aloha_retry(rig.desc, rig.kin, st, q, np.random.default_rng(3))
    order = [r[0] for r in _runs(plan.names)]
    assert order[:4] == ["start", "reopen", "rise", "approach"], order
    # both arms close once more: the right arm's grasp, then the left arm's at the hand-off
    assert [arms for _, arms in plan.gates] == [(RIGHT,), (LEFT,)]
    g = rig.kin.arms[RIGHT].gripper
    reopen = _runs(plan.names)[1]
    assert plan.waypoints[reopen[2], g] == pytest.approx(rig.desc.joints[g].max_position,
                                                        abs=1e-4)
    # the rise is straight up from where the miss closed, 5-9 cm
    rise = _runs(plan.names)[2]
    p0, p1 = rig.kin.fk(RIGHT, q)[0], rig.kin.fk(RIGHT, plan.waypoints[rise[2]])[0]
    assert np.linalg.norm((p1 - p0)[:2]) < 2e-3 and 0.049 <= p1[2] - p0[2] <= 0.091
    # the new grasp is on the cube where the status says it lies now
    mid, _ = _fingers(rig, RIGHT, plan.waypoints[plan.gates[0][0]])
    assert np.linalg.norm(mid - (0.12, 0.5)) < 0.01
    # the plan ends with both arms home
    assert np.allclose(plan.waypoints[-1], rig.scene.home, atol=1e-3)


def test_retry_after_the_left_arms_miss_picks_the_cube_where_it_lies(rig) -> None:  # noqa: F811
    """An empty close of the left arm at the hand-off (the right arm already home): only the
    left arm retries, into the target zone."""
    from tether_sim import demonstrator as demo

    plain = demo.plan_aloha_transfer(rig.desc, rig.kin, _status((0.1, 0.5)),
                                     rig.scene.home.copy(), np.random.default_rng(4))
    q = plain.waypoints[plain.gates[1][0]]          # the left arm's close, commanded shut
    moved = _status((0.015, 0.52))                 # the cube, pushed a little by the miss
    plan = demo.plan_aloha_retry(rig.desc, rig.kin, moved, q, np.random.default_rng(4))
    assert [arms for _, arms in plan.gates] == [(LEFT,)]
    mid, _ = _fingers(rig, LEFT, plan.waypoints[plan.gates[0][0]])
    assert np.linalg.norm(mid - (0.015, 0.52)) < 0.01
    right = rig.kin.arms[RIGHT].joints
    assert np.ptp(plan.waypoints[:, right], axis=0).max() < 1e-9, "the right arm stays put"


def test_retry_needs_a_closed_gripper(rig) -> None:  # noqa: F811
    from tether_sim import demonstrator as demo

    with pytest.raises(demo.DemoError, match="nothing to retry"):
        demo.plan_aloha_retry(rig.desc, rig.kin, _status((0.1, 0.5)), rig.scene.home.copy(),
                              np.random.default_rng(0))


def test_demos_budget_per_episode_fits_each_platform() -> None:
    """Without --episode-timeout, `tether demos` budgets what the demonstrations take
    (ALOHA 19-23 s, 24-26 s with a retry; UR5e 11-16 s), and an explicit value wins."""
    from tether_training.demos import DemoConfig

    def t(**kw) -> float:
        return DemoConfig(episodes=1, out="x", **kw).timeout_s

    assert t(task="pick_red_cube") == 20.0
    assert t(task="transfer_cube") == 30.0
    assert t(task="transfer_cube", miss_fraction=0.3) == 40.0
    assert t(task="pick_red_cube", miss_fraction=0.3) == 30.0
    assert t(task="transfer_cube", pattern="sinusoid") == 20.0
    assert t(task="transfer_cube", episode_s=12.5, miss_fraction=0.3) == 12.5
    for bad in (0.0, -5.0, float("nan")):
        with pytest.raises(ValueError, match="episode_s > 0"):
            t(task="transfer_cube", episode_s=bad)
