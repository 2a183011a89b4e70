"""ALOHA correction demonstrations (`--correct-fraction` on transfer_cube): the right arm's
approach ends 1.5-4.5 cm beside above the grasp point, in any direction, then the hand moves at
the approach height to above the cube and only then descends; training drops the approach.
Plans with real MuJoCo kinematics (the demonstrator's IK) on the real ALOHA scene."""

from __future__ import annotations

import numpy as np
import pytest
from test_anchor_receiver import _runs, _status, rig  # noqa: F401  (fixture)
from test_demonstrator_handoff import plain_and_perturbed

RIGHT = 1


def _tcp(kin, wps: np.ndarray) -> np.ndarray:
    return np.array([kin.fk(RIGHT, q)[0] for q in wps])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_aloha_correction_arrives_above_the_cube_before_descending(rig, seed) -> None:  # noqa: F811
    from tether_sim import demonstrator as demo

    plain, plan = plain_and_perturbed(rig, seed, correct=np.random.default_rng([seed, 2]))
    assert "correct" not in plain.names and plain.perturbed_until == 0
    runs = _runs(plan.names)
    order = [r[0] for r in runs]
    assert order[:5] == ["start", "approach", "correct", "descend", "close"], order
    assert order.count("correct") == 1
    approach, corr, descend = runs[1], runs[2], runs[3]
    p = _tcp(rig.kin, plan.waypoints)
    # The same seeded variety: the descent ends where the plain plan's does.
    plain_descend = next(r for r in _runs(plain.names) if r[0] == "descend")
    grasp = _tcp(rig.kin, plain.waypoints)[plain_descend[2]]
    assert np.linalg.norm(p[descend[2]] - grasp) < 2e-3
    # The approach ends beside above the grasp point by ALOHA_CORRECT_M (IK tolerance on top).
    beside = p[approach[2], :2] - grasp[:2]
    lo, hi = demo.ALOHA_CORRECT_M
    assert lo - 2e-3 <= np.linalg.norm(beside) <= hi + 2e-3, beside
    # The correction is horizontal, at the approach height, and ends above the grasp point.
    z = p[approach[2], 2]
    assert z - grasp[2] > 0.05
    assert np.abs(p[corr[1]:corr[2] + 1, 2] - z).max() < 2e-3
    assert np.linalg.norm(p[corr[2], :2] - grasp[:2]) < 2e-3
    # Training drops the approach to the off point, and only it.
    assert plan.perturbed_until == corr[1]
    # After the correction the plan is the plain one's.
    after = len(plain.names) - plain_descend[1]
    assert plan.names[-after:] == plain.names[-after:]


def test_aloha_correction_offsets_point_every_way() -> None:
    """1.5-4.5 cm, in every direction: the learned arm's misses went to every side."""
    from tether_sim.demonstrator import ALOHA_CORRECT_M, aloha_correction_offset

    rng = np.random.default_rng(0)
    offs = np.array([aloha_correction_offset(rng) for _ in range(400)])
    r = np.linalg.norm(offs, axis=1)
    assert r.min() >= ALOHA_CORRECT_M[0] - 1e-12 and r.max() <= ALOHA_CORRECT_M[1] + 1e-12
    quadrant = (offs[:, 0] > 0) * 2 + (offs[:, 1] > 0)
    assert np.bincount(quadrant, minlength=4).min() > 60
    assert np.linalg.norm(offs.mean(0)) < 0.004      # no side preferred


def test_aloha_correction_refuses_other_perturbations(rig) -> None:  # noqa: F811
    """Each perturbation marks where its own lesson starts, so a plan carries one of them."""
    from tether_sim import demonstrator as demo

    home = rig.scene.home.copy()
    for other in ({"miss": np.random.default_rng(1)},
                  {"handoff_recentre": np.random.default_rng(1)}):
        with pytest.raises(demo.DemoError, match="corrected approach"):
            demo.plan_aloha_transfer(rig.desc, rig.kin, _status((0.1, 0.5)), home,
                                     np.random.default_rng(0),
                                     correct=np.random.default_rng(2), **other)
