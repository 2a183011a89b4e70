"""Hand-off re-centring demonstrations (`--handoff-recentre-fraction`): ALOHA's transfer plan
lowers the cube 1.5-4 cm beside the hand-off point; the right arm then moves it over at the
release height to the point and only then opens. Plans with real MuJoCo kinematics (the
demonstrator's IK) on the real ALOHA scene."""

from __future__ import annotations

import numpy as np
import pytest
from test_anchor_receiver import _runs, _status, rig  # noqa: F401  (fixture)

RIGHT = 1


def _tcp(kin, arm: int, wps: np.ndarray) -> np.ndarray:
    return np.array([kin.fk(arm, q)[0] for q in wps])


def plain_and_perturbed(rig, seed: int, **perturbation):
    """One seeded scene's transfer plan without, then with, a perturbation's generator (the
    same seeded variety otherwise)."""
    from tether_sim import demonstrator as demo

    cube_xy = (0.06 + 0.05 * seed, 0.45 + 0.04 * seed)
    home = rig.scene.home.copy()
    return [demo.plan_aloha_transfer(rig.desc, rig.kin, _status(cube_xy), home,
                                     np.random.default_rng(seed), **kw)
            for kw in ({}, perturbation)]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_handoff_recentre_moves_the_cube_over_before_the_release(rig, seed) -> None:  # noqa: F811
    from tether_sim import demonstrator as demo

    plain, plan = plain_and_perturbed(rig, seed, handoff_recentre=np.random.default_rng([seed, 4]))
    assert plain.perturbed_until == 0 and "recentre_place" not in plain.names
    runs = _runs(plan.names)
    order = [r[0] for r in runs]
    i = order.index("recentre_place")
    assert order[i - 1] == "lower" and order[i + 1] == "open", order
    assert order.count("recentre_place") == 1
    lower, over = runs[i - 1], runs[i]
    p = _tcp(rig.kin, RIGHT, plan.waypoints)
    # Without it, the same seed releases at the drop point: the move over ends there.
    q = _tcp(rig.kin, RIGHT, plain.waypoints)
    plain_lower = next(r for r in _runs(plain.names) if r[0] == "lower"
                       and r[1] > plain.names.index("carry"))
    drop = q[plain_lower[2]]
    assert np.linalg.norm(p[over[2]] - drop) < 2e-3
    beside = p[lower[2]] - drop
    lo, hi = demo.HANDOFF_OFF_M
    assert lo - 2e-3 <= np.linalg.norm(beside[:2]) <= hi + 2e-3, beside
    assert abs(beside[2]) < 2e-3, "lowered to the release height"
    # The move over is horizontal, at the release height, with the gripper still closed.
    seg = p[lower[2]:over[2] + 1]
    assert np.abs(seg[:, 2] - drop[2]).max() < 2e-3
    g = rig.kin.arms[RIGHT].gripper
    assert np.ptp(plan.waypoints[over[1]:over[2] + 1, g]) < 1e-9
    assert plan.waypoints[over[2], g] < plan.waypoints[0, g]
    # Training drops the perturbation: the pick and the lowering beside the point.
    assert plan.perturbed_until == over[1]
    # After the release the plan is the plain one's: the left arm's pick at the hand-off.
    after = len(plan.names) - next(i for i, n in enumerate(plan.names) if n == "retreat")
    assert plan.names[-after:] == plain.names[-after:]


def test_handoff_offset_ranges_and_directions() -> None:
    from tether_sim.demonstrator import HANDOFF_OFF_M, handoff_offset

    rng = np.random.default_rng(0)
    offs = np.array([handoff_offset(rng) for _ in range(400)])
    r = np.linalg.norm(offs, axis=1)
    assert HANDOFF_OFF_M[0] - 1e-12 <= r.min() and r.max() <= HANDOFF_OFF_M[1] + 1e-12
    quadrants = {(bool(x > 0), bool(y > 0)) for x, y in offs}
    assert len(quadrants) == 4
    assert abs(float(np.mean(np.arctan2(offs[:, 1], offs[:, 0])))) < 0.3   # no one side


def test_handoff_recentre_is_aloha_only() -> None:
    from tether_training.demos import DemoConfig

    with pytest.raises(ValueError, match="ALOHA task"):
        DemoConfig(task="pick_red_cube", episodes=1, out="x", handoff_recentre_fraction=0.5)
    with pytest.raises(ValueError, match="expected 0..1"):
        DemoConfig(task="transfer_cube", episodes=1, out="x", handoff_recentre_fraction=1.5)
    assert DemoConfig(task="transfer_cube", episodes=1, out="x",
                      handoff_recentre_fraction=0.5).handoff_recentre_fraction == 0.5


def test_every_scene_with_a_plain_plan_has_a_handoff_recentre_plan(rig) -> None:  # noqa: F811
    """Over 30 scenes drawn as the sim's reset draws them (cube position and yaw): where the
    plain transfer plans, the hand-off re-centring one does too. Warm-started IK after the
    move over can miss the top-down retreat by a few mrad (3 of 28 episodes in session 26's
    recording); the planner then draws another offset (HANDOFF_TRIES)."""
    import math

    from tether_sim import demonstrator as demo
    from tether_sim.ik import IkError

    r = np.random.default_rng(0)
    planned = 0
    for seed in range(30):
        st = _status((r.uniform(0.05, 0.2), r.uniform(0.4, 0.6)))
        yaw = r.uniform(-math.pi, math.pi)
        st.objects[0].pose.rotation.w, st.objects[0].pose.rotation.z = \
            math.cos(yaw / 2), math.sin(yaw / 2)
        home = rig.scene.home.copy()
        try:
            demo.plan_aloha_transfer(rig.desc, rig.kin, st, home, np.random.default_rng(seed))
        except IkError:
            continue          # the plain plan's own misses (about 1 in 20) are not this one's
        planned += 1
        plan = demo.plan_aloha_transfer(rig.desc, rig.kin, st, home, np.random.default_rng(seed),
                                        handoff_recentre=np.random.default_rng([seed, 4]))
        assert "recentre_place" in plan.names
    assert planned >= 25
