"""`tether eval`'s measures without processes: the Wilson interval, where an episode's gripper
first closed and how often it closed (`evaluate.Progress`, `Cell.summary`), and the episode
trace (`trace.EpisodeTrace`), on the real UR5e scene's kinematics.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from tether_training.eval_table import wilson_interval


# -- statistics (no processes) -------------------------------------------------------------
def test_wilson_interval() -> None:
    # Reference values (z = 1.96), worked by hand from (p + z^2/2n +- z sqrt(p(1-p)/n + z^2/4n^2))
    # / (1 + z^2/n).
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.27753, abs=1e-4)
    lo, hi = wilson_interval(5, 10)
    assert (lo, hi) == (pytest.approx(0.23659, abs=1e-4), pytest.approx(0.76341, abs=1e-4))
    lo, hi = wilson_interval(10, 10)
    assert lo == pytest.approx(0.72247, abs=1e-4) and hi == 1.0
    lo, hi = wilson_interval(81, 100)
    assert (lo, hi) == (pytest.approx(0.72221, abs=1e-4), pytest.approx(0.87485, abs=1e-4))
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_progress_records_where_the_gripper_first_closed() -> None:
    """`tether eval`: at the first poll where the gripper has closed a tenth of its range, the
    tool's horizontal distance to the named cube and which cube was nearest; later closes do
    not overwrite it. Real UR5e kinematics; cubes placed around the tool at home."""
    from tether_schemas import EpisodeStatus
    from tether_sim.embodiment import describe_scene
    from tether_sim.gateway import build_scene
    from tether_sim.ik import Kinematics
    from tether_training.evaluate import Cell, EpisodeResult, Progress, format_table

    scene = build_scene("ur5e")
    kin = Kinematics(describe_scene(scene, width=64, height=64, camera_rate_hz=10,
                                    control_rate_hz=500))
    home = scene.home.copy()
    tool = kin.fk(0, home)[0]
    st = EpisodeStatus(instruction="pick up the green cube and place it in the grey bin")
    # red right under the tool, green (the named one) 10 cm away
    for name, dx in (("red_cube", 0.0), ("green_cube", 0.10), ("bin", 0.3)):
        o = st.objects.add(name=name)
        o.pose.translation.x, o.pose.translation.y = tool[0] + dx, tool[1]
        o.pose.translation.z = 0.025
        o.pose.rotation.w = 1.0
    p = Progress(kin, st)
    p.update(st, home)
    assert p.first_close_nearest is None
    g = kin.arms[0].gripper
    closed = home.copy()
    closed[g] -= 0.5 * (kin.upper[g] - kin.lower[g])
    p.update(st, closed)
    assert p.first_close_nearest == "red_cube"
    assert p.first_close_named_m == pytest.approx(0.10, abs=1e-6)
    # closed where it started, 10 cm short of the green cube along the way there
    assert p.first_close_along_m == pytest.approx(-0.10, abs=1e-6)
    assert p.first_close_across_m == pytest.approx(0.0, abs=1e-6)
    moved = closed.copy()
    moved[0] += 0.3
    p.update(st, moved)                        # still closed, elsewhere: the first stays
    assert p.first_close_nearest == "red_cube"
    # Closes are counted with hysteresis: a gripper just above the close threshold has not
    # reopened; back near its start it has, and the next close is a second one (a retry).
    assert p.closes == 1
    span = kin.upper[g] - kin.lower[g]
    for frac, closes in ((0.08, 1), (0.5, 1), (0.02, 1), (0.5, 2), (0.0, 2)):
        q = home.copy()
        q[g] -= frac * span
        p.update(st, q)
        assert p.closes == closes, (frac, p.closes)
    assert p.closes_by_arm == {0: 2} and p.regrasps == 1
    # The tool's speed at the first close, over the poll before it: zero when only the
    # gripper moved, the FK distance over the interval when the arm was still moving.
    assert p.first_close_speed_m_s == pytest.approx(0.0, abs=1e-9)
    p2 = Progress(kin, st)
    p2.update(st, home, t=10.0)
    swung = closed.copy()
    swung[0] += 0.05
    p2.update(st, swung, t=10.5)
    step = np.linalg.norm(kin.fk(0, swung)[0] - tool)
    assert step > 0.01
    assert p2.first_close_speed_m_s == pytest.approx(step / 0.5, rel=1e-6)
    # The miss split of a swing: the travel is +x (towards green), so the closed tool's miss
    # is its x offset from green along it and its y offset across it (left is +y).
    at = kin.fk(0, swung)[0]
    assert abs(at[1] - tool[1]) > 0.005
    assert p2.first_close_along_m == pytest.approx(at[0] - (tool[0] + 0.10), abs=1e-6)
    assert p2.first_close_across_m == pytest.approx(at[1] - tool[1], abs=1e-6)
    # A target under the tool's start gives no direction to split along.
    st_red = EpisodeStatus()
    st_red.CopyFrom(st)
    st_red.instruction = "pick up the red cube and place it in the grey bin"
    p3 = Progress(kin, st_red)
    p3.update(st_red, home)
    p3.update(st_red, closed)
    assert p3.first_close_named_m == pytest.approx(0.0, abs=1e-6)
    assert p3.first_close_along_m is None and p3.first_close_across_m is None
    c = Cell("pick_cube", "original", [
        EpisodeResult("pick_cube", "original", "x", 1, False, None, first_close_named_m=0.10,
                      first_close_nearest="red_cube", target="green_cube", closes=2, regrasps=1,
                      first_close_speed_m_s=0.03, first_close_along_m=-0.08,
                      first_close_across_m=0.06),
        EpisodeResult("pick_cube", "original", "x", 2, True, 9.0, first_close_named_m=0.01,
                      first_close_nearest="green_cube", target="green_cube", closes=3, regrasps=2,
                      first_close_speed_m_s=0.01, first_close_along_m=0.0,
                      first_close_across_m=-0.01),
        EpisodeResult("pick_cube", "original", "x", 3, False, None)])
    s = c.summary()
    assert (s["closed"], s["first_close_on_named"], s["first_close_nearest_named"]) == (2, 1, 1)
    assert s["first_close_named_m_median"] == pytest.approx(0.055)
    assert s["first_close_speed_m_s_median"] == pytest.approx(0.02)
    assert s["first_close_along_m_median"] == pytest.approx(-0.04)
    assert s["first_close_across_abs_m_median"] == pytest.approx(0.035)
    assert (s["regrasped"], s["regrasped_successes"]) == (2, 1)
    # no served targets logged: no column for them
    assert s["served_target_error_m_median"] is None
    assert "served target" not in format_table([c])
    c.results[0].served_target_error_m, c.results[0].served_target_along_m = 0.03, -0.02
    c.results[1].served_target_error_m = 0.05
    s = c.summary()
    assert s["served_target_error_m_median"] == pytest.approx(0.04)
    assert s["served_target_along_m_median"] == pytest.approx(-0.02)
    table = format_table([c])
    assert "served target error / along (median)" in table and "4.0 / -2.0 cm" in table
    assert "served yaw error (median)" in table and s["served_target_yaw_deg_median"] is None
    c.results[1].served_target_yaw_deg = 31.0
    assert c.summary()["served_target_yaw_deg_median"] == pytest.approx(31.0)
    assert "31 deg" in format_table([c])
    # how the stack ran: chunks per episode, the policy delay, stale chunks, limit violations
    for r, (chunks, delay, stale, viol) in zip(c.results, ((105, 4.0, 0, 0), (48, 9.0, 2, 0),
                                                          (90, None, 1, 3))):
        r.chunks_received, r.measured_delay_steps_p50 = chunks, delay
        r.stale_chunks, r.limit_violations = stale, viol
    s = c.summary()
    assert s["chunks_received_mean"] == pytest.approx(81.0)
    assert s["measured_delay_steps_median"] == pytest.approx(6.5)
    assert (s["stale_chunks"], s["limit_violations"]) == (3, 3)
    header, row = format_table([c]).splitlines()[:2]
    cols = [h.strip() for h in header.split("  ") if h.strip()]
    vals = [v.strip() for v in row.split("  ") if v.strip()]
    at = cols.index("chunks/ep")
    assert cols[at:at + 4] == ["chunks/ep", "delay p50 (steps)", "stale", "viol"]
    assert vals[at:at + 4] == ["81.0", "6.5", "3", "3"]
    # and what ran beside it: the most CPU outside the stack in any episode (host_cpu)
    assert s["other_cpu_cores_max"] is None and vals[at + 4] == "-"
    c.results[0].other_cpu_cores, c.results[2].other_cpu_cores = 0.04, 1.236
    s = c.summary()
    assert s["other_cpu_cores_max"] == 1.24
    header, row = format_table([c]).splitlines()[:2]
    vals = [v.strip() for v in row.split("  ") if v.strip()]
    assert cols[at + 4] == "other CPU (max)" and vals[at + 4] == "1.24"


def test_progress_records_how_far_the_closing_tool_was_turned_off_the_cube_faces() -> None:
    """At the first close: the tool's yaw turn since the start against the named cube's yaw,
    modulo a quarter turn (0-45 deg). Real UR5e kinematics: its last joint turns the tool
    about the vertical, so turning it by the cube's yaw, one way, lines the fingers up."""
    import math

    from tether_schemas import EpisodeStatus
    from tether_sim.embodiment import describe_scene
    from tether_sim.gateway import build_scene
    from tether_sim.ik import Kinematics
    from tether_training.evaluate import Cell, EpisodeResult, Progress, format_table

    scene = build_scene("ur5e")
    kin = Kinematics(describe_scene(scene, width=64, height=64, camera_rate_hz=10,
                                    control_rate_hz=500))
    home = scene.home.copy()
    tool = kin.fk(0, home)[0]
    arm = kin.arms[0]
    g, wrist = arm.gripper, arm.joints[-1]

    def off(cube_deg: float, turn_deg: float) -> float:
        st = EpisodeStatus(instruction="pick up the green cube and place it in the grey bin")
        o = st.objects.add(name="green_cube")
        o.pose.translation.x, o.pose.translation.y, o.pose.translation.z = *tool[:2], 0.025
        a = math.radians(cube_deg)
        o.pose.rotation.w, o.pose.rotation.z = math.cos(a / 2), math.sin(a / 2)
        p = Progress(kin, st)
        p.update(st, home)
        q = home.copy()
        q[wrist] += math.radians(turn_deg)
        p.update(st, q)                       # turned, still open: no close yet
        assert p.first_close_yaw_off_deg is None
        q[g] -= 0.5 * (kin.upper[g] - kin.lower[g])
        p.update(st, q)
        return p.first_close_yaw_off_deg

    assert off(0, 0) == pytest.approx(0.0, abs=1e-6)
    assert off(30, 0) == pytest.approx(30.0, abs=1e-6)
    assert off(80, 0) == pytest.approx(10.0, abs=1e-6)     # a cube's quarter-turn symmetry
    assert off(-44, 0) == pytest.approx(44.0, abs=1e-6)
    lined, crossed = sorted((off(30, 30), off(30, -30)))
    assert lined == pytest.approx(0.0, abs=1e-4) and crossed == pytest.approx(30.0, abs=1e-4)
    c = Cell("pick_cube", "original", [
        EpisodeResult("pick_cube", "original", "x", s, False, None, first_close_named_m=0.02,
                      first_close_yaw_off_deg=d) for s, d in ((1, 5.0), (2, 35.0), (3, None))])
    assert c.summary()["first_close_yaw_off_deg_median"] == pytest.approx(20.0)
    header, row = format_table([c]).splitlines()[:2]
    cols = [h.strip() for h in header.split("  ") if h.strip()]
    vals = [v.strip() for v in row.split("  ") if v.strip()]
    assert vals[cols.index("yaw off faces (median)")] == "20 deg"


def test_progress_records_which_arms_held_the_target_aloft() -> None:
    """ALOHA's transfer: the reaching arm lifts the cube, the receiving arm lifts it after
    the hand-off. An arm counts once its gripper is closed within HELD_M of the cube raised
    LIFTED_M off its start; an open arm beside it, or a closed one far away, does not. Real
    ALOHA kinematics."""
    from tether_schemas import EpisodeStatus
    from tether_sim.embodiment import describe_scene
    from tether_sim.gateway import build_scene
    from tether_sim.ik import Kinematics
    from tether_training.evaluate import (HELD_M, LIFTED_M, Cell, EpisodeResult, Progress,
                                          format_table)

    scene = build_scene("aloha")
    kin = Kinematics(describe_scene(scene, width=64, height=64, camera_rate_hz=10,
                                    control_rate_hz=500))
    assert len(kin.arms) == 2
    home = scene.home.copy()
    st = EpisodeStatus(instruction="transfer the red cube to the green square on the left "
                                   "side of the table")
    cube = st.objects.add(name="red_cube")
    cube.pose.rotation.w = 1.0

    def put(xyz) -> None:
        cube.pose.translation.x, cube.pose.translation.y, cube.pose.translation.z = xyz

    put((0.0, 0.5, 0.02))
    p = Progress(kin, st)
    p.update(st, home)
    closed = {i: home.copy() for i in kin.arms}
    for i, arm in kin.arms.items():
        g = arm.gripper
        closed[i][g] -= 0.5 * (kin.upper[g] - kin.lower[g])
    tool = {i: kin.fk(i, home)[0] for i in kin.arms}
    # Raised under arm 1's open hand: nobody holds it.
    put(tool[1] + [0.0, 0.0, -0.01])
    assert tool[1][2] - 0.01 - 0.02 >= LIFTED_M
    p.update(st, home)
    assert p.lifted_by == set()
    # Arm 1 closed on it: held. Arm 0 closed, but far from it: not.
    both = closed[1].copy()
    both[kin.arms[0].gripper] = closed[0][kin.arms[0].gripper]
    assert np.linalg.norm(tool[0] - tool[1]) > 3 * HELD_M
    p.update(st, both)
    assert p.lifted_by == {1}
    # Set down on the table by arm 1: lifting nothing more. Then raised in arm 0's hand.
    put((0.0, 0.5, 0.02))
    p.update(st, both)
    put(tool[0] + [0.0, 0.0, -HELD_M / 2])
    p.update(st, both)
    assert p.lifted_by == {0, 1}
    # A hand-off closes each arm once: two closes, no regrasp. Arm 1 reopening and closing
    # again is one.
    assert (p.closes, p.closes_by_arm, p.regrasps) == (2, {0: 1, 1: 1}, 0)
    reopened = both.copy()
    reopened[kin.arms[1].gripper] = home[kin.arms[1].gripper]
    p.update(st, reopened)
    p.update(st, both)
    assert (p.closes, p.closes_by_arm, p.regrasps) == (3, {0: 1, 1: 2}, 1)

    c = Cell("transfer_cube", "original", [
        EpisodeResult("transfer_cube", "original", "x", 1, True, 20.0, lifted_by=(0, 1),
                      closes=2),
        EpisodeResult("transfer_cube", "original", "x", 2, False, None, lifted_by=(1,),
                      closes=3, regrasps=1),
        EpisodeResult("transfer_cube", "original", "x", 3, False, None)])
    assert c.summary()["lifted_by_arm"] == {"0": 1, "1": 2}
    # the clean transfer's two closes are no regrasp
    assert (c.summary()["regrasped"], c.summary()["regrasped_successes"]) == (1, 0)
    assert "0: 1, 1: 2" in format_table([c])
    assert Cell("t", "original", [EpisodeResult("t", "original", "x", 1, False, None)]
                ).summary()["lifted_by_arm"] == {}


def test_episode_trace_records_the_gripper_path_and_plots_it(tmp_path) -> None:
    """`tether eval --traces`: joint states thinned to the trace rate, the tool point from the
    sim's own FK, the objects at every poll, a JSON file and a PNG."""
    from tether_schemas import EpisodeStatus
    from tether_sim.embodiment import describe_scene
    from tether_sim.gateway import build_scene
    from tether_sim.ik import Kinematics
    from tether_training.trace import EpisodeTrace

    scene = build_scene("ur5e")
    kin = Kinematics(describe_scene(scene, width=64, height=64, camera_rate_hz=10,
                                    control_rate_hz=500))
    st = EpisodeStatus(instruction="pick up the red cube and place it in the grey bin")
    for name, (x, y, z) in (("red_cube", (0.5, 0.0, 0.025)), ("bin", (0.45, 0.35, 0.015))):
        o = st.objects.add(name=name)
        o.pose.translation.x, o.pose.translation.y, o.pose.translation.z = x, y, z
        o.pose.rotation.w = 1.0
        o.half_extents.x = o.half_extents.y = o.half_extents.z = 0.025
    trace = EpisodeTrace(kin, st, rate_hz=1000.0,
                         asked="kindly lift the red brick and drop it in the box")
    home = scene.home.copy()
    moved = home.copy()
    moved[0] += 0.3                                  # shoulder pan
    trace.on_state(home)
    trace.on_status(st)
    time.sleep(0.01)
    trace.on_state(moved)
    trace.on_state(moved)                            # within 1 ms of the last: thinned out
    st.objects[0].pose.translation.z = 0.1           # the cube got lifted
    trace.on_status(st)
    png = trace.write(tmp_path, "pick_cube-original-7", "a title")
    d = json.loads((tmp_path / "pick_cube-original-7-trace.json").read_text())
    assert len(d["t"]) == len(d["q"]) == 2 and d["t"][1] > d["t"][0]
    assert d["instruction"] == st.instruction and d["asked"].startswith("kindly lift")
    np.testing.assert_allclose(d["tcp"]["0"][0], kin.fk(0, home)[0], atol=1e-4)
    np.testing.assert_allclose(d["tcp"]["0"][1], kin.fk(0, moved)[0], atol=1e-4)
    assert np.linalg.norm(np.subtract(d["tcp"]["0"][1], d["tcp"]["0"][0])) > 0.05
    assert d["objects_start"]["red_cube"]["pos"] == pytest.approx([0.5, 0.0, 0.025])
    assert [o["red_cube"][2] for o in d["objects"]] == pytest.approx([0.025, 0.1])
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_a_demonstrated_aloha_grasp_reads_square_to_the_faces() -> None:
    """ALOHA's hand points forward at home and straight down at a grasp (its x axis vertical):
    the demonstrator's transfer plans, for cubes turned -38 to +62 deg, close within its grasp
    jitter (0.08 rad) of square to the faces, and Progress reads that, not the 29-39 deg that
    the x axis's yaw alone read."""
    import math

    from test_anchor_yaw import _status
    from tether_sim.demonstrator import plan_aloha_transfer
    from tether_sim.embodiment import describe_scene
    from tether_sim.gateway import build_scene
    from tether_sim.ik import Kinematics
    from tether_training.evaluate import Progress

    scene = build_scene("aloha")
    desc = describe_scene(scene, width=64, height=64, camera_rate_hz=10, control_rate_hz=500)
    kin = Kinematics(desc)
    for deg in (-38.0, -12.0, 7.0, 30.0, 62.0):
        st = _status(math.radians(deg))
        plan = plan_aloha_transfer(desc, kin, st, scene.home.copy(), np.random.default_rng(0))
        p = Progress(kin, st)
        closed = None
        for q in plan.waypoints:
            p.update(st, q)
            if p.first_close_yaw_off_deg is not None:
                closed = p.first_close_yaw_off_deg
                break
        assert closed is not None, deg
        assert closed <= math.degrees(0.08) + 0.5, (deg, closed)


def test_yaw_error_is_the_quarter_turn_difference() -> None:
    from tether_training.served_target import yaw_error_deg

    def feats(deg):
        a = np.radians(np.asarray(deg, float))
        return np.stack([np.cos(4 * a), np.sin(4 * a)], 1)

    got = yaw_error_deg(feats([10, 44, -44, 30]), feats([0, -44, 44, 120]))
    assert np.allclose(got, [10, 2, 2, 0], atol=1e-6), got


def test_served_targets_split_the_target_error_from_the_reach(tmp_path) -> None:
    """`tether eval --traces`: the expert's --target-log lines of the episode's robot and time
    window, before the first close, against the named object: the first chunk's error, the
    median, and the median along the tool's travel (negative: the target itself was short)."""
    from tether_training.served_target import read_lines, summarise

    log_path = tmp_path / "served.jsonl"
    cube = np.array([0.5, 0.1])
    rows = [  # (t_wall, robot, target xy)
        (9.0, "r0", (0.0, 0.0)),            # before the episode
        (10.0, "r0", (0.46, 0.1)),          # 4 cm short along the travel from (0, 0.1)
        (11.0, "other", (0.0, 0.0)),        # another robot
        (12.0, "r0", (0.48, 0.13)),         # 2 cm short, 3 cm to a side
        (13.0, "r0", (0.49, 0.1)),
        (20.0, "r0", (0.2, 0.1)),           # after the first close
    ]
    with log_path.open("w") as f:
        for t, robot, xy in rows:
            f.write(json.dumps({"t_wall": t, "robot": robot, "step": 0,
                                "target": [*xy, 1.0, 0.0]}) + "\n")
        f.write('{"t_wall": 14.0, "robot": "r0", "targ\n')    # cut off by a stopping service
    lines = read_lines(log_path, "r0", 10.0, 30.0)
    assert [ln["t_wall"] for ln in lines] == [10.0, 12.0, 13.0, 20.0]
    s = summarise(lines, cube, travel_from_xy=(0.0, 0.1), first_close_wall=15.0)
    assert s.chunks == 3
    assert s.error_first_m == pytest.approx(0.04)
    assert s.error_median_m == pytest.approx(float(np.hypot(0.02, 0.03)))
    assert s.along_median_m == pytest.approx(-0.02)
    assert summarise(lines, cube, first_close_wall=5.0) is None
    assert summarise(lines, cube).chunks == 4 and summarise(lines, cube).along_median_m is None
    assert read_lines(tmp_path / "missing.jsonl", "r0", 0, 1) == []
    # The yaw features (every line says yaw 0) against the cube's: 0-45 deg, quarter turns.
    assert s.yaw_median_deg is None
    for true_deg, want in ((0, 0.0), (30, 30.0), (80, 10.0), (-45, 45.0)):
        got = summarise(lines, cube, first_close_wall=15.0, true_yaw=np.radians(true_deg))
        assert got.yaw_median_deg == pytest.approx(want, abs=1e-6), true_deg
