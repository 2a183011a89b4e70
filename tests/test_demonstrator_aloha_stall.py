"""ALOHA hand-off stall demonstrations (`--handoff-stall-fraction` on transfer_cube): after the
release the right arm goes home alone, both arms hold there, and only then does the left arm
pick the cube from the midline; training drops everything before the left arm's approach.
Plans with real MuJoCo kinematics (the demonstrator's IK) on the real ALOHA scene."""

from __future__ import annotations

import numpy as np
import pytest
from test_anchor_receiver import _runs, _status, rig  # noqa: F401  (fixture)
from test_demonstrator_handoff import plain_and_perturbed

LEFT, RIGHT = 0, 1


def _arm(kin, arm: int) -> list[int]:
    return [*kin.arms[arm].joints, kin.arms[arm].gripper]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_aloha_stall_holds_both_arms_home_before_the_left_arm_starts(rig, seed) -> None:  # noqa: F811
    from tether_sim import demonstrator as demo

    plain, plan = plain_and_perturbed(rig, seed, stall=np.random.default_rng([seed, 5]))
    assert "stall" not in plain.names and plain.perturbed_until == 0
    runs = _runs(plan.names)
    order = [r[0] for r in runs]
    i = order.index("stall_home")
    assert order[i - 1] == "retreat" and order[i + 1] == "stall" and order[i + 2] == "approach"
    assert order.count("stall") == 1 and order.count("stall_home") == 1
    home = rig.scene.home
    left, right = _arm(rig.kin, LEFT), _arm(rig.kin, RIGHT)
    home_run, stall, approach = runs[i], runs[i + 1], runs[i + 2]
    wps = plan.waypoints
    # The left arm has not moved before the stall ends; the right arm is home by then.
    assert np.abs(wps[:stall[2] + 1, left] - home[left]).max() < 1e-4
    assert np.abs(wps[home_run[2], right] - home[right]).max() < 1e-4
    # Both hold still through the stall, for as long as drawn.
    assert np.abs(wps[stall[1]:stall[2] + 1] - wps[home_run[2]]).max() < 1e-12
    lo, hi = demo.ALOHA_STALL_S
    dt = 1.0 / rig.desc.policy_rate_hz
    assert lo - dt <= (stall[2] - stall[1] + 1) * dt <= hi + dt
    # Then the left arm moves and the right one stays home (it is there already).
    assert np.abs(wps[approach[2], left] - home[left]).max() > 0.1
    assert np.abs(wps[approach[1]:approach[2] + 1, right] - home[right]).max() < 1e-4
    # Training keeps only the left arm's part from both arms at home.
    assert plan.perturbed_until == approach[1]
    # Before the stall and after the left arm's approach, the plain plan's segments.
    plain_runs = _runs(plain.names)
    j = [r[0] for r in plain_runs].index("retreat")
    assert order[:i] == [r[0] for r in plain_runs[:j + 1]]
    assert order[i + 2:] == [r[0] for r in plain_runs[j + 1:]]


def test_aloha_stall_refuses_other_perturbations(rig) -> None:  # noqa: F811
    """A stall's perturbation runs past where the others' lessons start."""
    from tether_sim import demonstrator as demo

    home = rig.scene.home.copy()
    for other in ({"miss": np.random.default_rng(1)},
                  {"handoff_recentre": np.random.default_rng(1)},
                  {"correct": np.random.default_rng(1)}):
        with pytest.raises(demo.DemoError, match="hand-off stall|corrected approach"):
            demo.plan_aloha_transfer(rig.desc, rig.kin, _status((0.1, 0.5)), home,
                                     np.random.default_rng(0),
                                     stall=np.random.default_rng(5), **other)


def test_aloha_stall_durations_span_their_range() -> None:
    from tether_sim.demonstrator import ALOHA_STALL_S, aloha_stall_s

    rng = np.random.default_rng(0)
    s = np.array([aloha_stall_s(rng) for _ in range(400)])
    assert s.min() >= ALOHA_STALL_S[0] and s.max() <= ALOHA_STALL_S[1]
    assert s.max() - s.min() > 0.8 * (ALOHA_STALL_S[1] - ALOHA_STALL_S[0])


def test_handoff_stall_is_aloha_only() -> None:
    from tether_training.demos import DemoConfig

    with pytest.raises(ValueError, match="ALOHA task"):
        DemoConfig(task="pick_red_cube", episodes=1, out="x", handoff_stall_fraction=0.5)
    with pytest.raises(ValueError, match="expected 0..1"):
        DemoConfig(task="transfer_cube", episodes=1, out="x", handoff_stall_fraction=1.5)
    assert DemoConfig(task="transfer_cube", episodes=1, out="x",
                      handoff_stall_fraction=0.5).handoff_stall_fraction == 0.5
