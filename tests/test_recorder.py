"""Recorder, reader, viewer and replay gateway, on a real MuJoCo gateway over loopback Zenoh.

One module-scoped run: the ALOHA sim gateway, a recorder process, a test publisher of real
messages standing in for the smoother (commands, request copies, accepted chunks, status), and
a second recorder killed with SIGKILL mid-run (a real crash). The tests then read the files
with the plain `mcap` library through the embedded schemas only, with the reader API, through
`tether view --save`, and replay the recording through the gateway contract suite.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import PYTHON, REPO, loopback_endpoint
from gateway_contract import GatewayContract, GatewayUnderTest, wait_until
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

pytestmark = pytest.mark.timeout(180)

ROBOT = "rec0"
N_JOINTS = 14
H, D = 50, 80
PUBLISH_S = 4.0
EXPECTED_TOPICS = {f"tether/{ROBOT}/{k}" for k in (
    "state", "command", "request", "chunk", "status", "describe", "episode/status",
    "camera/top", "camera/left_wrist", "camera/right_wrist")}


def _publish_stack_traffic(endpoints: tuple[str, ...], seconds: float) -> list[int]:
    """What the smoother would publish robot-side: commands, request copies, accepted chunks
    and status. Returns the chunk steps published."""
    from tether_bus import Bus, TransportConfig, open_session
    from tether_schemas import (
        ActionChunk, EmbodimentDescription, InferenceRequest, JointCommand, JointState,
        SmootherState, SmootherStatus,
    )
    from tether_schemas.tensors import to_tensor

    session = open_session(TransportConfig(mode="peer", connect=endpoints))
    bus = Bus(session, name="test-smoother", robot_id=ROBOT)
    latest: dict[str, JointState] = {}
    bus.subscribe("state", JointState, lambda m: latest.__setitem__("q", m), robot=ROBOT)
    desc = bus.query("describe", None, EmbodimentDescription, timeout_s=10.0, robot=ROBOT)
    cmd = bus.publisher("command", JointCommand, robot=ROBOT)
    req = bus.publisher("request", InferenceRequest, robot=ROBOT)
    chunk = bus.publisher("chunk", ActionChunk, robot=ROBOT)
    status = bus.publisher("status", SmootherStatus, robot=ROBOT)
    time.sleep(0.5)   # let the recorders' subscriptions reach us
    steps: list[int] = []
    mask = np.zeros(D, dtype=bool)
    mask[:58] = True
    t_end = time.monotonic() + seconds
    tick, step = 0, 0
    try:
        while time.monotonic() < t_end:
            q0 = np.array(latest["q"].position) if latest else np.zeros(len(desc.joints))
            cmd.put(JointCommand(position=q0.tolist(), tick=tick))   # hold where it is
            tick += 1
            if tick % 20 == 0:   # a chunk every 0.2 s
                req.put(InferenceRequest(step=step))
                time.sleep(0.01)
                wp = q0[None, :] + 0.01 * np.arange(H)[:, None]
                canonical = np.full((H, D), float(step), dtype=np.float32)
                chunk.put(ActionChunk(step=step, dt=1 / 30, canonical=to_tensor(canonical),
                                      mask=to_tensor(mask), waypoints=to_tensor(wp),
                                      model_id="test"))
                status.put(SmootherStatus(state=SmootherState.SMOOTHER_STATE_RUNNING,
                                          policy_step=step, chunk_step=step,
                                          last_delay_steps=1.0, delay_estimate_steps=1.5))
                steps.append(step)
                step += 6
            time.sleep(0.01)
    finally:
        bus.close()
        session.close()
    return steps


@pytest.fixture(scope="module")
def run(launch_module, tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    sim_ep, rec_ep, crash_ep = loopback_endpoint(), loopback_endpoint(), loopback_endpoint()
    sim = launch_module.python_module("sim", "tether_sim", "--robot-id", ROBOT, "--embodiment",
                                      "aloha", "--listen", sim_ep, env={"MUJOCO_GL": "egl"})
    assert sim.wait_for_log("ready", 90.0), sim.log_text()[-3000:]
    path, crashed = out / "run.mcap", out / "crashed.mcap"
    # Peers do not forward between other peers: the recorders listen so that the test
    # publisher can reach them directly.
    rec = launch_module.python_module("recorder", "tether_recorder", "--robot-id", ROBOT,
                                      "--out", str(path), "--connect", sim_ep,
                                      "--listen", rec_ep)
    crash = launch_module.python_module("crash-recorder", "tether_cli", "record", "--robot-id",
                                        ROBOT, "--out", str(crashed), "--connect", sim_ep,
                                        "--listen", crash_ep, "--compression", "lz4")
    for p in (rec, crash):
        assert p.wait_for_log("RECORDING", 30.0), p.log_text()[-3000:]
    wait_until(lambda: "recorded the description" in rec.log_text(), 15.0, "describe", rec)
    steps = _publish_stack_traffic((sim_ep, rec_ep, crash_ep), PUBLISH_S)
    os.kill(crash.pid, signal.SIGKILL)   # a crash: no summary, no footer, maybe a torn chunk
    crash.proc.wait(timeout=5)
    assert rec.stop(timeout_s=10.0) == 0, rec.log_text()[-3000:]
    return dict(path=path, crashed=crashed, steps=steps, sim_ep=sim_ep, out=out)


def _classes_from_schema_records(schemas) -> dict[int, type]:
    """Message classes built only from the FileDescriptorSets embedded in the file."""
    out = {}
    for sid, schema in schemas.items():
        assert schema.encoding == "protobuf"
        pool = descriptor_pool.DescriptorPool()
        for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
            pool.Add(fd)
        out[sid] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
    return out


def test_every_message_decodes_through_its_embedded_schema(run) -> None:
    from mcap.reader import make_reader

    with open(run["path"], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes, "complete file has a summary"
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        classes = _classes_from_schema_records(summary.schemas)
        topics: dict[str, int] = {}
        for schema, channel, message in reader.iter_messages():
            assert channel.message_encoding == "protobuf"
            msg = classes[schema.id]()
            msg.ParseFromString(message.data)
            assert msg.DESCRIPTOR.full_name == schema.name
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
            if schema.name == "tether.v1.JointState":
                assert len(msg.position) == N_JOINTS
        metadata = {m.name for m in reader.iter_metadata()}
    assert EXPECTED_TOPICS <= set(topics), sorted(topics)
    assert topics[f"tether/{ROBOT}/state"] > 200 * PUBLISH_S   # 500 Hz nominal, busy host
    assert topics[f"tether/{ROBOT}/chunk"] == len(run["steps"])
    assert {"robot", "episode"} <= metadata


def test_crashed_recording_reads_up_to_its_last_chunk(run, tmp_path) -> None:
    from mcap.exceptions import McapError
    from mcap.records import Message
    from mcap.stream_reader import StreamReader
    from tether_recorder.reader import read_recording

    def count_plain(path: Path) -> tuple[int, bool]:
        # the plain mcap reader's own error for a cut depends on where the cut lands:
        # McapError / ValueError in a record body, struct.error inside a chunk header
        import struct

        n, cut = 0, False
        with open(path, "rb") as f:
            try:
                for r in StreamReader(f).records:
                    n += isinstance(r, Message)
            except (McapError, ValueError, EOFError, struct.error):
                cut = True
        return n, cut

    # 1) the recorder killed with SIGKILL mid-run
    n_crash, _ = count_plain(run["crashed"])
    assert n_crash > 500, "a SIGKILLed recorder keeps everything up to its last flush"
    rec = read_recording(run["crashed"])
    assert len(rec.of("JointState")) > 300 and rec.of("EmbodimentDescription")
    # 2) a complete file cut in the middle of a chunk
    data = run["path"].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    n_cut, was_cut = count_plain(cut)
    n_full, _ = count_plain(run["path"])
    assert was_cut and 0 < n_cut < n_full
    rec = read_recording(cut)
    assert rec.truncated and len(rec.messages) == n_cut
    # 3) cuts anywhere (record bodies, chunk headers, chunk lengths) read quietly up to the cut
    for frac in (0.11, 0.23, 0.37, 0.52, 0.68, 0.81, 0.93):
        cut.write_bytes(data[: int(len(data) * frac)])
        n_cut, _ = count_plain(cut)
        rec = read_recording(cut)
        assert rec.truncated and len(rec.messages) == n_cut, frac


def test_reader_api_returns_consistent_arrays(run) -> None:
    from tether_recorder.reader import open_episodes

    episodes = open_episodes(run["path"])
    assert len(episodes) == 1
    ep = episodes[0]
    assert ep.robot_id == ROBOT and ep.task == "transfer_cube" and ep.instruction
    assert ep.description is not None and len(ep.joint_names) == N_JOINTS
    n = ep.time_ns.shape[0]
    assert n > 200 * PUBLISH_S
    assert ep.joint_position.shape == ep.joint_velocity.shape == (n, N_JOINTS)
    assert np.all(np.diff(ep.time_ns) >= 0) and np.isfinite(ep.joint_position).all()
    assert ep.times[0] >= 0 and ep.times[-1] <= ep.duration_s
    assert ep.command_position.shape == (ep.command_time_ns.shape[0], N_JOINTS)
    assert ep.command_time_ns.shape[0] > 100
    assert set(ep.cameras) == {"top", "left_wrist", "right_wrist"}
    for cam in ep.cameras.values():
        f = cam.time_ns.shape[0]
        assert f > 10 and cam.frames.shape[0] == f and len(cam.jpeg) == f
        assert cam.frames.ndim == 4 and cam.frames.shape[-1] == 3 and cam.frames.dtype == np.uint8
    c = ep.chunks
    assert list(c.step) == run["steps"]
    assert c.canonical.shape == (len(c), H, D) and c.waypoints.shape == (len(c), H, N_JOINTS)
    assert np.all(c.canonical[:, 0, 0] == c.step.astype(np.float32))
    assert np.isfinite(c.delay_ms).all() and (c.delay_ms >= 0).all()
    assert ep.status_time_ns.shape == ep.delay_steps.shape and (ep.delay_steps == 1.0).all()


def test_view_saves_an_rrd_with_every_entity(run, tmp_path) -> None:
    import rerun as rr

    rrd = tmp_path / "out.rrd"
    res = subprocess.run([PYTHON, "-m", "tether_cli", "view", str(run["path"]), "--save",
                          str(rrd)], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    entities = {c.entity_path for c in rr.chunk.RrdReader(rrd).stream()}
    for e in ("/camera/top", "/camera/left_wrist", "/chunks/trajectory", "/chunks/step",
              "/chunks/delay_ms", "/chunks/arrival", "/smoother/delay_steps", "/episode"):
        assert e in entities, (e, sorted(entities))
    joints = [e for e in entities if e.startswith("/joints/")]
    assert sum(e.endswith("/position") for e in joints) == N_JOINTS
    assert sum(e.endswith("/command") for e in joints) == N_JOINTS


class TestReplayGateway(GatewayContract):
    """The replay gateway serves the recording as robot `replay0` and passes the contract."""

    @pytest.fixture(scope="class")
    @classmethod
    def gateway(cls, launch_module, run):
        endpoint = loopback_endpoint()
        src = run["out"] / "replay.mcap"
        shutil.copy(run["path"], src)
        proc = launch_module.python_module("replay", "tether_recorder.replay", str(src),
                                           "--robot-id", "replay0", "--listen", endpoint)
        return GatewayUnderTest(robot_id="replay0", endpoint=endpoint, process=proc)

    def test_replays_recorded_frames_and_description(self, gateway, bus, desc) -> None:
        from tether_schemas import Image

        assert desc.platform == "robot_aloha" and len(desc.joints) == N_JOINTS
        assert desc.header.robot_id == "replay0"
        frames: list = []
        bus.subscribe("camera", Image, frames.append, robot="replay0", camera="top")
        wait_until(lambda: len(frames) >= 5, 10.0, "replayed camera frames", gateway.process)
        assert frames[-1].data[:2] == b"\xff\xd8"   # JPEG


def test_record_episode_api_splits_episodes(tmp_path) -> None:
    """Explicit boundaries (no gateway episode control): two episodes with their own task."""
    from tether_bus import Bus, TransportConfig, open_session
    from tether_recorder.reader import open_episodes, read_recording
    from tether_recorder.recorder import Recorder, RecorderConfig
    from tether_schemas import JointState

    ep = loopback_endpoint()
    rec_session = open_session(TransportConfig(mode="peer", listen=(ep,)))
    pub_session = open_session(TransportConfig(mode="peer", connect=(ep,)))
    rec_bus, pub_bus = Bus(rec_session, robot_id="api0"), Bus(pub_session, robot_id="api0")
    path = tmp_path / "api.mcap"
    recorder = Recorder(RecorderConfig(robot_id="api0", out=str(path), describe_timeout_s=0.5,
                                       episode_poll_s=0.0), rec_bus)
    pub = pub_bus.publisher("state", JointState, robot="api0")
    try:
        recorder.start()
        time.sleep(0.5)
        for task, instruction, value in (("stack", "stack the cubes", 1.0),
                                         ("pour", "pour the water", 2.0)):
            recorder.record_episode(task, instruction, seed=7)
            time.sleep(0.05)
            for _ in range(50):
                pub.put(JointState(position=[value, value]))
                time.sleep(0.004)
            time.sleep(0.2)
    finally:
        recorder.stop()
        for b, s in ((pub_bus, pub_session), (rec_bus, rec_session)):
            b.close()
            s.close()
    episodes = open_episodes(path)
    assert [(e.task, e.instruction, e.seed) for e in episodes] == [
        ("stack", "stack the cubes", 7), ("pour", "pour the water", 7)]
    for e, value in zip(episodes, (1.0, 2.0)):
        assert e.joint_position.shape[0] >= 40 and (e.joint_position == value).all()
    meta = [v for name, v in read_recording(path).metadata if name == "episode"]
    assert [m["task"] for m in meta] == ["stack", "pour"] and meta[0]["source"] == "api"


def test_episode_boundaries_are_the_gateways_resets(launch, tmp_path) -> None:
    """Each episode starts at the reset's `episode/started` announcement, not at the next
    `episode/status` poll (up to 0.5 s later, which gave the previous episode the new scene's
    first samples)."""
    from tether_bus import Bus, TransportConfig, open_session
    from tether_recorder.reader import open_episodes
    from tether_recorder.recorder import Recorder, RecorderConfig
    from tether_schemas import EpisodeStatus, ResetRequest

    robot, sim_ep = "eps0", loopback_endpoint()
    sim = launch.python_module("sim", "tether_sim", "--robot-id", robot, "--embodiment",
                               "aloha", "--listen", sim_ep, env={"MUJOCO_GL": "egl"})
    assert sim.wait_for_log("ready", 90.0), sim.log_text()[-3000:]
    session = open_session(TransportConfig(mode="peer", connect=(sim_ep,)))
    bus = Bus(session, name="test", robot_id=robot)
    started: list[EpisodeStatus] = []
    bus.subscribe("episode_started", EpisodeStatus, started.append, robot=robot)
    path = tmp_path / "episodes.mcap"
    recorder = Recorder(RecorderConfig(robot_id=robot, out=str(path)), bus)
    try:
        recorder.start()
        time.sleep(1.0)
        for seed in (11, 12):
            bus.query("episode_reset", ResetRequest(seed=seed, task="transfer_cube"),
                      EpisodeStatus, timeout_s=10.0, robot=robot)
            time.sleep(1.5)
    finally:
        recorder.stop()
        bus.close()
        session.close()
    assert [s.seed for s in started] == [11, 12]
    episodes = {e.seed: e for e in open_episodes(path, decode_images=False)}
    assert {11, 12} <= set(episodes), sorted(episodes)
    for prev, seed, ann in ((episodes[11], 12, started[1]), (None, 11, started[0])):
        ep = episodes[seed]
        assert ep.start_ns == ann.header.stamp_ns, (seed, ep.start_ns - ann.header.stamp_ns)
        # The first state of the episode is the one the reset announced (none of the old
        # scene's), and the episode before ends before the reset.
        assert np.abs(ep.joint_position[0] - np.array(ann.state.position)).max() < 1e-3
        if prev is not None:
            assert prev.time_ns.max() < ann.header.stamp_ns


def test_an_episode_starts_at_its_earliest_status(tmp_path) -> None:
    """The recorder writes the reset announcement even when a status poll saw the new
    episode first (written before it, stamped a few ms later): the reader starts the episode
    at the announcement, so the samples in between are the new episode's."""
    from tether_recorder.mcap_sink import McapSink, SinkConfig
    from tether_recorder.reader import open_episodes
    from tether_schemas import EpisodeStatus, JointState, schema_name

    path = tmp_path / "race.mcap"
    sink = McapSink(SinkConfig(str(path)))
    sink.open()
    t0 = 1_000_000_000_000

    def put(topic: str, msg, stamp: int) -> None:
        msg.header.stamp_ns = stamp
        sink.write(f"tether/r0/{topic}", schema_name(msg), msg.SerializeToString(),
                   log_time_ns=stamp, publish_time_ns=stamp)

    put("episode/status", EpisodeStatus(task="a", seed=1, episode=1), t0)
    for i in range(10):   # old scene before the reset at t0 + 100 ms, new scene from it
        put("state", JointState(position=[0.0 if i < 4 else 1.0]), t0 + 20_000_000 * (i + 1))
    reset = t0 + 100_000_000
    put("episode/status", EpisodeStatus(task="a", seed=2, episode=2), reset + 45_000_000)
    put("episode/started", EpisodeStatus(task="a", seed=2, episode=2), reset)
    sink.close()
    first, second = open_episodes(path, decode_images=False)
    assert (first.seed, second.seed) == (1, 2) and second.start_ns == reset
    assert (first.joint_position == 0.0).all() and (second.joint_position == 1.0).all()


def test_a_late_final_status_belongs_to_its_episode(tmp_path) -> None:
    """The gateway's final status of an episode (stamped before the reset) can be written after
    the next episode's announcement: the reader files it, and its success, under its own
    episode. An equal episode further back (a gateway restarted, counting from 1 again) is
    another episode."""
    from tether_recorder.mcap_sink import McapSink, SinkConfig
    from tether_recorder.reader import open_episodes
    from tether_schemas import EpisodeStatus, schema_name

    path = tmp_path / "late.mcap"
    sink = McapSink(SinkConfig(str(path)))
    sink.open()
    t0, ms = 1_000_000_000_000, 1_000_000

    def put(msg, stamp: int, written: int) -> None:
        msg.header.stamp_ns = stamp
        sink.write("tether/r0/episode/status", schema_name(msg), msg.SerializeToString(),
                   log_time_ns=written, publish_time_ns=stamp)

    put(EpisodeStatus(task="a", seed=1, episode=1), t0, t0)
    put(EpisodeStatus(task="a", seed=2, episode=2), t0 + 100 * ms, t0 + 101 * ms)
    put(EpisodeStatus(task="a", seed=1, episode=1, success=True), t0 + 99 * ms, t0 + 102 * ms)
    put(EpisodeStatus(task="a", seed=1, episode=1), t0 + 300 * ms, t0 + 300 * ms)  # restarted
    sink.close()
    eps = open_episodes(path, decode_images=False)
    assert [(e.seed, e.success) for e in eps] == [(1, True), (2, False), (1, False)]
    assert eps[1].start_ns == t0 + 100 * ms and eps[2].start_ns == t0 + 300 * ms


def test_a_success_a_driver_resets_on_at_once_is_recorded(tmp_path) -> None:
    """A driver that sees success and resets at once (`tether demo`, `tether eval`) left the
    recorder, polling episode/status every 0.5 s, without it: 4 of the 7 successes of a
    16-episode demo were recorded as failures (session 35). The gateway now publishes what a
    status query saw on `episode/changed` before replying, and each episode's final status
    just before its reset. Real ALOHA sim and gateway node in this process (so that the test
    can put the cube into the target by hand), a real recorder on its own Zenoh session whose
    poll never runs within the test."""
    import mujoco
    from tether_bus import Bus, TransportConfig, open_session
    from tether_gateway.node import GatewayNode
    from tether_recorder.reader import open_episodes
    from tether_recorder.recorder import Recorder, RecorderConfig
    from tether_schemas import EpisodeStatus, ResetRequest
    from tether_sim.config import SimConfig
    from tether_sim.gateway import MujocoGateway

    robot, ep = "succ0", loopback_endpoint()
    gw = MujocoGateway(SimConfig(robot_id=robot, embodiment="aloha", cameras=False))
    gw_session = open_session(TransportConfig(mode="peer", listen=(ep,)))
    node = GatewayNode(gw, Bus(gw_session, name="gateway", robot_id=robot))
    session = open_session(TransportConfig(mode="peer", connect=(ep,)))
    bus = Bus(session, name="test", robot_id=robot)
    path = tmp_path / "success.mcap"
    recorder = Recorder(RecorderConfig(robot_id=robot, out=str(path), episode_poll_s=60.0), bus)

    def cube_into_the_target() -> None:
        # A hand in the scene: the task's own goal placement, at rest.
        m, d = gw._model, gw._data
        with gw._lock:
            joint, qpos = gw._scene.tasks[gw._task].goal_placement(m, d)
            adr, dof = m.joint(joint).qposadr[0], m.joint(joint).dofadr[0]
            d.qpos[adr:adr + 7] = qpos
            d.qvel[dof:dof + 6] = 0.0
            mujoco.mj_forward(m, d)
        time.sleep(0.2)

    def reset(seed: int) -> EpisodeStatus:
        return bus.query("episode_reset", ResetRequest(seed=seed, task="transfer_cube"),
                         EpisodeStatus, timeout_s=10.0, robot=robot)

    try:
        node.start()
        recorder.start()
        time.sleep(1.0)
        reset(31)
        cube_into_the_target()
        seen = bus.query("episode_status", ResetRequest(), EpisodeStatus, timeout_s=5.0,
                         robot=robot)
        assert seen.success and seen.seed == 31, seen
        reset(32)                 # at once, as the demo does
        cube_into_the_target()    # nobody asks: only the final status before the reset says so
        reset(33)
        time.sleep(0.5)
    finally:
        recorder.stop()
        bus.close()
        session.close()
        node.stop()
        gw_session.close()
    episodes = {e.seed: e for e in open_episodes(path, decode_images=False)}
    assert {31, 32, 33} <= set(episodes), sorted(episodes)
    assert episodes[31].success, "the success the driver saw before resetting"
    assert episodes[32].success, "the success at the reset, seen by no one"
    assert not episodes[33].success
