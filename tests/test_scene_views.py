"""Scene views (`tether_training.scene_views`, `tether scene-views`): real MuJoCo scenes reset
and rendered by the command, compared with what the real gateway places and what its description
says the cameras see; the .npz round trip, and bad files refused with a clear error."""

from __future__ import annotations

import json
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from tether_training.scene_views import SceneViews, SceneViewsConfig, SceneViewsError


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    """Five scenes rendered by the command in its own process (an EGL renderer in the test
    process has crashed torch's later lazy triton import there), loaded here."""
    out = tmp_path_factory.mktemp("views") / "v.npz"
    r = subprocess.run([sys.executable, "-m", "tether_cli", "scene-views", "--scenes", "5",
                        "--seed", "4", "--out", str(out), "--no-progress"], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    last = json.loads(r.stdout.strip().splitlines()[-1])
    assert last["scenes"] == 5 and last["rows"] == 15 and last["platform"] == "robot_ur5e"
    return SceneViews.load(out)


def test_scene_views_place_the_cubes_where_the_gateway_reset_does(views) -> None:
    """The same seeds through a real MujocoGateway's reset give the same cube positions, and
    each scene has one instruction per cube, naming that cube, with that cube's target."""
    from tether_sim.config import SimConfig
    from tether_sim.gateway import MujocoGateway
    from tether_training.dataset import CUBE_COLOURS, cube_targets, named_object, object_target

    assert views.platform == "robot_ur5e" and views.cameras == ("front", "wrist")
    assert views.view_direction == "opposite side" and views.fps == 30
    assert views.seeds.tolist() == [4, 5, 6, 7, 8]
    gw = MujocoGateway(SimConfig(robot_id="sv", embodiment="ur5e", cameras=False))
    gw.start()
    try:
        for i, seed in enumerate(views.seeds):
            status = gw.reset_episode(int(seed), "pick_cube")
            xy, mask = cube_targets(status.objects)
            assert mask.all() and views.cubes_mask[i].all()
            np.testing.assert_allclose(views.cubes[i], xy, atol=1e-6)
            rows = [r for r in views.rows if r[0] == i]
            assert sorted(c for *_, c in rows) == [0, 1, 2], rows
            assert status.instruction in [ins for _, ins, _, _ in rows]
            for _, ins, target, c in rows:
                named = named_object(ins, status.objects)
                assert named is not None and named.name == f"{CUBE_COLOURS[c]}_cube", ins
                np.testing.assert_allclose(target, object_target(named), atol=1e-5)
    finally:
        gw.stop()


def test_each_cube_shows_where_the_described_front_camera_projects_it(views) -> None:
    """Decoded views are the VLM's size. Each cube's centre, projected here with the
    description's intrinsics and fixed front-camera mount, lands on pixels of that cube's
    colour, and is the (u, v) the file stores for the pointing losses: the views are what a
    deployed camera of that description sees."""
    from tether_expert.codec.codec import pose_to_matrix
    from tether_sim.embodiment import describe_scene
    from tether_sim.gateway import build_scene
    from tether_training.dataset import cube_pixels

    desc = describe_scene(build_scene("ur5e"), width=224, height=224, camera_rate_hz=30.0,
                          control_rate_hz=500.0)
    cam = desc.cameras[0]
    t_base_cam = pose_to_matrix(cam.mount.fixed_in_base, context="front")

    class _Obj:   # the (name, pose.translation) that cube_pixels reads
        def __init__(self, name, x, y):
            t = type("T", (), {"x": x, "y": y, "z": 0.025})()
            self.name, self.pose = name, type("P", (), {"translation": t})()

    hits = 0
    for i in range(len(views)):
        img = views.images(i, 224)
        assert img.shape == (2, 224, 224, 3) and img.dtype == np.uint8
        objs = [_Obj(f"{c}_cube", *views.cubes[i, 2 * k:2 * k + 2])
                for k, c in enumerate(("red", "green", "blue"))]
        uv, ok = cube_pixels(objs, t_base_cam, cam.intrinsics)
        np.testing.assert_array_equal(views.cube_uv_mask[i], ok)
        np.testing.assert_allclose(views.cube_uv[i][ok], uv[ok], atol=2e-3)  # z: resting height
        for c in np.flatnonzero(ok):
            x, y = (uv[c] * 224).astype(int)
            patch = img[0, max(y - 1, 0):y + 2, max(x - 1, 0):x + 2].reshape(-1, 3).mean(0)
            assert int(np.argmax(patch)) == c, (i, c, patch)
            hits += 1
    assert hits >= 10, f"only {hits} cubes in view"


def test_scene_views_round_trip_and_bad_files_are_refused(views, tmp_path) -> None:
    path = views.save(tmp_path / "v.npz")
    back = SceneViews.load(path)
    assert back.cameras == views.cameras and back.platform == views.platform
    assert back.jpeg == views.jpeg and len(back.rows) == len(views.rows)
    np.testing.assert_array_equal(back.cubes, views.cubes)
    np.testing.assert_array_equal(back.cube_uv, views.cube_uv)
    np.testing.assert_array_equal(back.cube_uv_mask, views.cube_uv_mask)
    for a, b in zip(back.rows, views.rows):
        assert a[0] == b[0] and a[1] == b[1] and a[3] == b[3]
        np.testing.assert_array_equal(a[2], b[2])
    train, val = back.split(0.4)
    assert {back.rows[r][0] for r in val} == {3, 4} and {back.rows[r][0] for r in train} == {0, 1, 2}
    with pytest.raises(SceneViewsError, match="no such scene-views file"):
        SceneViews.load(tmp_path / "missing.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(SceneViewsError, match="not a scene-views file"):
        SceneViews.load(tmp_path / "other.npz")
    (tmp_path / "junk.npz").write_bytes(b"not an npz at all")
    with pytest.raises(SceneViewsError, match="not an .npz"):
        SceneViews.load(tmp_path / "junk.npz")
    z = dict(np.load(path))
    z["offsets"] = z["offsets"][:-1]
    np.savez(tmp_path / "cut.npz", **z)
    with pytest.raises(SceneViewsError, match="inconsistent"):
        SceneViews.load(tmp_path / "cut.npz")
    with pytest.raises(SceneViewsError, match="scenes"):
        SceneViewsConfig(scenes=0)


def test_scene_views_command_refuses_an_unknown_task(tmp_path) -> None:
    bad = subprocess.run([sys.executable, "-m", "tether_cli", "scene-views", "--task", "nope",
                          "--scenes", "1", "--out", str(tmp_path / "x.npz")],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "task 'nope'" in bad.stderr
    assert not (tmp_path / "x.npz").exists()


def test_hand_near_poses_the_open_hand_over_a_cube_and_leaves_the_cubes(views, tmp_path) -> None:
    """`--hand-near 1`: the same seeds give the same cubes and rows, different views (the arm
    is posed), and by real IK + FK every pose puts the tool point over some cube, within the
    height band and its radius, with the gripper as open as at home. ALOHA (two arms) and a
    fraction outside [0, 1] are refused."""
    from tether_sim.config import SimConfig
    from tether_sim.embodiment import describe_scene
    from tether_sim.gateway import MujocoGateway, build_scene
    from tether_training.scene_views import NEAR_HEIGHT, HandNear, near_radius

    out = tmp_path / "near.npz"
    r = subprocess.run([sys.executable, "-m", "tether_cli", "scene-views", "--scenes", "3",
                        "--seed", "4", "--hand-near", "1", "--out", str(out), "--no-progress"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    near = SceneViews.load(out)
    np.testing.assert_allclose(near.cubes, views.cubes[:3], atol=1e-9)
    assert [row[1] for row in near.rows] == [row[1] for row in views.rows[:len(near.rows)]]
    assert all(near.jpeg[i][0] != views.jpeg[i][0] for i in range(3)), "the arm moved"

    scene = build_scene("ur5e")
    desc = describe_scene(scene, width=224, height=224, camera_rate_hz=30.0,
                          control_rate_hz=500.0)
    hand = HandNear(desc, scene.home)
    gw = MujocoGateway(SimConfig(robot_id="hn", embodiment="ur5e", cameras=False))
    gw.start()
    try:
        rng = np.random.default_rng(0)
        for seed in range(4, 10):
            objects = [o for o in gw.reset_episode(seed, "pick_cube").objects
                       if o.name.endswith("cube")]
            q = hand.pose(objects, rng)
            assert q is not None, f"seed {seed}: IK failed"
            tcp = hand.kin.fk(hand.arm, q)[0]
            ok = []
            for o in objects:
                c = np.array([o.pose.translation.x, o.pose.translation.y, o.pose.translation.z])
                up = tcp[2] - c[2]
                ok.append(-1e-3 <= up <= NEAR_HEIGHT[1] + 1e-3 and
                          np.linalg.norm(tcp[:2] - c[:2]) <= near_radius(up) + 1e-3)
            assert any(ok), f"seed {seed}: tool point {np.round(tcp, 3)} over no cube"
            gripper = [hand.kin.arms[hand.arm].gripper]
            np.testing.assert_allclose(q[gripper], scene.home[gripper])
    finally:
        gw.stop()

    with pytest.raises(SceneViewsError, match="hand_near"):
        SceneViewsConfig(hand_near=1.5)
    with pytest.raises(SceneViewsError, match="hand_near_yaw"):
        SceneViewsConfig(hand_near=1.0, hand_near_yaw=2.0)


def test_hand_near_on_two_arms_poses_the_arm_nearest_the_cube_at_any_yaw() -> None:
    """ALOHA: the right arm (whose hand starts on the cube's side) is posed over the cube, the
    left one stays at home; with hand_near_yaw pi/4 the hand's yaw relative to the cube's
    faces spreads over most of a quarter turn (real IK, real FK)."""
    import math

    from tether_sim.demonstrator import grasp_yaw, quat_yaw
    from tether_sim.embodiment import describe_scene
    from tether_sim.gateway import build_scene
    from tether_training.scene_views import NEAR_HEIGHT, HandNear

    scene = build_scene("aloha")
    desc = describe_scene(scene, width=224, height=224, camera_rate_hz=30.0,
                          control_rate_hz=500.0)
    hand = HandNear(desc, scene.home, yaw_spread=math.pi / 4)
    rng = np.random.default_rng(3)
    rel = []
    for x, y, yaw in ((0.08, 0.45, 0.3), (0.15, 0.5, -0.7), (0.19, 0.58, 1.2), (0.06, 0.55, 0.0)):
        cube = SimpleNamespace(name="red_cube", pose=SimpleNamespace(
            translation=SimpleNamespace(x=x, y=y, z=0.02),
            rotation=SimpleNamespace(w=math.cos(yaw / 2), x=0.0, y=0.0, z=math.sin(yaw / 2))))
        q = None
        for _ in range(5):     # a pose that IK cannot reach is skipped, as in rendering
            q = hand.pose([cube], rng)
            if q is not None:
                break
        assert q is not None, f"cube at ({x}, {y}): IK failed 5 times"
        assert hand.arm == 1, "the right arm picks on the right side of the table"
        tcp, rot = hand.kin.fk(1, q)
        assert -1e-3 <= tcp[2] - 0.02 <= NEAR_HEIGHT[1] + 1e-3
        assert np.linalg.norm(tcp[:2] - [x, y]) < 0.06
        left = hand.kin.arms[0].joints
        np.testing.assert_allclose(q[left], scene.home[left])
        hand_yaw = math.atan2(rot[1, 0], rot[0, 0]) - math.atan2(*hand.rest[1][1][[1, 0], 0])
        rel.append(abs(grasp_yaw(hand_yaw - grasp_yaw(quat_yaw(
            cube.pose.rotation.w, 0.0, 0.0, cube.pose.rotation.z)))))
    assert max(rel) > 0.2, f"the hand's yaw follows the cube's: {rel}"
