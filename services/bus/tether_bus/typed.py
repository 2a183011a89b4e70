"""Typed publish / subscribe / query over Zenoh for tether.v1 messages.

Every payload is tagged `application/protobuf;<schema>` (Zenoh encoding with schema).
Receivers check the tag before decoding; a wrong or missing tag or undecodable bytes is
rejected with a logged error naming the key expression and the expected schema, counted in
`Bus.rejected`, and never raised into Zenoh's callback thread.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections import Counter
import queue
from typing import Callable, Generic, TypeVar

import zenoh
from google.protobuf.message import DecodeError, Message
from tether_schemas import Error, ErrorCode, schema_name
from tether_schemas.topics import Topic, topic

from tether_bus.errors import PayloadError, QueryTimeout, RemoteError

log = logging.getLogger("tether.bus")
M = TypeVar("M", bound=Message)
R = TypeVar("R", bound=Message)

PROTOBUF = "application/protobuf"

_PRIORITY = {
    "real_time": zenoh.Priority.REAL_TIME, "interactive_high": zenoh.Priority.INTERACTIVE_HIGH,
    "interactive_low": zenoh.Priority.INTERACTIVE_LOW, "data_high": zenoh.Priority.DATA_HIGH,
    "data": zenoh.Priority.DATA, "data_low": zenoh.Priority.DATA_LOW,
    "background": zenoh.Priority.BACKGROUND,
}
_CONGESTION = {"block": zenoh.CongestionControl.BLOCK, "drop": zenoh.CongestionControl.DROP}
_RELIABILITY = {"reliable": zenoh.Reliability.RELIABLE,
                "best_effort": zenoh.Reliability.BEST_EFFORT}


def encoding_of(cls: type[Message] | Message) -> zenoh.Encoding:
    return zenoh.Encoding(f"{PROTOBUF};{schema_name(cls)}")


def decode_payload(key_expr: str, encoding: zenoh.Encoding | str | None, payload: bytes,
                   cls: type[M]) -> M:
    """Check the schema tag and decode; PayloadError says what was wrong and where."""
    expected = schema_name(cls)
    tag = str(encoding) if encoding is not None else ""
    if tag != f"{PROTOBUF};{expected}":
        got = tag or "(no encoding)"
        raise PayloadError(key_expr, expected, f"encoding tag is {got!r}")
    msg = cls()
    try:
        msg.ParseFromString(payload)
    except (DecodeError, RuntimeWarning) as e:
        raise PayloadError(key_expr, expected, f"{len(payload)} bytes do not decode: {e}") from None
    return msg


def _qos(t: Topic) -> dict:
    return dict(congestion_control=_CONGESTION[t.congestion], priority=_PRIORITY[t.priority],
                express=t.express)


class Publisher(Generic[M]):
    """Publishes one message type on one key; fills header seq/stamp/session id."""

    def __init__(self, bus: "Bus", key_expr: str, cls: type[M], t: Topic | None) -> None:
        self._bus, self.key_expr, self._cls = bus, key_expr, cls
        kw = dict(_qos(t), reliability=_RELIABILITY[t.reliability]) if t else {}
        self._pub = bus.session.declare_publisher(key_expr, encoding=encoding_of(cls), **kw)
        self._seq = 0
        self._lock = threading.Lock()

    def put(self, msg: M) -> None:
        if not isinstance(msg, self._cls):
            raise TypeError(f"{self.key_expr} publishes {schema_name(self._cls)}, "
                            f"not {type(msg).__name__}")
        with self._lock:
            self._bus.stamp(msg, self._seq)
            self._seq += 1
            self._pub.put(msg.SerializeToString())

    def undeclare(self) -> None:
        self._pub.undeclare()


class Bus:
    """A Zenoh session plus typed helpers. Cheap to construct around an open session."""

    def __init__(self, session: zenoh.Session, *, name: str = "tether",
                 robot_id: str = "") -> None:
        self.session = session
        self.name = name
        self.robot_id = robot_id
        self.session_id = uuid.uuid4().hex[:16]
        self.rejected: Counter[str] = Counter()  # key expr -> rejected payloads
        self._handles: list = []
        self._pools: list[_Workers] = []

    # -- helpers -------------------------------------------------------------------------
    def stamp(self, msg: Message, seq: int | None = None) -> None:
        """Fill header.stamp_ns / seq / session_id / robot_id where the message has a header."""
        if "header" not in msg.DESCRIPTOR.fields_by_name:
            return
        h = msg.header
        h.stamp_ns = time.time_ns()
        if seq is not None:
            h.seq = seq
        h.session_id = h.session_id or self.session_id
        h.robot_id = h.robot_id or self.robot_id

    def _reject(self, err: PayloadError) -> None:
        self.rejected[err.key_expr] += 1
        log.error("%s (rejected so far on this key: %d)", err, self.rejected[err.key_expr])

    @staticmethod
    def _resolve(name_or_key: str, placeholders: dict) -> tuple[str, Topic | None]:
        if "/" in name_or_key:
            return name_or_key, None
        t = topic(name_or_key)
        return t.format(**placeholders), t

    # -- pub/sub -------------------------------------------------------------------------
    def publisher(self, name_or_key: str, cls: type[M], **placeholders: str) -> Publisher[M]:
        key, t = self._resolve(name_or_key, placeholders)
        p = Publisher(self, key, cls, t)
        self._handles.append(p._pub)
        return p

    def subscribe(self, name_or_key: str, cls: type[M], callback: Callable[[M], None],
                  **placeholders: str):
        """Call `callback(msg)` for every valid message; invalid ones are rejected and counted."""
        key, _ = self._resolve(name_or_key, placeholders)

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = decode_payload(str(sample.key_expr), sample.encoding,
                                     sample.payload.to_bytes(), cls)
            except PayloadError as e:
                self._reject(e)
                return
            try:
                callback(msg)
            except Exception:  # a bad callback must not kill Zenoh's thread
                log.exception("subscriber callback on %s failed", sample.key_expr)

        sub = self.session.declare_subscriber(key, on_sample)
        self._handles.append(sub)
        return sub

    # -- query / queryable ---------------------------------------------------------------
    def queryable(self, name_or_key: str, req_cls: type[M], reply_cls: type[R],
                  handler: Callable[[M], R], *, allow_empty: bool = False, workers: int = 1,
                  **placeholders: str):
        """Serve `handler(request) -> reply`. Bad requests get a tether.v1.Error reply.

        A handler may raise `ReplyError(code, message)` to answer with a specific error.
        `allow_empty`: an empty untagged payload is taken as a default request (describe).
        Handlers run on `workers` threads of their own, never on Zenoh's receive thread: a
        handler that itself queries another service (the expert asking the VLM encoder) would
        otherwise block the very link its reply must come back on when both share one
        transport (client mode through a router).
        """
        key, _ = self._resolve(name_or_key, placeholders)
        reply_enc = encoding_of(reply_cls)
        err_enc = encoding_of(Error)
        expected = schema_name(req_cls)

        def answer_error(query: zenoh.Query, code: int, text: str) -> None:
            err = Error(code=code, message=text, key_expr=key, expected_schema=expected)
            self.stamp(err)
            query.reply_err(err.SerializeToString(), encoding=err_enc)

        pool = _Workers(workers, f"q-{key}")
        self._pools.append(pool)

        def on_query(query: zenoh.Query) -> None:
            if not pool.submit(serve, query):  # closing: answer nothing, finalize now
                query.drop()

        def serve(query: zenoh.Query) -> None:
            try:
                serve_one(query)
            finally:
                query.drop()  # sends the final reply marker now, not at garbage collection

        def serve_one(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            try:
                if allow_empty and not payload and query.encoding is None:
                    req = req_cls()
                else:
                    req = decode_payload(key, query.encoding, payload, req_cls)
            except PayloadError as e:
                self._reject(e)
                code = (ErrorCode.ERROR_CODE_BAD_SCHEMA if "encoding tag" in e.reason
                        else ErrorCode.ERROR_CODE_UNDECODABLE)
                answer_error(query, code, str(e))
                return
            try:
                reply = handler(req)
            except ReplyError as e:
                log.warning("%s: %s", key, e.message)
                answer_error(query, e.code, e.message)
                return
            except Exception as e:
                log.exception("queryable %s failed", key)
                answer_error(query, ErrorCode.ERROR_CODE_INTERNAL, f"{type(e).__name__}: {e}")
                return
            self.stamp(reply)
            query.reply(key, reply.SerializeToString(), encoding=reply_enc)

        q = self.session.declare_queryable(key, on_query)
        self._handles.append(q)
        return q

    def query(self, name_or_key: str, request: Message | None, reply_cls: type[R], *,
              timeout_s: float = 5.0, **placeholders: str) -> R:
        """Send one query; return the first reply, or raise RemoteError / QueryTimeout."""
        key, t = self._resolve(name_or_key, placeholders)
        kw = {}
        if request is not None:
            self.stamp(request)
            kw = dict(payload=request.SerializeToString(), encoding=encoding_of(request))
        if t is not None:
            kw.update(_qos(t))
        replies = self.session.get(key, timeout=timeout_s, **kw)
        for reply in replies:
            if reply.ok is not None:
                s = reply.ok
                return decode_payload(str(s.key_expr), s.encoding, s.payload.to_bytes(),
                                      reply_cls)
            e = reply.err
            try:
                err = decode_payload(key, e.encoding, e.payload.to_bytes(), Error)
            except PayloadError:
                # Not from a tether queryable: Zenoh itself answers (e.g. a router's query
                # timeout) with a plain text error.
                text = e.payload.to_bytes().decode("utf-8", "replace")[:200]
                raise QueryTimeout(key, timeout_s) if "timeout" in text.lower() else \
                    RemoteError(key, Error(code=ErrorCode.ERROR_CODE_UNAVAILABLE,
                                           message=f"zenoh: {text}"))
            raise RemoteError(key, err)
        raise QueryTimeout(key, timeout_s)

    def liveliness_token(self, service: str, instance: str | None = None):
        key = topic("alive").format(service=service, id=instance or self.session_id)
        tok = self.session.liveliness().declare_token(key)
        self._handles.append(tok)
        return tok

    def close(self) -> None:
        for pool in self._pools:
            pool.close()
        for h in reversed(self._handles):
            try:
                h.undeclare()
            except Exception:  # already undeclared or session gone; nothing to keep
                log.debug("undeclare failed", exc_info=True)
        self._handles.clear()


class _Workers:
    """Daemon worker threads for queryable handlers. Unlike ThreadPoolExecutor, whose threads
    are joined at interpreter exit, a handler still running when a service stops cannot hold
    the process up."""

    def __init__(self, n: int, name: str) -> None:
        self._q: queue.Queue = queue.Queue()
        self._closed = False
        self._n = max(1, n)
        for i in range(self._n):
            threading.Thread(target=self._loop, name=f"{name}-{i}", daemon=True).start()

    def submit(self, fn, *args) -> bool:
        if self._closed:
            return False
        self._q.put((fn, args))
        return True

    def _loop(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            fn, args = item
            try:
                fn(*args)
            except Exception:  # serve() handles its own errors; this is a last resort
                log.exception("queryable worker failed")

    def close(self) -> None:
        self._closed = True
        for _ in range(self._n):
            self._q.put(None)


class ReplyError(Exception):
    """Raised by a queryable handler to answer with a tether.v1.Error."""

    def __init__(self, code: int, message: str) -> None:
        self.code = code
        self.message = message
        super().__init__(message)
