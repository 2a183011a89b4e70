"""GatewayNode: serves any RobotGateway over Zenoh with the typed Bus.

Keys (schemas/topics.yaml): publishes `state` at the control rate and `camera/<name>` frames,
subscribes `command`, answers `describe` (and `episode/reset`, `episode/status` when the gateway
implements EpisodeControl, announcing every reset on `episode/started`), and declares the
`gateway` liveliness token once everything is up.
A bad command is logged with its key, counted in `stats.commands_rejected` and never applied;
the process keeps running.
"""

from __future__ import annotations

import io
import logging
import threading
import time
from dataclasses import dataclass

from PIL import Image as PILImage
from tether_bus import Bus, ReplyError
from tether_schemas import (
    EmbodimentDescription, EpisodeStatus, ErrorCode, Image, ImageEncoding, JointCommand,
    JointState, ResetRequest,
)
from tether_schemas.topics import key

from tether_gateway.description import check_description
from tether_gateway.errors import CommandRejected, UnknownTaskError
from tether_gateway.gateway import CameraFrame, EpisodeControl, JointSample, RobotGateway

log = logging.getLogger("tether.gateway")


@dataclass
class NodeStats:
    states_published: int = 0
    commands_applied: int = 0
    commands_rejected: int = 0
    commands_clamped: int = 0
    frames_published: int = 0
    late_ticks: int = 0       # polled state ticks that started more than one period late


def encode_jpeg(rgb, quality: int) -> bytes:
    buf = io.BytesIO()
    PILImage.fromarray(rgb, mode="RGB").save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


class GatewayNode:
    """Owns the gateway's lifecycle while serving it; `stop()` leaves the robot holding."""

    def __init__(self, gateway: RobotGateway, bus: Bus) -> None:
        self.gateway = gateway
        self.bus = bus
        self.robot = gateway.config.robot_id
        self.stats = NodeStats()
        self._desc: EmbodimentDescription | None = None
        self._stop = threading.Event()
        self._state_thread: threading.Thread | None = None
        self._cam_pubs: dict = {}
        self._episode_pub = None
        self._changed_pub = None
        self._changed_lock = threading.Lock()
        self._last_changed: tuple | None = None   # (episode, seed, task, success) last published

    # -- lifecycle -----------------------------------------------------------------------
    def start(self) -> None:
        cfg = self.gateway.config
        if cfg.cameras:
            self.gateway.set_frame_sink(self._on_frame)
        self.gateway.start()
        desc = self.gateway.describe()
        check_description(desc)
        self._desc = desc
        r = self.robot
        self._state_pub = self.bus.publisher("state", JointState, robot=r)
        self._names = [j.name for j in desc.joints]
        if cfg.cameras:
            for cam in desc.cameras:
                self._cam_pubs[cam.name] = self.bus.publisher("camera", Image, robot=r,
                                                              camera=cam.name)
        self._cmd_key = key("command", robot=r)
        self.bus.subscribe("command", JointCommand, self._on_command, robot=r)
        self.bus.queryable("describe", EmbodimentDescription, EmbodimentDescription,
                           self._on_describe, allow_empty=True, robot=r)
        if isinstance(self.gateway, EpisodeControl):
            # A reset moves the arm outside the command stream (the sim teleports it home): the
            # smoother must re-anchor at the measured state instead of pulling it back.
            self._episode_pub = self.bus.publisher("episode_started", EpisodeStatus, robot=r)
            # Success is a predicate of the scene now, seen only by whoever asks. A driver that
            # saw it and reset at once left recorders polling every 0.5 s without it: 4 of 7
            # successes of a 16-episode demo were recorded as failures (session 35).
            self._changed_pub = self.bus.publisher("episode_changed", EpisodeStatus, robot=r)
            self.bus.queryable("episode_reset", ResetRequest, EpisodeStatus, self._on_reset,
                               robot=r)
            self.bus.queryable("episode_status", ResetRequest, EpisodeStatus,
                               self._on_status, allow_empty=True, robot=r)
        if self.gateway.pushes_state:
            self.gateway.set_state_sink(self._publish_state)
        else:
            self._state_thread = threading.Thread(target=self._state_loop, name="state-pub",
                                                  daemon=True)
            self._state_thread.start()
        self.bus.liveliness_token("gateway", r)
        log.info("gateway %s ready: %s, %d joints, cameras %s, state at %.0f Hz", r,
                 desc.platform, len(desc.joints), sorted(self._cam_pubs), cfg.control_rate_hz)

    def stop(self) -> None:
        self._stop.set()
        if self._state_thread is not None:
            self._state_thread.join(timeout=2.0)
        self.gateway.set_frame_sink(None)
        self.gateway.set_state_sink(None)
        self.gateway.stop()
        self.bus.close()
        s = self.stats
        log.info("gateway %s stopped: %d states, %d commands (%d rejected, %d clamped), "
                 "%d frames, %d late ticks", self.robot, s.states_published, s.commands_applied,
                 s.commands_rejected, s.commands_clamped, s.frames_published, s.late_ticks)

    # -- state at the control rate -------------------------------------------------------
    def _publish_state(self, s: JointSample) -> None:
        if self._stop.is_set():
            return
        msg = self._joint_state(s)
        if self.stats.states_published % 500 == 0:
            # Names in every message would triple its size; every 500th lets a late joiner
            # check the joint order without a describe query.
            msg.names.extend(self._names)
        self._state_pub.put(msg)
        self.stats.states_published += 1

    @staticmethod
    def _joint_state(s: JointSample) -> JointState:
        return JointState(position=s.position.tolist(), velocity=s.velocity.tolist(),
                          effort=s.effort.tolist())

    def _state_loop(self) -> None:
        period = 1.0 / self.gateway.config.control_rate_hz
        next_t = time.perf_counter()
        while not self._stop.is_set():
            try:
                self._publish_state(self.gateway.read_state())
            except Exception:  # a failed read must not silence the robot's heartbeat
                log.exception("state publish on %s failed", self.robot)
            next_t += period
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            elif delay < -period:
                # More than one period behind (the host was busy): resync instead of bursting.
                self.stats.late_ticks += 1
                next_t = time.perf_counter()

    # -- handlers ------------------------------------------------------------------------
    def _on_command(self, cmd: JointCommand) -> None:
        try:
            applied = self.gateway.command(cmd.position)
        except CommandRejected as e:
            self.stats.commands_rejected += 1
            log.error("rejected command on %s (tick %d): %s (rejected so far: %d)",
                      self._cmd_key, cmd.tick, e.reason, self.stats.commands_rejected)
            return
        self.stats.commands_applied += 1
        if any(a != p for a, p in zip(applied, cmd.position)):
            self.stats.commands_clamped += 1
            if self.stats.commands_clamped % 500 == 1:
                log.warning("command on %s clamped to joint limits (%d clamped so far)",
                            self._cmd_key, self.stats.commands_clamped)

    def _on_describe(self, _req: EmbodimentDescription) -> EmbodimentDescription:
        out = EmbodimentDescription()
        out.CopyFrom(self._desc)
        return out

    def _publish_changed(self, st: EpisodeStatus, *, final: bool = False) -> None:
        """Publish what a status query saw when it differs from the last one published, and
        always an episode's final status (`final`, just before the reset that ends it)."""
        ident = (st.episode, st.seed, st.task, st.success)
        with self._changed_lock:
            if ident == self._last_changed and not final:
                return
            self._last_changed = ident
            self._changed_pub.put(st)

    def _on_reset(self, req: ResetRequest) -> EpisodeStatus:
        try:
            # Published before the reset: what the scene was when it ended.
            self._publish_changed(self.gateway.episode_status(), final=True)
        except Exception:  # the reset is what was asked for; its record must not block it
            log.exception("final episode status of %s not published", self.robot)
        try:
            status = self.gateway.reset_episode(req.seed, req.task)
        except UnknownTaskError as e:
            raise ReplyError(ErrorCode.ERROR_CODE_INVALID_ARGUMENT, str(e)) from None
        if not status.HasField("state"):
            # Read after the reset returned: the gateway's latest sample is a post-reset one.
            status.state.CopyFrom(self._joint_state(self.gateway.read_state()))
        # Published before the reply: whoever asked for the reset sees the smoother's
        # re-anchor already under way. Its stamp is after the reset's state snapshot, so a
        # listener can tell pre- from post-reset states by their stamps.
        self._episode_pub.put(status)
        return status

    def _on_status(self, _req: ResetRequest) -> EpisodeStatus:
        st = self.gateway.episode_status()
        # Published before the reply, so the asker cannot act on a success (reset, stop)
        # that a recorder has not been sent yet.
        try:
            self._publish_changed(st)
        except Exception:  # the asker still gets its answer
            log.exception("episode status of %s not published on episode/changed", self.robot)
        return st

    def _on_frame(self, frame: CameraFrame) -> None:
        pub = self._cam_pubs.get(frame.camera)
        if pub is None:
            return
        h, w = frame.rgb.shape[:2]
        msg = Image(camera=frame.camera, encoding=ImageEncoding.IMAGE_ENCODING_JPEG, width=w,
                    height=h, data=encode_jpeg(frame.rgb, self.gateway.config.jpeg_quality),
                    joint_position=frame.joint_position.tolist())
        # Bus.put stamps at publish time: render instant + JPEG encoding (about 1 ms).
        pub.put(msg)
        self.stats.frames_published += 1
