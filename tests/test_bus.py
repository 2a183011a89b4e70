"""Typed Zenoh bus: cross-language (real Rust and Python processes over loopback) and the
rejection of wrong-schema, truncated and random payloads while the receiver keeps running."""

from __future__ import annotations

import json
import os
import random
import subprocess
import threading
import time

import pytest
import zenoh

from conftest import close_bus, find_free_port, loopback_endpoint
from tether_bus import (
    Bus, PayloadError, QueryTimeout, RemoteError, TransportConfig, TransportConfigError,
    decode_payload, open_session,
)
from tether_schemas import EmbodimentDescription, JointLimit, JointState

PROBE = os.path.join(os.environ.get("TETHER_BIN_DIR", os.path.expanduser(
    "~/.cache/tether/cargo-target/release")), "tether-bus-probe")


@pytest.fixture
def server():
    ep = loopback_endpoint()
    bus = Bus(open_session(TransportConfig(listen=(ep,))), name="test-server")
    yield bus, ep
    close_bus(bus)


def _probe(ep: str, *args: str, timeout: float = 30) -> dict:
    out = subprocess.run([PROBE, "--connect", ep, "--robot", "r0", *args], capture_output=True,
                         text=True, timeout=timeout)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_rust_publishes_python_decodes(server):
    bus, ep = server
    got, lock = [], threading.Lock()
    bus.subscribe("state", JointState, lambda m: (lock.acquire(), got.append(m), lock.release()),
                  robot="r0")
    res = _probe(ep, "publish", "--count", "20", "--period-ms", "5")
    time.sleep(0.3)
    assert res["published"] == 20
    assert len(got) == 20
    assert [m.header.seq for m in got] == list(range(20))
    assert list(got[7].position) == [7.0, 3.5] and got[7].header.robot_id == "r0"
    assert got[0].header.session_id and got[0].header.stamp_ns > 0


def test_rust_queries_python_queryable(server):
    bus, ep = server
    desc = EmbodimentDescription(platform="robot_test", control_rate_hz=500.0,
                                 joints=[JointLimit(name="j0", min_position=-1, max_position=1,
                                                    max_velocity=2, max_acceleration=3,
                                                    max_jerk=4)])
    bus.queryable("describe", EmbodimentDescription, EmbodimentDescription, lambda _r: desc,
                  allow_empty=True, robot="r0")
    res = _probe(ep, "describe")
    assert res["platform"] == "robot_test"
    assert res["joints"][0]["name"] == "j0" and res["joints"][0]["maxJerk"] == 4.0


def test_python_queryable_error_reaches_rust(server):
    bus, ep = server

    def fail(_req):
        from tether_bus import ReplyError
        from tether_schemas import ErrorCode

        raise ReplyError(ErrorCode.ERROR_CODE_UNKNOWN_EMBODIMENT, "robot r0 is not described")

    bus.queryable("describe", EmbodimentDescription, EmbodimentDescription, fail,
                  allow_empty=True, robot="r0")
    res = _probe(ep, "describe")
    assert "ERROR_CODE_UNKNOWN_EMBODIMENT" in res["error"] and "not described" in res["error"]


def _garbage_puts(session: zenoh.Session, key: str) -> int:
    """Wrong tag, missing tag, truncated bytes, random bytes; returns how many were sent."""
    good = JointState(position=[1.0, 2.0, 3.0], names=["a", "b", "c"]).SerializeToString()
    enc_ok = zenoh.Encoding("application/protobuf;tether.v1.JointState")
    sent = [
        (good, zenoh.Encoding("application/protobuf;tether.v1.JointCommand")),  # wrong schema
        (good, zenoh.Encoding("application/json")),                             # wrong encoding
        (good, None),                                                           # no tag
        (good[:-3], enc_ok),                                                    # truncated
        (bytes(random.Random(1).getrandbits(8) | 0x80 for _ in range(64)), enc_ok),  # random
    ]
    for payload, enc in sent:
        session.put(key, payload, **({"encoding": enc} if enc is not None else {}))
    return len(sent)


def test_python_receiver_rejects_bad_payloads_and_keeps_running(server, caplog):
    bus, ep = server
    got = []
    bus.subscribe("state", JointState, got.append, robot="r0")
    peer = Bus(open_session(TransportConfig(connect=(ep,))), name="peer")
    try:
        time.sleep(0.5)
        with caplog.at_level("ERROR", logger="tether.bus"):
            n = _garbage_puts(peer.session, "tether/r0/state")
            time.sleep(0.3)
        pub = peer.publisher("state", JointState, robot="r0")
        pub.put(JointState(position=[42.0]))
        time.sleep(0.3)
    finally:
        close_bus(peer)
    assert bus.rejected["tether/r0/state"] == n
    assert len(got) == 1 and got[0].position[0] == 42.0, "receiver must keep working"
    text = caplog.text
    assert "tether/r0/state" in text and "expected tether.v1.JointState" in text
    assert "tether.v1.JointCommand" in text and "do not decode" in text


def test_rust_receiver_rejects_bad_payloads_and_keeps_running(server):
    bus, ep = server
    result = {}

    def listen():
        result.update(_probe(ep, "listen", "--seconds", "2.5"))

    t = threading.Thread(target=listen)
    t.start()
    time.sleep(1.2)
    n = _garbage_puts(bus.session, "tether/r0/state")
    pub = bus.publisher("state", JointState, robot="r0")
    for i in range(3):
        pub.put(JointState(position=[float(i)]))
    t.join(timeout=20)
    assert result == {"valid": 3, "rejected": n}


def test_queryable_rejects_wrong_schema_with_error_reply(server):
    bus, ep = server
    bus.queryable("describe", EmbodimentDescription, EmbodimentDescription,
                  lambda _r: EmbodimentDescription(platform="x"), robot="r0")
    client = Bus(open_session(TransportConfig(connect=(ep,))), name="client")
    try:
        time.sleep(0.3)
        with pytest.raises(RemoteError, match="ERROR_CODE_BAD_SCHEMA.*expected tether.v1.Embod"):
            client.query("describe", JointState(), EmbodimentDescription, robot="r0")
        ok = client.query("describe", EmbodimentDescription(), EmbodimentDescription, robot="r0")
        assert ok.platform == "x"
        with pytest.raises(QueryTimeout):
            client.query("describe", None, EmbodimentDescription, timeout_s=0.3, robot="nobody")
    finally:
        close_bus(client)


def test_decode_payload_errors_name_key_and_schema():
    with pytest.raises(PayloadError) as e:
        decode_payload("tether/x/state", None, b"", JointState)
    assert "tether/x/state" in str(e.value) and "tether.v1.JointState" in str(e.value)


def test_config_never_multicasts(tmp_path):
    conf = TransportConfig(connect=(loopback_endpoint(),)).to_zenoh()
    assert conf.get_json("scouting/multicast/enabled") == "false"
    bad = tmp_path / "z.json5"
    bad.write_text('{ scouting: { multicast: { enabled: true } } }')
    with pytest.raises(TransportConfigError, match="multicast"):
        TransportConfig(config_file=str(bad)).to_zenoh()
    with pytest.raises(TransportConfigError, match="mode"):
        TransportConfig(mode="broker")
    with pytest.raises(TransportConfigError, match="endpoint"):
        TransportConfig(connect=("127.0.0.1:7447",))


def test_rust_probe_help_lists_transport_flags():
    out = subprocess.run([PROBE, "--help"], capture_output=True, text=True, timeout=10)
    for flag in ("--mode", "--connect", "--listen", "--config"):
        assert flag in out.stdout
    assert find_free_port() > 0


def test_rust_binaries_are_built_under_tether_test():
    """Tests that need the Rust binaries skip when run by hand without them; under
    `./tether test` (TETHER_BIN_DIR set) a missing binary is a failure, never a skip."""
    bin_dir = os.environ.get("TETHER_BIN_DIR")
    if not bin_dir:
        pytest.skip("not run through ./tether (TETHER_BIN_DIR unset)")
    for name in ("tether-smoother", "tether-bus-probe", "tether-schemagen"):
        assert os.path.exists(os.path.join(bin_dir, name)), f"{name} missing in {bin_dir}"
