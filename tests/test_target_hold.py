"""Holding the VLM's target while an open hand covers the object (`tether_expert.target_hold`,
`ServiceConfig.target_hold_m`, `tether eval --target-hold`): far from the target a short median
filter, near it the held value, closed grippers get the fresh estimate, a new episode forgets,
non-finite targets are never held, and bad settings are refused where they are given."""

from __future__ import annotations

import numpy as np
import pytest

OPEN, CLOSED = 0.04, 0.025     # UR5e finger opening, m (a 5 cm cube holds it at about 0.025)


def _state(hand_xy, grip: float, hand_z: float = 0.1):
    """A canonical UR5e-like state (one arm block) and its normalisation."""
    from tether_expert.normalize import NormStats

    state = np.zeros(80)
    state[7:10] = [*hand_xy, hand_z]
    state[16] = grip
    stats = NormStats(np.zeros(80), np.full(80, 0.04))
    return state, stats.normalize(state)


def _t(x, y):
    return np.array([x, y, 1.0, 0.0])


def test_held_near_the_hand_filtered_far_from_it_and_forgotten_per_episode() -> None:
    from tether_expert.target_hold import TargetHold

    hold = TargetHold(0.08, window=3)
    far = _state((0.30, 0.30), OPEN)
    # far away: the median of the last 3 estimates (one 10 cm outlier does not pass)
    got = [hold.apply("r", k, "pick", _t(*xy), *far, (0,))
           for k, xy in enumerate([(0.50, 0.00), (0.60, 0.10), (0.51, 0.01)])]
    np.testing.assert_allclose(got[0][:2], [0.50, 0.00])
    np.testing.assert_allclose(got[2][:2], [0.51, 0.01], atol=1e-6)
    assert hold.held == 0
    # the open hand 3 cm from the held target: the estimate jumps, the served target does not
    near = _state((0.53, 0.02), OPEN)
    for k, xy in enumerate([(0.58, -0.04), (0.47, 0.06)], start=3):
        np.testing.assert_allclose(hold.apply("r", k, "pick", _t(*xy), *near, (0,))[:2],
                                   [0.51, 0.01], atol=1e-6)
    assert hold.held == 2
    # gripper closed (carrying): the fresh estimate, untouched, and nothing is remembered
    closed = _state((0.53, 0.02), CLOSED)
    np.testing.assert_allclose(hold.apply("r", 5, "pick", _t(0.45, 0.2), *closed, (0,))[:2],
                               [0.45, 0.2], atol=1e-6)
    np.testing.assert_allclose(hold.apply("r", 6, "pick", _t(0.58, 0.0), *near, (0,))[:2],
                               [0.51, 0.01], atol=1e-6)
    # another robot has its own memory
    np.testing.assert_allclose(hold.apply("q", 6, "pick", _t(0.58, 0.0), *near, (0,))[:2],
                               [0.58, 0.0], atol=1e-6)
    # a new episode: the step went back, or the instruction changed
    np.testing.assert_allclose(hold.apply("r", 0, "pick", _t(0.58, 0.0), *near, (0,))[:2],
                               [0.58, 0.0], atol=1e-6)
    hold.apply("r", 1, "pick", _t(0.58, 0.0), *near, (0,))
    np.testing.assert_allclose(hold.apply("r", 2, "place", _t(0.40, 0.1), *near, (0,))[:2],
                               [0.40, 0.1], atol=1e-6)
    # no target: none; a non-finite one goes through (sampling rejects it) and is never held
    assert hold.apply("r", 3, "place", None, *near, (0,)) is None
    bad = hold.apply("r", 4, "place", np.array([np.nan, 0, 1, 0]), *far, (0,))
    assert np.isnan(bad[0])
    np.testing.assert_allclose(hold.apply("r", 5, "place", _t(0.41, 0.1), *far, (0,))[:2],
                               [0.405, 0.1], atol=1e-6)


def test_bad_settings_are_refused() -> None:
    from tether_expert.service import ServiceConfig
    from tether_expert.target_hold import TargetHold
    from tether_training.evaluate import EvalConfig

    for bad in (0.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="radius"):
            TargetHold(bad)
    with pytest.raises(ValueError, match="window"):
        TargetHold(0.08, window=0)
    with pytest.raises(ValueError, match="target_hold_m"):
        ServiceConfig(model_id="tiny", vlm_model="tiny", target_hold_m=-1.0)
    with pytest.raises(ValueError, match="target_hold_m"):
        EvalConfig(checkpoint="x", tasks=("pick_cube",), target_hold_m=float("inf"))
