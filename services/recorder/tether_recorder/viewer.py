"""Rerun view of a tether run, from an MCAP recording or live from the bus.

Entities (timeline `time`, the publishers' wall clock):
  camera/<name>                  camera frames (JPEG passed through, decoded by the viewer)
  joints/<joint>/position        measured joint positions
  joints/<joint>/command         commanded setpoints (same plot as the position)
  chunks/trajectory              each accepted chunk's waypoints as line strips over future time
                                 (x: s since the run's start, y: joint position; one per joint)
  chunks/step, chunks/delay_ms   chunk arrivals: step k and measured request->chunk delay
  chunks/arrival                 one text line per chunk
  smoother/delay_steps, smoother/delay_estimate_steps   the smoother's own delay numbers
  episode                        episode changes (task, instruction, seed, success)
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import rerun as rr
from tether_schemas.tensors import TensorError, from_tensor

from tether_recorder.reader import RecordedMessage, read_recording

log = logging.getLogger("tether.viewer")
APP_ID = "tether"
TIMELINE = "time"


def _ts(t_ns: int) -> np.datetime64:
    return np.datetime64(int(t_ns), "ns")


def _joint_entity(name: str) -> str:
    return "joints/" + rr.escape_entity_path_part(name)


class RerunLogger:
    """Turns tether messages into Rerun entities on one recording stream (thread-safe:
    Rerun streams are, and the little state here is guarded)."""

    def __init__(self, rec: rr.RecordingStream, *, state_decimation: int = 1) -> None:
        self.rec = rec
        self.joint_names: list[str] = []
        self.t_start: int | None = None
        self._requests: dict[int, int] = {}     # step -> request log time
        self._decimate = max(1, state_decimation)
        self._n_state = 0
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {}

    def _names(self, n: int) -> list[str]:
        if len(self.joint_names) != n:
            self.joint_names = [f"joint_{i}" for i in range(n)]
        return self.joint_names

    def _count(self, what: str) -> None:
        self.counts[what] = self.counts.get(what, 0) + 1

    def log(self, m: RecordedMessage) -> None:
        with self._lock:
            if self.t_start is None:
                self.t_start = m.publish_time_ns
            self._dispatch(m)

    def _dispatch(self, m: RecordedMessage) -> None:
        kind, msg, rec = m.schema.rsplit(".", 1)[-1], m.message, self.rec
        if kind == "EmbodimentDescription":
            self.joint_names = [j.name for j in msg.joints]
            rec.log("robot", rr.TextDocument(
                f"{msg.platform}: {len(msg.joints)} joints, cameras "
                f"{[c.name for c in msg.cameras]}, model {msg.model_uri}"), static=True)
            return
        if kind == "InferenceRequest":
            self._requests[msg.step] = m.publish_time_ns
            return
        # Header stamps (the robot host's clock): arrival order at the recorder is not send
        # order, since requests travel at a lower priority than chunks.
        rec.set_time(TIMELINE, timestamp=_ts(m.publish_time_ns))
        if kind == "JointState":
            self._n_state += 1
            if self._n_state % self._decimate:
                return
            for name, q in zip(self._names(len(msg.position)), msg.position):
                rec.log(f"{_joint_entity(name)}/position", rr.Scalars(q))
        elif kind == "JointCommand":
            for name, q in zip(self._names(len(msg.position)), msg.position):
                rec.log(f"{_joint_entity(name)}/command", rr.Scalars(q))
        elif kind == "Image":
            self._image(m, msg)
        elif kind == "ActionChunk":
            self._chunk(m, msg)
        elif kind == "SmootherStatus":
            rec.log("smoother/delay_steps", rr.Scalars(msg.last_delay_steps))
            rec.log("smoother/delay_estimate_steps", rr.Scalars(msg.delay_estimate_steps))
        elif kind == "EpisodeStatus":
            rec.log("episode", rr.TextLog(
                f"episode {msg.episode}: {msg.task} ({msg.instruction!r}) seed {msg.seed} "
                f"success={msg.success}"))
        else:
            return
        self._count(kind)

    def _image(self, m: RecordedMessage, msg) -> None:
        from tether_schemas import ImageEncoding

        name = msg.camera or m.topic.rsplit("/", 1)[-1]
        path = "camera/" + rr.escape_entity_path_part(name)
        if msg.encoding == ImageEncoding.IMAGE_ENCODING_JPEG:
            self.rec.log(path, rr.EncodedImage(contents=msg.data, media_type="image/jpeg"))
        elif msg.encoding == ImageEncoding.IMAGE_ENCODING_PNG:
            self.rec.log(path, rr.EncodedImage(contents=msg.data, media_type="image/png"))
        elif msg.encoding == ImageEncoding.IMAGE_ENCODING_RGB8:
            rgb = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width, 3)
            self.rec.log(path, rr.Image(rgb))

    def _chunk(self, m: RecordedMessage, msg) -> None:
        try:
            wp = np.asarray(from_tensor(msg.waypoints, field="waypoints"), np.float64)
        except TensorError as e:
            log.warning("chunk of step %d not drawn: %s", msg.step, e)
            return
        wp = wp.reshape(wp.shape[0], -1)
        t0 = (m.publish_time_ns - (self.t_start or m.publish_time_ns)) / 1e9
        dt = msg.dt if msg.dt > 0 else 1 / 30
        x = t0 + dt * np.arange(wp.shape[0])
        strips = [np.stack([x, wp[:, j]], axis=1) for j in range(wp.shape[1])]
        names = self._names(wp.shape[1])
        self.rec.log("chunks/trajectory", rr.LineStrips2D(strips, labels=names))
        self.rec.log("chunks/step", rr.Scalars(float(msg.step)))
        sent = self._requests.get(msg.step)
        delay = (m.publish_time_ns - sent) / 1e6 if sent is not None else float("nan")
        if sent is not None:
            self.rec.log("chunks/delay_ms", rr.Scalars(delay))
        self.rec.log("chunks/arrival", rr.TextLog(
            f"chunk k={msg.step} H={wp.shape[0]} delay={delay:.1f} ms model={msg.model_id}"))


def open_stream(save: str | None, *, spawn: bool) -> rr.RecordingStream:
    rec = rr.RecordingStream(APP_ID)
    if save:
        rec.save(save)
    elif spawn:
        rec.spawn()
    return rec


def view_file(path: str, *, save: str | None, spawn: bool = True) -> dict[str, int]:
    """Log a whole recording; returns how many messages of each kind were logged."""
    recording = read_recording(path)
    rec = open_stream(save, spawn=spawn)
    logger = RerunLogger(rec)
    # Joint series go in as columns (one call per joint instead of one per sample).
    states = recording.of("JointState")
    cmds = recording.of("JointCommand")
    for d in recording.of("EmbodimentDescription")[:1]:
        logger.log(d)
    logger.t_start = min((m.publish_time_ns for m in recording.messages), default=0)
    for what, ms in (("position", states), ("command", cmds)):
        if not ms:
            continue
        n = len(ms[0].message.position)
        rows = [m for m in ms if len(m.message.position) == n]
        q = np.array([m.message.position for m in rows], np.float64)
        times = rr.TimeColumn(TIMELINE, timestamp=np.array([m.publish_time_ns for m in rows],
                                                           "datetime64[ns]"))
        for j, name in enumerate(logger._names(n)):
            rec.send_columns(f"{_joint_entity(name)}/{what}", indexes=[times],
                             columns=rr.Scalars.columns(scalars=q[:, j]))
        logger.counts["JointState" if what == "position" else "JointCommand"] = len(rows)
    for m in recording.messages:
        if m.schema not in ("tether.v1.JointState", "tether.v1.JointCommand",
                            "tether.v1.EmbodimentDescription"):
            logger.log(m)
    rec.flush()
    if save:
        rec.disconnect()   # closes the file sink: the .rrd is complete on return
    return logger.counts


def view_live(bus, robot_id: str, *, save: str | None, duration_s: float | None,
              stop: threading.Event, spawn: bool = True) -> dict[str, int]:
    """Subscribe to one robot's keys and log them as they arrive."""
    from tether_bus import BusError, PayloadError, decode_payload
    from tether_schemas import EmbodimentDescription, message_class, schema_name
    from tether_schemas.topics import topic

    from tether_recorder.recorder import RECORDED_TOPICS, key_pattern

    rec = open_stream(save, spawn=spawn)
    # 500 Hz x n joints of single log calls would swamp Python; 50 Hz plots look the same.
    logger = RerunLogger(rec, state_decimation=10)
    try:
        desc = bus.query("describe", None, EmbodimentDescription, timeout_s=2.0, robot=robot_id)
        logger.log(RecordedMessage(f"tether/{robot_id}/describe", schema_name(desc),
                                   time.time_ns(), time.time_ns(), desc))
    except BusError as e:
        log.warning("no describe from %s (%s): joints are numbered", robot_id, e)
    subs = []
    for name in RECORDED_TOPICS:
        cls = message_class(topic(name).type)

        def on_sample(sample, cls=cls) -> None:
            k = str(sample.key_expr)
            try:
                msg = decode_payload(k, sample.encoding, sample.payload.to_bytes(), cls)
            except PayloadError as e:
                log.error("%s", e)
                return
            now = time.time_ns()
            logger.log(RecordedMessage(k, schema_name(cls), now, msg.header.stamp_ns or now,
                                       msg))
        subs.append(bus.session.declare_subscriber(key_pattern(name, robot_id), on_sample))
    log.info("viewing %s live%s", robot_id, f", saving to {save}" if save else "")
    deadline = None if duration_s is None else time.monotonic() + duration_s
    next_report = time.monotonic() + 5.0
    while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
        stop.wait(0.2)
        if time.monotonic() >= next_report:
            next_report += 5.0
            log.info("logged %s", dict(logger.counts))
    for s in subs:
        s.undeclare()
    rec.flush()
    if save:
        rec.disconnect()
    return logger.counts
