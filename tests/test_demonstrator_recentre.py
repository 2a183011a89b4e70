"""Re-centring demonstrations (`--recentre-fraction`): the UR5e pick plan's descent ends
beside the grasp point, across the fingers' closing axis and a little above it; the hand then
moves over at that height, descends the rest and only then closes. Plans with real MuJoCo
kinematics (the demonstrator's IK); the run through the real stack is in
test_scripted_pick.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_demonstrator_correction import _status, _tcp, rig  # noqa: F401  (fixture)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recentre_moves_over_low_before_the_close(rig, seed) -> None:  # noqa: F811
    from tether_sim import demonstrator as demo

    desc, kin, home = rig
    cube_xy = np.array([0.5, -0.1 + 0.1 * seed])
    plan = demo.plan_ur5e_pick(desc, kin, _status(tuple(cube_xy)), home,
                               np.random.default_rng(seed),
                               recentre=np.random.default_rng([seed, 3]))
    names = np.array(plan.names)
    p = _tcp(kin, plan.waypoints)
    end_beside = np.flatnonzero(names == "descend_beside")[-1]
    recentre = np.flatnonzero(names == "recentre")
    end_descend = np.flatnonzero(names == "descend")[-1]
    first_close = np.flatnonzero(names == "close")[0]
    assert end_beside < recentre[0] and recentre[-1] < end_descend < first_close

    # The descent ends 1.5-3 cm beside the grasp point (4 mm grasp jitter and IK tolerance
    # on top), across the closing axis: the fingers close along the TCP's x axis, turned by
    # the grasp yaw (the test cube has yaw 0, so the grasp yaw is within 0.08 rad of 0).
    grasp = p[end_descend]
    beside = p[end_beside] - grasp
    assert 0.013 <= np.linalg.norm(beside[:2]) <= 0.032, beside
    assert abs(beside[0]) <= demo.RECENTRE_ALONG_M + 0.03 * math.sin(0.08) + 2e-3, beside
    assert demo.RECENTRE_DZ_M[0] - 2e-3 <= beside[2] <= demo.RECENTRE_DZ_M[1] + 2e-3, beside
    # Descending beside is vertical: it starts above where it ends.
    start_beside = np.flatnonzero(names == "descend_beside")[0]
    assert np.linalg.norm(p[start_beside, :2] - p[end_beside, :2]) < 0.004
    # The re-centring is horizontal, low, and ends above the grasp point.
    seg = p[end_beside:recentre[-1] + 1]
    assert np.abs(seg[:, 2] - p[end_beside, 2]).max() < 2e-3
    assert np.linalg.norm(p[recentre[-1], :2] - grasp[:2]) < 2e-3
    assert np.linalg.norm(grasp[:2] - cube_xy) < 0.007
    # Only the approach and the descent beside are the perturbation that training drops.
    assert plan.perturbed_until == recentre[0]
    assert set(names[1:plan.perturbed_until]) == {"approach", "descend_beside"}


def test_recentre_offset_is_across_the_closing_axis() -> None:
    """Either side, 1.5-3 cm across the axis the fingers close along (turned by the grasp
    yaw), at most RECENTRE_ALONG_M along it, 0.5-2 cm up."""
    from tether_sim.demonstrator import (
        RECENTRE_ACROSS_M, RECENTRE_ALONG_M, RECENTRE_DZ_M, grasp_yaw, recentre_offset, rot_z,
    )

    rng = np.random.default_rng(0)
    sides = set()
    for _ in range(200):
        yaw = rng.uniform(-math.pi, math.pi)
        off = recentre_offset(rng, yaw)
        along, across, _ = rot_z(grasp_yaw(yaw)).T @ np.array([off[0], off[1], 0.0])
        assert abs(along) <= RECENTRE_ALONG_M + 1e-12
        assert RECENTRE_ACROSS_M[0] - 1e-12 <= abs(across) <= RECENTRE_ACROSS_M[1] + 1e-12
        assert RECENTRE_DZ_M[0] <= off[2] <= RECENTRE_DZ_M[1]
        sides.add(bool(across > 0))
    assert sides == {True, False}


def test_a_miss_cannot_also_recentre(rig) -> None:  # noqa: F811
    from tether_sim import demonstrator as demo

    desc, kin, home = rig
    with pytest.raises(demo.DemoError, match="cannot also re-centre"):
        demo.plan_ur5e_pick(desc, kin, _status((0.5, 0.0)), home, np.random.default_rng(0),
                            miss=np.random.default_rng(1), recentre=np.random.default_rng(2))
