"""MCAP file writing for tether messages: protobuf schemas, one channel per key expression.

Foxglove and every MCAP reader decode the file on their own: each schema record carries the
message's FileDescriptorSet (encoding "protobuf"), each channel's topic is the Zenoh key
expression and its message encoding is "protobuf".

Crash safety: chunks are small and `flush()` closes the open chunk and flushes the file, so a
process killed mid-run leaves a file that reads up to its last complete chunk (no summary, no
footer; `tether_recorder.reader` and the mcap stream reader handle that).
Not thread-safe: one writer thread owns a sink.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

from mcap.writer import CompressionType, Writer
from tether_schemas import file_descriptor_set, message_class

log = logging.getLogger("tether.recorder.mcap")

PROFILE = ""   # no ROS profile: plain protobuf MCAP
LIBRARY = "tether-recorder"
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}


class SinkError(RuntimeError):
    """The MCAP file cannot be written (bad path, unknown schema, closed sink)."""


@dataclass(frozen=True)
class SinkConfig:
    path: str
    # Small chunks bound what a crash can lose (one chunk) at a small cost in compression.
    chunk_size: int = 256 * 1024
    compression: str = "zstd"

    def __post_init__(self) -> None:
        if self.compression not in COMPRESSIONS:
            raise SinkError(f"compression {self.compression!r}: use one of {sorted(COMPRESSIONS)}")
        if not 4 * 1024 <= self.chunk_size <= 64 * 1024 * 1024:
            raise SinkError(f"chunk_size={self.chunk_size} outside [4 KiB, 64 MiB]")


class McapSink:
    """Open with `open()`, add messages/metadata, `flush()` often, `close()` once."""

    def __init__(self, config: SinkConfig) -> None:
        self.config = config
        self._file = None
        self._writer: Writer | None = None
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.messages = 0
        self.bytes_in = 0

    def open(self) -> None:
        path = Path(self.config.path)
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._file = open(path, "wb")
        except OSError as e:
            raise SinkError(f"cannot write {path}: {e}") from None
        self._writer = Writer(self._file, chunk_size=self.config.chunk_size,
                              compression=COMPRESSIONS[self.config.compression])
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._file.flush()

    def _w(self) -> Writer:
        if self._writer is None:
            raise SinkError(f"{self.config.path}: sink is not open")
        return self._writer

    def _schema_id(self, schema: str) -> int:
        sid = self._schemas.get(schema)
        if sid is None:
            try:
                cls = message_class(schema)
            except KeyError as e:
                raise SinkError(str(e)) from None
            sid = self._w().register_schema(name=schema, encoding="protobuf",
                                            data=file_descriptor_set(cls))
            self._schemas[schema] = sid
        return sid

    def channel(self, topic: str, schema: str) -> int:
        """Channel id of `topic` (registered with `schema` on first use)."""
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._w().register_channel(topic=topic, message_encoding="protobuf",
                                             schema_id=self._schema_id(schema))
            self._channels[topic] = cid
        return cid

    def write(self, topic: str, schema: str, data: bytes, *, log_time_ns: int,
              publish_time_ns: int, sequence: int = 0) -> None:
        cid = self.channel(topic, schema)
        # MCAP's sequence field is 32-bit; a long-running publisher's seq wraps there.
        self._w().add_message(channel_id=cid, log_time=log_time_ns, data=data,
                              publish_time=publish_time_ns, sequence=sequence & 0xFFFFFFFF)
        self.messages += 1
        self.bytes_in += len(data)

    def metadata(self, name: str, values: dict) -> None:
        """A metadata record; values are stringified (non-strings as JSON)."""
        data = {k: v if isinstance(v, str) else json.dumps(v) for k, v in values.items()}
        self._w().add_metadata(name, data)

    def flush(self, *, fsync: bool = False) -> None:
        """Close the open chunk and push it to the OS (and to the disk with `fsync`)."""
        if self._writer is None:
            return
        self._writer.flush()
        if fsync:
            os.fsync(self._file.fileno())

    def close(self) -> None:
        """Write the summary and footer (a file without them still reads; see module doc)."""
        if self._writer is None:
            return
        try:
            self._writer.finish()
        finally:
            self._file.close()
            self._writer = None
            self._file = None
        log.info("closed %s: %d messages, %.1f MB of payload", self.config.path,
                 self.messages, self.bytes_in / 1e6)
