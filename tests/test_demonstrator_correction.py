"""Correction demonstrations (`--correct-fraction`): the UR5e pick plan's approach ends short
of the grasp point along the travel and to a side, then the hand moves at the approach height
to above the cube, and only then descends. Plans with real MuJoCo kinematics (the demonstrator's
IK); the run through the real stack is in test_scripted_pick.py."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="module")
def rig():
    from tether_sim.embodiment import describe_scene
    from tether_sim.gateway import build_scene
    from tether_sim.ik import Kinematics

    scene = build_scene("ur5e")
    desc = describe_scene(scene, width=64, height=64, camera_rate_hz=10, control_rate_hz=500)
    return desc, Kinematics(desc), scene.home.copy()


def _status(cube_xy: tuple[float, float]):
    from tether_schemas import EpisodeStatus
    from tether_sim.ur5e import BIN_CENTER, BIN_HALF, BIN_WALL_HALF_Z, CUBE_HALF

    st = EpisodeStatus(instruction="pick up the red cube and place it in the grey bin")
    for name, xy, z, half in (("red_cube", cube_xy, CUBE_HALF, (CUBE_HALF,) * 3),
                              ("bin", BIN_CENTER, BIN_WALL_HALF_Z,
                               (BIN_HALF, BIN_HALF, BIN_WALL_HALF_Z))):
        o = st.objects.add(name=name)
        o.pose.translation.x, o.pose.translation.y, o.pose.translation.z = *xy, z
        o.pose.rotation.w = 1.0
        o.half_extents.x, o.half_extents.y, o.half_extents.z = half
    return st


def _tcp(kin, wps: np.ndarray) -> np.ndarray:
    return np.array([kin.fk(0, q)[0] for q in wps])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_correction_arrives_above_the_cube_before_descending(rig, seed) -> None:
    from tether_sim import demonstrator as demo

    desc, kin, home = rig
    cube_xy = np.array([0.5, -0.1 + 0.1 * seed])
    st = _status(tuple(cube_xy))
    start = kin.fk(0, home)[0][:2]
    plan = demo.plan_ur5e_pick(desc, kin, st, home, np.random.default_rng(seed),
                               correct=np.random.default_rng([seed, 2]))
    names = np.array(plan.names)
    assert "correct" in names and "descend" in names
    p = _tcp(kin, plan.waypoints)
    end_approach = np.flatnonzero(names == "approach")[-1]
    end_correct = np.flatnonzero(names == "correct")[-1]
    first_descend = np.flatnonzero(names == "descend")[0]
    assert end_correct < first_descend

    # The approach ends 2-9 cm short along the travel and at most 4 cm to a side (IK
    # tolerance and the grasp point's 4 mm jitter on top).
    u = (cube_xy - start) / np.linalg.norm(cube_xy - start)
    miss = p[end_approach, :2] - cube_xy
    along, across = float(miss @ u), float(u[0] * miss[1] - u[1] * miss[0])
    assert -0.095 <= along <= -0.015, along
    assert abs(across) <= 0.045, across
    # The correction is horizontal, at the approach height, and ends above the grasp point.
    z_approach = p[end_approach, 2]
    corr = p[end_approach:end_correct + 1]
    assert np.abs(corr[:, 2] - z_approach).max() < 2e-3
    assert np.linalg.norm(p[end_correct, :2] - cube_xy) < 0.007
    # Nothing below the approach height until then; the descent goes down to the cube.
    assert p[:end_correct + 1, 2].min() > z_approach - 2e-3
    assert z_approach - p[np.flatnonzero(names == "descend")[-1], 2] > 0.05


def test_without_correction_the_approach_ends_above_the_cube(rig) -> None:
    """No `correct` generator: no correct segment, and the approach ends above the grasp
    point."""
    from tether_sim import demonstrator as demo

    desc, kin, home = rig
    st = _status((0.5, 0.0))
    a = demo.plan_ur5e_pick(desc, kin, st, home, np.random.default_rng(5))
    assert "correct" not in a.names
    p = _tcp(kin, a.waypoints)
    end_approach = np.flatnonzero(np.array(a.names) == "approach")[-1]
    assert np.linalg.norm(p[end_approach, :2] - (0.5, 0.0)) < 0.007


def test_correction_offset_stays_short_of_the_start() -> None:
    """Never past the start of the travel (a short travel gets a shorter offset), and always
    backwards along it."""
    from tether_sim.demonstrator import CORRECT_ACROSS_M, CORRECT_SHORT_M, correction_offset

    rng = np.random.default_rng(0)
    for _ in range(200):
        start = rng.uniform(-0.5, 0.5, 2)
        goal = start + rng.uniform(-0.3, 0.3, 2)
        off = correction_offset(rng, start, goal)
        d = goal - start
        u = d / np.linalg.norm(d)
        along = float(off @ u)
        assert -CORRECT_SHORT_M[1] - 1e-12 <= along <= 0.0
        assert -along <= 0.8 * np.linalg.norm(d) + 1e-12
        assert abs(u[0] * off[1] - u[1] * off[0]) <= CORRECT_ACROSS_M + 1e-12
