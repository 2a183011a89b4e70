"""The MuJoCo gateway: the gateway contract for both embodiments (real processes, real Zenoh,
real MuJoCo), plus scene checks in-process: every scene compiles and steps warning-free,
cameras stream at ~30 Hz, seeded resets are reproducible, success predicates are honest."""

from __future__ import annotations

import io
import os
import threading
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from conftest import loopback_endpoint  # noqa: E402
from gateway_contract import GatewayContract, GatewayUnderTest, wait_until  # noqa: E402
from PIL import Image as PILImage  # noqa: E402
from tether_bus import RemoteError  # noqa: E402
from tether_schemas import (  # noqa: E402
    EmbodimentDescription, EpisodeStatus, ErrorCode, Image, ImageEncoding, ResetRequest,
)
from tether_sim.assets import resolve_pkg_uri  # noqa: E402
from tether_sim.embodiment import describe_scene  # noqa: E402
from tether_sim.gateway import build_scene  # noqa: E402

pytestmark = pytest.mark.timeout(120)
EXPECTED_CAMERAS = {"aloha": {"top", "left_wrist", "right_wrist"}, "ur5e": {"front", "wrist"}}
EXPECTED_OBJECTS = {"aloha": {"red_cube", "target_zone"},
                    "ur5e": {"red_cube", "green_cube", "blue_cube", "bin"}}


def _xyz(v) -> np.ndarray:
    return np.array([v.x, v.y, v.z])


def _launch_sim(launch_module, embodiment: str, robot_id: str) -> GatewayUnderTest:
    endpoint = loopback_endpoint()
    proc = launch_module.python_module(
        f"sim-{embodiment}", "tether_sim", "--robot-id", robot_id, "--embodiment", embodiment,
        "--listen", endpoint, env={"MUJOCO_GL": "egl"})
    return GatewayUnderTest(robot_id=robot_id, endpoint=endpoint, process=proc)


class SimGatewayChecks(GatewayContract):
    """The contract plus what only a simulated gateway offers (cameras, episodes)."""

    embodiment = ""

    def test_model_uri_names_real_frames(self, desc: EmbodimentDescription) -> None:
        """Server-side kinematics loads model_uri: every name it needs must be in that file."""
        m = mujoco.MjModel.from_xml_path(str(resolve_pkg_uri(desc.model_uri)))
        for arm in desc.arms:
            for j in arm.arm_joints:
                assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) >= 0, j
            frame = arm.ee_frame
            assert (mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, frame) >= 0
                    or mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, frame) >= 0), frame
        for cam in desc.cameras:
            if cam.mount.WhichOneof("mount") == "attached":
                assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY,
                                         cam.mount.attached.link) >= 0
        assert {c.name for c in desc.cameras} == EXPECTED_CAMERAS[self.embodiment]

    def test_camera_frames(self, gateway, bus, desc, probe) -> None:
        counts: dict[str, int] = {c.name: 0 for c in desc.cameras}
        last: dict[str, Image] = {}
        lock = threading.Lock()

        def on_frame(msg: Image) -> None:
            with lock:
                counts[msg.camera] += 1
                last[msg.camera] = msg

        for cam in desc.cameras:
            bus.subscribe("camera", Image, on_frame, robot=gateway.robot_id, camera=cam.name)
        wait_until(lambda: all(counts.values()), 10.0, "a frame from every camera",
                   gateway.process)
        with lock:
            c0 = dict(counts)
        t0 = time.monotonic()
        time.sleep(2.0)
        dt = time.monotonic() - t0
        for cam in desc.cameras:
            rate = (counts[cam.name] - c0[cam.name]) / dt
            # 30 Hz nominal; a functional floor (software rendering on a busy 2-core host),
            # not a performance goal.
            assert 12.0 <= rate <= 33.0, f"camera {cam.name} at {rate:.1f} Hz"
            msg = last[cam.name]
            assert msg.encoding == ImageEncoding.IMAGE_ENCODING_JPEG
            assert (msg.width, msg.height) == (cam.intrinsics.width, cam.intrinsics.height)
            img = PILImage.open(io.BytesIO(msg.data))
            assert img.format == "JPEG" and img.size == (msg.width, msg.height)
            assert img.mode == "RGB"
            assert len(msg.joint_position) == len(desc.joints)
            assert np.asarray(img).std() > 5.0, f"camera {cam.name} renders a blank image"

    def test_episode_reset_and_status(self, gateway, bus, desc, probe) -> None:
        r = gateway.robot_id
        a = bus.query("episode_reset", ResetRequest(seed=7), EpisodeStatus, robot=r)
        assert a.instruction and a.seed == 7 and not a.success
        b = bus.query("episode_reset", ResetRequest(seed=7, task=a.task), EpisodeStatus, robot=r)
        assert b.episode == a.episode + 1 and b.instruction == a.instruction
        s = bus.query("episode_status", None, EpisodeStatus, robot=r)
        assert s.task == a.task and not s.success and s.sim_time >= 0.0
        with pytest.raises(RemoteError) as err:
            bus.query("episode_reset", ResetRequest(seed=1, task="no_such_task"), EpisodeStatus,
                      robot=r)
        assert err.value.error.code == ErrorCode.ERROR_CODE_INVALID_ARGUMENT
        time.sleep(0.3)   # the reset teleported the robot home; let the servos settle

    def test_episode_objects_follow_the_reset_seed(self, gateway, bus, desc, probe) -> None:
        """Reset and status replies list every task object and the target; poses are those
        the seed places (the same as an in-process reset of the same scene)."""
        r = gateway.robot_id
        a = bus.query("episode_reset", ResetRequest(seed=11), EpisodeStatus, robot=r)
        names = [o.name for o in a.objects]
        assert set(names) == EXPECTED_OBJECTS[self.embodiment] and len(set(names)) == len(names)
        scene = build_scene(self.embodiment)
        d = _reset(scene, a.task, 11)
        expected = {o.name: o for o in scene.tasks[a.task].objects(scene.model, d)}
        for o in a.objects:
            want = expected[o.name].pose.translation
            np.testing.assert_allclose(_xyz(o.pose.translation), _xyz(want), atol=1e-6,
                                       err_msg=o.name)
            assert min(_xyz(o.half_extents)[:2]) > 0.0, o.name
        b = bus.query("episode_reset", ResetRequest(seed=12, task=a.task), EpisodeStatus, robot=r)
        moved = [o.name for o, p in zip(a.objects, b.objects)
                 if np.linalg.norm(_xyz(o.pose.translation) - _xyz(p.pose.translation)) > 1e-3]
        assert any(n.endswith("_cube") for n in moved), "another seed moves the cubes"
        time.sleep(0.2)
        s = bus.query("episode_status", None, EpisodeStatus, robot=r)
        for o, p in zip(b.objects, s.objects):   # resting objects stay where the reset put them
            assert o.name == p.name
            np.testing.assert_allclose(_xyz(o.pose.translation), _xyz(p.pose.translation),
                                       atol=0.01, err_msg=o.name)
        time.sleep(0.3)


class TestAlohaGateway(SimGatewayChecks):
    embodiment = "aloha"

    @pytest.fixture(scope="class")
    @classmethod
    def gateway(cls, launch_module):
        g = _launch_sim(launch_module, "aloha", "aloha0")
        yield g
        assert g.process.stop() == 0, g.process.log_text()[-2000:]


class TestUr5eGateway(SimGatewayChecks):
    embodiment = "ur5e"

    @pytest.fixture(scope="class")
    @classmethod
    def gateway(cls, launch_module):
        g = _launch_sim(launch_module, "ur5e", "ur5e0")
        yield g
        assert g.process.stop() == 0, g.process.log_text()[-2000:]


# -- in-process scene checks ---------------------------------------------------------------
@pytest.fixture(scope="module", params=["aloha", "ur5e"])
def scene(request):
    return build_scene(request.param)


def _reset(scene, task: str, seed: int) -> mujoco.MjData:
    d = mujoco.MjData(scene.model)
    scene.set_joints(d, scene.home)
    scene.tasks[task].reset(scene.model, d, np.random.default_rng(seed))
    mujoco.mj_forward(scene.model, d)
    return d


def test_scene_steps_warning_free_under_random_commands(scene) -> None:
    m = scene.model
    d = _reset(scene, scene.default_task, 0)
    rng = np.random.default_rng(0)
    for step in range(int(round(1.0 / m.opt.timestep))):
        if step % 50 == 0:   # a new random in-range setpoint every 0.1 s
            d.ctrl[:] = scene.ctrl_for(rng.uniform(scene.lower, scene.upper))
        mujoco.mj_step(m, d)
    warnings = {mujoco.mjtWarning(i).name: w.number for i, w in enumerate(d.warning) if w.number}
    assert warnings == {}
    assert np.isfinite(d.qpos).all()


def test_description_is_consistent_with_the_scene(scene) -> None:
    from tether_gateway import description_problems

    desc = describe_scene(scene, width=224, height=224, camera_rate_hz=30.0,
                          control_rate_hz=500.0)
    assert description_problems(desc) == []
    m = scene.model
    d = _reset(scene, scene.default_task, 0)
    for cam in desc.cameras:   # the OpenCV mount reproduces MuJoCo's camera pose
        mount = cam.mount.attached.link_to_camera if cam.mount.attached.link else \
            cam.mount.fixed_in_base
        q = mount.rotation
        r_cv = np.zeros(9)
        mujoco.mju_quat2Mat(r_cv, np.array([q.w, q.x, q.y, q.z]))
        r_cv = r_cv.reshape(3, 3)
        t = np.array([mount.translation.x, mount.translation.y, mount.translation.z])
        if cam.mount.attached.link:
            b = d.body(cam.mount.attached.link)
            r_cv, t = b.xmat.reshape(3, 3) @ r_cv, b.xpos + b.xmat.reshape(3, 3) @ t
        c = d.camera(cam.name)
        np.testing.assert_allclose(t, c.xpos, atol=1e-9)
        np.testing.assert_allclose(r_cv, c.xmat.reshape(3, 3) @ np.diag([1, -1, -1]), atol=1e-9)
        fovy = np.degrees(2 * np.arctan(0.5 * cam.intrinsics.height / cam.intrinsics.fy))
        assert fovy == pytest.approx(m.cam_fovy[m.camera(cam.name).id])


def test_reset_is_reproducible(scene) -> None:
    for task in scene.tasks:
        a, b = _reset(scene, task, 123), _reset(scene, task, 123)
        np.testing.assert_array_equal(a.qpos, b.qpos)
        c = _reset(scene, task, 124)
        assert not np.array_equal(a.qpos, c.qpos), f"{task}: the seed changes nothing"


def test_success_predicate(scene) -> None:
    m = scene.model
    for name, task in scene.tasks.items():
        d = _reset(scene, name, 5)
        assert not task.success(m, d), f"{name} succeeds at reset"
        joint, qpos = task.goal_placement(m, d)
        adr = m.joint(joint).qposadr[0]
        d.qpos[adr:adr + 7] = qpos
        d.qvel[m.joint(joint).dofadr[0]:m.joint(joint).dofadr[0] + 6] = 0.0
        mujoco.mj_forward(m, d)
        assert task.success(m, d), f"{name}: object in the target but no success"
        d.ctrl[:] = scene.ctrl_for(scene.home)
        for _ in range(100):   # and it stays true while the object settles
            mujoco.mj_step(m, d)
        assert task.success(m, d), f"{name}: success lost while the object rests in the target"


# -- configuration and lifecycle -----------------------------------------------------------
def test_config_rejects_unknown_keys_with_a_hint() -> None:
    from tether_gateway import ConfigError
    from tether_sim.config import SimConfig, preset

    with pytest.raises(ConfigError, match="did you mean 'embodiment'"):
        SimConfig.from_dict({"robot_id": "aloha0", "embodyment": "aloha"})
    with pytest.raises(ConfigError, match="did you mean 'ur5e'"):
        SimConfig(embodiment="ur5")
    with pytest.raises(ConfigError, match="did you mean 'pick_red_cube'"):
        SimConfig(embodiment="ur5e", task="pick_rde_cube")
    assert preset("ur5e").replace(seed=3).seed == 3
    with pytest.raises(Exception):
        preset("aloha").seed = 1   # frozen


def test_gateway_lifecycle_in_process() -> None:
    from tether_gateway import CommandRejected, NotStartedError
    from tether_sim.config import SimConfig
    from tether_sim.gateway import MujocoGateway

    gw = MujocoGateway(SimConfig(robot_id="ur5e9", embodiment="ur5e", cameras=False))
    with pytest.raises(NotStartedError):   # construction is cheap: nothing acquired yet
        gw.command(np.zeros(7))
    gw.start()
    try:
        desc = gw.describe()
        assert len(desc.cameras) == 0 and all(not a.reference_camera for a in desc.arms)
        with pytest.raises(CommandRejected, match="non-finite"):
            gw.command([float("nan")] * len(desc.joints))
        with pytest.raises(CommandRejected, match="joints"):
            gw.command([0.0] * (len(desc.joints) + 1))
        hi = np.array([j.max_position for j in desc.joints])
        assert (gw.command(hi + 1.0) == hi).all()
    finally:
        gw.stop()
        gw.stop()   # idempotent


def test_cli_help() -> None:
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "tether_sim", "--help"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0
    for flag in ("--robot-id", "--embodiment", "--task", "--seed", "--no-cameras", "--duration",
                 "--mode", "--connect", "--listen", "--config"):
        assert flag in out.stdout
