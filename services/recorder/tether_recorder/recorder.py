"""Recorder: everything one robot's stack publishes, written to MCAP as it arrives.

Subscribes to the robot's publish keys of the catalogue (state, command, camera/*, request,
chunk, scripted_chunk, status), checks each payload's schema tag and that it decodes, and
queues the original bytes for one writer thread (Zenoh's callback threads never block on the
disk; a full queue drops and counts). At start it asks `describe` and writes the reply on the
`tether/<robot>/describe` channel (replay serves it back). Episode boundaries come from the
gateway's `episode/started` announcements (stamped right after each reset, so the boundary is
exact); it also polls `episode/status`, for the success predicate and for gateways that do not
announce. Each change is written as an EpisodeStatus message plus an `episode` metadata record.
`record_episode(task, instruction, seed)` marks an episode boundary explicitly.

Times: MCAP log_time is this process's receive clock; publish_time is the message header's
stamp (the publisher's clock; the same clock on a robot host).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass, field

from tether_bus import Bus, BusError, PayloadError, decode_payload
from tether_schemas import EmbodimentDescription, EpisodeStatus, message_class, schema_name
from tether_schemas.topics import key, topic

from tether_recorder.mcap_sink import McapSink, SinkConfig

log = logging.getLogger("tether.recorder")

# Catalogue names of the publish keys a recording holds.
RECORDED_TOPICS = ("state", "command", "camera", "request", "chunk", "scripted_chunk", "status")
EPISODE_META = "episode"
ROBOT_META = "robot"


class RecorderError(RuntimeError):
    """The recorder cannot run (bad configuration, unwritable file)."""


@dataclass(frozen=True)
class RecorderConfig:
    robot_id: str
    out: str
    duration_s: float | None = None
    chunk_size: int = 256 * 1024
    compression: str = "zstd"
    flush_interval_s: float = 0.25      # most a crash loses: about this much of the stream
    describe_timeout_s: float = 10.0    # keep asking `describe` this long at start
    episode_poll_s: float = 0.5         # 0 = do not poll episode/status
    queue_size: int = 20_000
    topics: tuple[str, ...] = RECORDED_TOPICS

    def __post_init__(self) -> None:
        if not self.robot_id or any(c in self.robot_id for c in "/*$?# "):
            raise RecorderError(f"robot_id {self.robot_id!r} must be one non-empty key chunk")
        if self.duration_s is not None and not self.duration_s > 0:
            raise RecorderError(f"duration_s={self.duration_s} must be > 0")
        if not 0.01 <= self.flush_interval_s <= 60:
            raise RecorderError(f"flush_interval_s={self.flush_interval_s} outside [0.01, 60]")
        for name in self.topics:
            t = topic(name)   # KeyError naming the known topics on a typo
            if t.kind != "publish":
                raise RecorderError(f"topic {name!r} is a {t.kind}, not a publish key")
        SinkConfig(self.out, self.chunk_size, self.compression)   # validates both


@dataclass
class RecorderStats:
    messages: dict[str, int] = field(default_factory=dict)   # key expr -> written
    rejected: int = 0        # wrong schema tag or undecodable
    dropped: int = 0         # writer queue full
    episodes: int = 0
    described: bool = False


@dataclass(frozen=True)
class _Item:
    topic: str
    schema: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int
    seq: int


def key_pattern(name: str, robot: str) -> str:
    """Subscription key of a catalogue topic for one robot (other placeholders -> `*`)."""
    t = topic(name)
    out = t.key.replace("{robot}", robot)
    for p in t.placeholders():
        out = out.replace("{" + p + "}", "*")
    return out


class Recorder:
    """`start()` subscribes and opens the file; `stop()` drains, finishes and closes it."""

    def __init__(self, config: RecorderConfig, bus: Bus) -> None:
        self.config = config
        self.bus = bus
        self.stats = RecorderStats()
        self._sink = McapSink(SinkConfig(config.out, config.chunk_size, config.compression))
        self._queue: queue.Queue = queue.Queue(maxsize=config.queue_size)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._subs: list = []
        self._episode_key: tuple | None = None
        self._prev_key: tuple | None = None           # the episode before the current one
        self._episode_start_ns = 0                    # stamp of the current one's first status
        self._episode_counter = 0
        self._last_success: bool | None = None
        self._api_owned = False   # after record_episode, the API alone sets boundaries
        self._lock = threading.Lock()
        self.description: EmbodimentDescription | None = None

    # -- lifecycle -----------------------------------------------------------------------
    def start(self) -> None:
        self._sink.open()
        r = self.config.robot_id
        self._sink.metadata(ROBOT_META, {"robot_id": r, "started_ns": str(time.time_ns())})
        for name in self.config.topics:
            cls = message_class(topic(name).type)
            self._subs.append(self.bus.session.declare_subscriber(
                key_pattern(name, r), self._make_callback(cls)))
        self._spawn(self._writer_loop, "mcap-writer")
        self._spawn(self._describe_once, "describe")
        if self.config.episode_poll_s > 0:
            self._subs.append(self.bus.subscribe("episode_started", EpisodeStatus,
                                                 self._on_started, robot=r))
            self._subs.append(self.bus.subscribe("episode_changed", EpisodeStatus,
                                                 self._on_changed, robot=r))
            self._spawn(self._episode_loop, "episode-poll")
        log.info("recording robot %s to %s (topics %s)", r, self.config.out,
                 ", ".join(self.config.topics))

    def stop(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._subs.clear()
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5.0)
        self._threads.clear()
        self._sink.close()
        s = self.stats
        log.info("recording of %s stopped: %d messages, %d rejected, %d dropped, %d episodes",
                 self.config.robot_id, sum(s.messages.values()), s.rejected, s.dropped,
                 s.episodes)

    def _spawn(self, fn, name: str) -> None:
        t = threading.Thread(target=fn, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    # -- public API ----------------------------------------------------------------------
    def record_episode(self, task: str, instruction: str, seed: int = 0) -> int:
        """Mark an episode boundary now; returns the episode number written."""
        with self._lock:
            self._api_owned = True
            self._episode_counter += 1
            n = self._episode_counter
        st = EpisodeStatus(task=task, instruction=instruction, seed=seed, episode=n)
        self.bus.stamp(st)
        self._episode_changed(st, source="api")
        return n

    # -- receiving -----------------------------------------------------------------------
    def _make_callback(self, cls):
        expected = schema_name(cls)

        def on_sample(sample) -> None:
            k = str(sample.key_expr)
            data = sample.payload.to_bytes()
            try:
                msg = decode_payload(k, sample.encoding, data, cls)
            except PayloadError as e:
                self.stats.rejected += 1
                log.error("%s (rejected so far: %d)", e, self.stats.rejected)
                return
            h = msg.header
            self._enqueue(_Item(k, expected, data, time.time_ns(), h.stamp_ns or 0, h.seq))
        return on_sample

    def _enqueue(self, item) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.stats.dropped += 1
            if self.stats.dropped % 1000 == 1:
                log.warning("writer queue full: dropped %d messages so far", self.stats.dropped)

    def _write_message(self, topic_key: str, msg, log_time_ns: int | None = None) -> None:
        now = time.time_ns() if log_time_ns is None else log_time_ns
        self._enqueue(_Item(topic_key, schema_name(msg), msg.SerializeToString(), now,
                            msg.header.stamp_ns or now, msg.header.seq))

    # -- describe and episodes -----------------------------------------------------------
    def _describe_once(self) -> None:
        r = self.config.robot_id
        deadline = time.monotonic() + self.config.describe_timeout_s
        while not self._stop.is_set() and time.monotonic() < deadline:
            try:
                desc = self.bus.query("describe", None, EmbodimentDescription, timeout_s=1.0,
                                      robot=r)
            except BusError as e:
                log.debug("describe of %s not answered yet: %s", r, e)
                self._stop.wait(0.2)
                continue
            self.description = desc
            self.stats.described = True
            self._write_message(key("describe", robot=r), desc)
            self._enqueue(("meta", ROBOT_META, {
                "robot_id": r, "platform": desc.platform, "model_uri": desc.model_uri,
                "joints": [j.name for j in desc.joints],
                "cameras": [c.name for c in desc.cameras],
                "control_rate_hz": desc.control_rate_hz, "policy_rate_hz": desc.policy_rate_hz}))
            log.info("recorded the description of %s (%s, %d joints)", r, desc.platform,
                     len(desc.joints))
            return
        if not self._stop.is_set():
            log.warning("robot %s did not answer describe within %.0f s; the recording has no "
                        "description (replay needs one)", r, self.config.describe_timeout_s)

    def _episode_loop(self) -> None:
        r = self.config.robot_id
        while not self._stop.wait(self.config.episode_poll_s):
            try:
                st = self.bus.query("episode_status", None, EpisodeStatus, timeout_s=1.0,
                                    robot=r)
            except BusError:
                continue   # gateways without episode control: boundaries come from the API
            if not self._api_owned:
                self._episode_changed(st, source="gateway")

    def _on_started(self, st: EpisodeStatus) -> None:
        # The poll would see the new episode up to episode_poll_s late, and the samples in
        # between (the new scene, the arm at its reset pose) would end the previous episode.
        if not self._api_owned:
            self._episode_changed(st, source="gateway", announced=True)

    def _on_changed(self, st: EpisodeStatus) -> None:
        # What a status query saw (a success the driver may reset on at once) and each
        # episode's final status before its reset: the poll alone missed successes.
        if not self._api_owned:
            self._episode_changed(st, source="gateway")

    def _episode_changed(self, st: EpisodeStatus, *, source: str,
                         announced: bool = False) -> None:
        ident = (st.episode, st.seed, st.task, st.instruction)
        with self._lock:
            # A late status of the episode before (its final status, stamped before the
            # reset, delivered after the next one's announcement) is written, and the reader
            # files it under that episode; it does not start a new one. (A gateway restarted
            # later counts from 1 again: an equal ident stamped after is new.)
            late = (ident != self._episode_key and ident == self._prev_key
                    and st.header.stamp_ns < self._episode_start_ns)
            new_episode = ident != self._episode_key and not late
            changed = late or new_episode or st.success != self._last_success
            if not late:
                self._last_success = st.success
            if new_episode:
                self._prev_key, self._episode_key = self._episode_key, ident
                self._episode_start_ns = st.header.stamp_ns or time.time_ns()
                self._episode_counter = max(self._episode_counter, st.episode)
                self.stats.episodes += 1
        # An announcement is written even when a poll saw the episode first (the two race):
        # its stamp is the reset's, and the reader starts the episode at the earliest stamp.
        if not (changed or announced):
            return
        self._write_message(key("episode_status", robot=self.config.robot_id), st)
        if new_episode:
            self._enqueue(("meta", EPISODE_META, {
                "episode": st.episode, "task": st.task, "instruction": st.instruction,
                "seed": st.seed, "start_ns": st.header.stamp_ns or time.time_ns(),
                "source": source}))
            log.info("episode %d: task %r, seed %d (%s)", st.episode, st.task, st.seed, source)

    # -- writing -------------------------------------------------------------------------
    def _writer_loop(self) -> None:
        next_flush = time.monotonic() + self.config.flush_interval_s
        next_report = time.monotonic() + 5.0
        while True:
            try:
                item = self._queue.get(timeout=0.05)
            except queue.Empty:
                item = None
            if item is not None:
                self._write(item)
            now = time.monotonic()
            if now >= next_flush:
                self._sink.flush()
                next_flush = now + self.config.flush_interval_s
            if now >= next_report:
                next_report = now + 5.0
                log.info("recorded %d messages (%.1f MB), %d rejected, %d dropped",
                         self._sink.messages, self._sink.bytes_in / 1e6, self.stats.rejected,
                         self.stats.dropped)
            if self._stop.is_set() and item is None and self._queue.empty():
                self._sink.flush()
                return

    def _write(self, item) -> None:
        if isinstance(item, tuple):   # ("meta", name, values)
            self._sink.metadata(item[1], item[2])
            return
        self._sink.write(item.topic, item.schema, item.data, log_time_ns=item.log_time_ns,
                         publish_time_ns=item.publish_time_ns or item.log_time_ns,
                         sequence=item.seq)
        self.stats.messages[item.topic] = self.stats.messages.get(item.topic, 0) + 1
