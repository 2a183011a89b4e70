"""Reading tether MCAP recordings: raw messages, metadata, and episodes as numpy arrays.

`open_episodes(path)` is the training-data view: per episode the joint states, commands,
decoded camera frames, predicted chunks (canonical, waypoints, step) and the task/instruction.
Files cut off mid-write (a crashed recorder) read up to their last complete chunk.

Times are int64 ns header stamps (the publisher's clock: the robot host for everything a
recording holds, since the smoother re-publishes chunks robot-side when it accepts them).
Receive order is not send order (requests travel at a lower priority than chunks), so the
request->chunk delay is computed from stamps, not from arrival at the recorder.
Episode boundaries come from the EpisodeStatus messages on `tether/<robot>/episode/status`
(stamped when the recorder polled them, so within one poll interval of the reset); without
any, the whole file is one episode.
"""

from __future__ import annotations

import io
import logging
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError, Message
from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader, breakup_chunk
from tether_schemas import file_descriptor_set, messages
from tether_schemas.tensors import TensorError, from_tensor

log = logging.getLogger("tether.recorder.reader")


class RecordingError(RuntimeError):
    """The file is not a readable tether recording."""


@dataclass(frozen=True)
class RecordedMessage:
    topic: str              # key expression, e.g. tether/aloha0/state
    schema: str             # tether.v1.JointState
    log_time_ns: int        # recorder receive time
    publish_time_ns: int    # header stamp (publisher's clock)
    message: Message


@dataclass
class Recording:
    """Everything in one file, in file order (which is arrival order)."""

    path: str
    messages: list[RecordedMessage] = field(default_factory=list)
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)
    truncated: bool = False   # the file ended mid-record (no footer): read up to there

    def of(self, schema: str, suffix: str = "") -> list[RecordedMessage]:
        """Messages of one schema ("JointState" or "tether.v1.JointState"), optionally only on
        topics ending with `suffix` ("/chunk" vs "/scripted_chunk")."""
        full = schema if "." in schema else f"tether.v1.{schema}"
        return [m for m in self.messages if m.schema == full and m.topic.endswith(suffix)]


class _Decoders:
    """Message classes per schema: tether's own classes when the embedded descriptors match
    them (so messages interoperate with tether_schemas), else classes built from the file's
    FileDescriptorSet (recordings of an older or newer schema version)."""

    def __init__(self) -> None:
        self._by_schema_id: dict[int, type[Message]] = {}
        self._names: dict[int, str] = {}

    def add(self, schema: Schema) -> None:
        if schema.encoding != "protobuf":
            return
        known = messages().get(schema.name)
        if known is not None and file_descriptor_set(known) == schema.data:
            cls = known
        else:
            fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
            pool = descriptor_pool.DescriptorPool()
            for fd in fds.file:
                pool.Add(fd)
            cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
        self._by_schema_id[schema.id] = cls
        self._names[schema.id] = schema.name

    def decode(self, schema_id: int, data: bytes) -> tuple[str, Message] | None:
        cls = self._by_schema_id.get(schema_id)
        if cls is None:
            return None
        msg = cls()
        msg.ParseFromString(data)
        return self._names[schema_id], msg


def iter_records(path: str | Path, state: Recording | None = None
                 ) -> Iterator[Schema | Channel | McapMessage | Metadata]:
    """MCAP records in file order; stops quietly (marking `state.truncated`) at a cut-off."""
    with open(path, "rb") as f:
        reader = StreamReader(f, emit_chunks=True)
        try:
            for record in reader.records:
                if isinstance(record, Chunk):
                    # A chunk is complete once its record was read: unpack it here so that a
                    # damaged chunk is reported like a truncation instead of half-yielded.
                    yield from breakup_chunk(record, validate_crc=True)
                else:
                    yield record
        except (McapError, EOFError, struct.error, ValueError) as e:
            # zstd/lz4 errors are ValueError subclasses; a short read is EndOfFile.
            if state is not None:
                state.truncated = True
            log.warning("%s ends mid-record at byte %d (%s): read up to the last complete "
                        "chunk", path, f.tell(), type(e).__name__)


def read_recording(path: str | Path) -> Recording:
    """Decode every message of a tether MCAP file (truncated files included)."""
    if not Path(path).exists():
        raise RecordingError(f"{path}: no such file")
    rec = Recording(path=str(path))
    decoders = _Decoders()
    channels: dict[int, Channel] = {}
    try:
        for r in iter_records(path, rec):
            if isinstance(r, Schema):
                decoders.add(r)
            elif isinstance(r, Channel):
                channels[r.id] = r
            elif isinstance(r, Metadata):
                rec.metadata.append((r.name, dict(r.metadata)))
            elif isinstance(r, McapMessage):
                ch = channels.get(r.channel_id)
                if ch is None:
                    continue
                try:
                    decoded = decoders.decode(ch.schema_id, r.data)
                except DecodeError as e:
                    log.warning("undecodable message on %s at %d: %s", ch.topic, r.log_time,
                                e)
                    continue
                if decoded is not None:
                    rec.messages.append(RecordedMessage(ch.topic, decoded[0], r.log_time,
                                                        r.publish_time, decoded[1]))
    except McapError as e:   # e.g. bad magic: not an MCAP file at all
        raise RecordingError(f"{path}: {e}") from None
    return rec


# -- episodes --------------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraStream:
    name: str
    time_ns: np.ndarray            # int64 [F]
    frames: np.ndarray             # uint8 [F, H, W, 3] (empty [0] when not decoded)
    jpeg: tuple[bytes, ...]        # the frames as recorded (encoded)


@dataclass(frozen=True)
class Chunks:
    """Chunks the smoother accepted, in arrival order (padded with NaN to the longest H)."""

    time_ns: np.ndarray            # int64 [C] accepted (the re-published chunk's stamp)
    step: np.ndarray               # uint64 [C] policy step k of action 0
    dt: np.ndarray                 # float64 [C] policy step duration, s
    canonical: np.ndarray          # float32 [C, H, 80]
    waypoints: np.ndarray          # float64 [C, H, n_joints]
    request_time_ns: np.ndarray    # int64 [C] when the request of step k was sent; -1 unknown
    delay_ms: np.ndarray           # float64 [C] arrival - request; NaN unknown
    model_id: tuple[str, ...] = ()  # [C] ActionChunk.model_id (who made each chunk)

    def __len__(self) -> int:
        return int(self.step.shape[0])


@dataclass(frozen=True)
class Episode:
    index: int                     # position in the file (0, 1, ...)
    episode: int                   # the gateway's episode counter (or the API's)
    task: str
    instruction: str
    seed: int
    success: bool                  # last reported success predicate
    # Privileged object poses as the episode's first status reported them (sim gateways only;
    # empty otherwise): training targets, never policy inputs.
    objects: tuple
    start_ns: int
    end_ns: int
    robot_id: str
    description: Message | None    # EmbodimentDescription recorded at start
    joint_names: tuple[str, ...]
    time_ns: np.ndarray            # int64 [N] joint state stamps
    joint_position: np.ndarray     # float64 [N, J]
    joint_velocity: np.ndarray     # float64 [N, J]
    command_time_ns: np.ndarray    # int64 [M]
    command_position: np.ndarray   # float64 [M, J]
    cameras: dict[str, CameraStream]
    chunks: Chunks
    status_time_ns: np.ndarray     # int64 [S] SmootherStatus stamps
    delay_steps: np.ndarray        # float64 [S] measured delay of the newest chunk
    delay_estimate_steps: np.ndarray  # float64 [S]

    @property
    def times(self) -> np.ndarray:
        """Joint state times in s since the episode start."""
        return (self.time_ns - self.start_ns) / 1e9

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9


def _boundaries(rec: Recording) -> list[tuple[int, Message, tuple]]:
    """(start time, latest EpisodeStatus, first object poses) of each new episode, in time
    order. The first status that lists objects holds them as the reset placed them. An episode
    starts at the earliest stamp of its statuses: the gateway's reset announcement can be
    written after a status poll that saw the new episode a few ms later. Its status is the
    latest stamped one (its success), even when written after the next episode had begun
    (the final status the gateway publishes before a reset, delivered late)."""
    out: list[list] = []
    idents: list[tuple] = []
    for m in rec.of("EpisodeStatus"):
        st, t = m.message, m.publish_time_ns
        ident = (st.episode, st.seed, st.task, st.instruction)
        # Only the episode before may get a late status, stamped before the current one
        # began: a gateway restarted later counts its episodes from 1 again, and an equal
        # ident after that is another episode.
        i = None
        if out and idents[-1] == ident:
            i = len(out) - 1
        elif len(out) >= 2 and idents[-2] == ident and t < out[-1][0]:
            i = len(out) - 2
        if i is None:
            idents.append(ident)
            out.append([t, t, st, tuple(st.objects)])
            continue
        e = out[i]
        e[0] = min(e[0], t)
        if t >= e[1]:   # keep the latest status (success) of the episode
            e[1], e[2] = t, st
        e[3] = e[3] or tuple(st.objects)
    return [(start, st, objs) for start, _, st, objs in out]


def _stack(rows: list, width: int) -> np.ndarray:
    if not rows:
        return np.zeros((0, width))
    return np.array([r[:width] if len(r) >= width else list(r) + [np.nan] * (width - len(r))
                     for r in rows], dtype=np.float64)


def _pad_stack(arrays: list[np.ndarray], dtype, tail: tuple[int, ...]) -> np.ndarray:
    if not arrays:
        return np.zeros((0, 0, *tail), dtype=dtype)
    h = max(a.shape[0] for a in arrays)
    width = max(a.shape[1] for a in arrays) if arrays[0].ndim > 1 else 0
    out = np.full((len(arrays), h, width), np.nan, dtype=dtype)
    for i, a in enumerate(arrays):
        out[i, : a.shape[0], : a.shape[1]] = a
    return out


def _decode_jpeg(data: bytes) -> np.ndarray:
    from PIL import Image as PILImage

    im = PILImage.open(io.BytesIO(data))
    return np.asarray(im if im.mode == "RGB" else im.convert("RGB"))


def _image_rgb(msg) -> np.ndarray:
    from tether_schemas import ImageEncoding

    if msg.encoding in (ImageEncoding.IMAGE_ENCODING_JPEG, ImageEncoding.IMAGE_ENCODING_PNG):
        return _decode_jpeg(msg.data)   # Pillow reads either from the bytes' signature
    if msg.encoding == ImageEncoding.IMAGE_ENCODING_RGB8:
        return np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width, 3)
    if msg.encoding == ImageEncoding.IMAGE_ENCODING_MONO8:
        g = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width, 1)
        return np.repeat(g, 3, axis=2)
    raise RecordingError(f"camera {msg.camera}: unknown image encoding {msg.encoding}")


def _chunks(chunk_msgs: list[RecordedMessage], requests: dict[int, int]) -> Chunks:
    t, steps, dts, canon, wps, req_t, delay, ids = [], [], [], [], [], [], [], []
    for m in chunk_msgs:
        c = m.message
        try:
            canonical = np.asarray(from_tensor(c.canonical, field="canonical"), np.float32)
            waypoints = np.asarray(from_tensor(c.waypoints, field="waypoints"), np.float64)
        except TensorError as e:
            log.warning("skipping chunk of step %d on %s: %s", c.step, m.topic, e)
            continue
        t.append(m.publish_time_ns)
        ids.append(c.model_id)
        steps.append(c.step)
        dts.append(c.dt)
        canon.append(canonical.reshape(canonical.shape[0], -1))
        wps.append(waypoints.reshape(waypoints.shape[0], -1))
        rt = requests.get(c.step, -1)
        req_t.append(rt)
        delay.append((m.publish_time_ns - rt) / 1e6 if rt >= 0 else np.nan)
    return Chunks(time_ns=np.array(t, np.int64), step=np.array(steps, np.uint64),
                  dt=np.array(dts, np.float64), canonical=_pad_stack(canon, np.float32, (80,)),
                  waypoints=_pad_stack(wps, np.float64, (0,)),
                  request_time_ns=np.array(req_t, np.int64), delay_ms=np.array(delay),
                  model_id=tuple(ids))


def open_episodes(path: str | Path, *, decode_images: bool = True) -> list[Episode]:
    """The recording split into episodes, each as arrays (see `Episode`)."""
    rec = read_recording(path)
    if not rec.messages:
        return []
    describes = rec.of("EmbodimentDescription")
    desc = describes[0].message if describes else None
    robot_id = ""
    for name, values in rec.metadata:
        if name == "robot":
            robot_id = values.get("robot_id", robot_id)
    names = tuple(j.name for j in desc.joints) if desc is not None else ()
    first = min(m.publish_time_ns for m in rec.messages)
    last = max(max(m.publish_time_ns, m.log_time_ns) for m in rec.messages)
    bounds = _boundaries(rec)
    if not bounds:
        segments = [(first, last + 1, None, ())]
    else:
        starts = [first] + [b[0] for b in bounds[1:]]
        ends = [b[0] for b in bounds[1:]] + [last + 1]
        segments = [(s, e, b[1], b[2]) for s, e, b in zip(starts, ends, bounds)]

    requests: dict[int, int] = {}
    for m in rec.of("InferenceRequest"):
        requests.setdefault(m.message.step, m.publish_time_ns)

    # Each kind of message is split into the segments once: filtering the whole recording per
    # episode made opening a 77-episode file quadratic (minutes of `tether train` start-up).
    seg_starts = np.array([s[0] for s in segments], np.int64)
    seg_ends = np.array([s[1] for s in segments], np.int64)

    def split(ms: list[RecordedMessage]) -> list[list[RecordedMessage]]:
        out: list[list[RecordedMessage]] = [[] for _ in segments]
        if np.any(np.diff(seg_starts) < 0):   # out-of-order statuses: each segment on its own
            return [[m for m in ms if s <= m.publish_time_ns < e] for s, e, *_ in segments]
        t = np.array([m.publish_time_ns for m in ms], np.int64)
        seg = np.searchsorted(seg_starts, t, side="right") - 1
        for m, k, tk in zip(ms, seg.tolist(), t.tolist()):
            if k >= 0 and tk < seg_ends[k]:
                out[k].append(m)
        return out

    by_kind = {"state": split(rec.of("JointState")), "cmd": split(rec.of("JointCommand")),
               "image": split(rec.of("Image")), "chunk": split(rec.of("ActionChunk", "/chunk")),
               "scripted": split(rec.of("ActionChunk", "/scripted_chunk")),
               "status": split(rec.of("SmootherStatus"))}

    episodes = []
    for i, (start, end, st, objects) in enumerate(segments):
        def within(kind: str) -> list[RecordedMessage]:
            return by_kind[kind][i]

        states = within("state")
        n_joints = len(names) or (len(states[0].message.position) if states else 0)
        cmds = within("cmd")
        cams: dict[str, list[RecordedMessage]] = {}
        for m in within("image"):
            cams.setdefault(m.message.camera or m.topic.rsplit("/", 1)[-1], []).append(m)
        cameras = {}
        for cname, ms in cams.items():
            frames = (np.stack([_image_rgb(m.message) for m in ms]) if decode_images
                      else np.zeros((0,), np.uint8))
            cameras[cname] = CameraStream(cname, np.array([m.publish_time_ns for m in ms],
                                                          np.int64), frames,
                                          tuple(m.message.data for m in ms))
        chunk_msgs = within("chunk") or within("scripted")
        status = within("status")
        episodes.append(Episode(
            index=i, episode=st.episode if st else 0, task=st.task if st else "",
            instruction=st.instruction if st else "", seed=st.seed if st else 0,
            success=bool(st.success) if st else False, objects=objects, start_ns=start,
            end_ns=min(end, last + 1), robot_id=robot_id, description=desc,
            joint_names=names,
            time_ns=np.array([m.publish_time_ns for m in states], np.int64),
            joint_position=_stack([m.message.position for m in states], n_joints),
            joint_velocity=_stack([m.message.velocity for m in states], n_joints),
            command_time_ns=np.array([m.publish_time_ns for m in cmds], np.int64),
            command_position=_stack([m.message.position for m in cmds], n_joints),
            cameras=cameras, chunks=_chunks(chunk_msgs, requests),
            status_time_ns=np.array([m.publish_time_ns for m in status], np.int64),
            delay_steps=np.array([m.message.last_delay_steps for m in status], np.float64),
            delay_estimate_steps=np.array([m.message.delay_estimate_steps for m in status],
                                          np.float64)))
    return episodes
