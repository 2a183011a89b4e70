"""Schemas: golden vectors round-trip exactly in Python; the key catalogue is consistent."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest
from google.protobuf import json_format

from tether_schemas import file_descriptor_set, message_class, messages
from tether_schemas.tensors import TensorError, expect, from_tensor, to_tensor
from tether_schemas.topics import catalogue, key, topic

TESTDATA = Path(__file__).resolve().parent.parent / "schemas" / "testdata"
CASES = sorted(p.stem for p in TESTDATA.glob("*.json"))


def test_every_message_has_default_and_full_vectors():
    names = {c.split(".")[0] for c in CASES}
    for full in messages():
        short = full.split(".")[-1]
        assert short in names, f"no golden vector for {full}"
        assert f"{short}.default" in CASES and f"{short}.full" in CASES


@pytest.mark.parametrize("case", CASES)
def test_golden_vector_roundtrips_exactly(case):
    cls = message_class("tether.v1." + case.split(".")[0])
    text = (TESTDATA / f"{case}.json").read_text()
    binary = (TESTDATA / f"{case}.binpb").read_bytes()
    decoded = cls.FromString(binary)
    assert json_format.MessageToDict(decoded) == json.loads(text), "decode(binary) != JSON"
    from_json = json_format.Parse(text, cls())
    assert from_json.SerializeToString(deterministic=True) == binary, "encode(JSON) != binary"


def test_nonfinite_floats_survive():
    js = message_class("tether.v1.JointState").FromString(
        (TESTDATA / "JointState.nonfinite.binpb").read_bytes())
    assert math.isnan(js.position[0]) and js.position[1] == math.inf
    assert js.position[2] == -math.inf and math.copysign(1, js.position[3]) == -1


def test_tensor_roundtrip_and_errors():
    import numpy as np

    a = np.arange(12, dtype=">f4").reshape(3, 4)  # big-endian input is converted
    t = to_tensor(a)
    assert np.array_equal(from_tensor(t), a)
    assert expect(t, field="x", dtype=t.dtype, shape=(None, 4)).shape == (3, 4)
    with pytest.raises(TensorError, match="x: shape"):
        expect(t, field="x", dtype=t.dtype, shape=(4, 3))
    t.data = t.data[:-1]
    with pytest.raises(TensorError, match="bytes for shape"):
        from_tensor(t, field="prefix")


def test_catalogue_names_real_messages_and_placeholders():
    import yaml

    raw = yaml.safe_load((TESTDATA.parent / "topics.yaml").read_text())
    known_ph = set(raw["placeholders"])
    for name, t in catalogue().items():
        assert set(t.placeholders()) <= known_ph, f"{name}: unknown placeholder"
        if t.kind != "liveliness":
            message_class(t.type)
        if t.kind == "queryable":
            message_class(t.reply_type)
        assert t.reliability in ("reliable", "best_effort")
        assert t.congestion in ("block", "drop")
    assert key("state", robot="aloha0") == "tether/aloha0/state"
    with pytest.raises(KeyError, match="needs"):
        topic("camera").format(robot="a")
    with pytest.raises(ValueError, match="single key chunk"):
        key("state", robot="a/b")


def test_descriptor_set_is_self_contained():
    from google.protobuf import descriptor_pb2

    fds = descriptor_pb2.FileDescriptorSet.FromString(
        file_descriptor_set(message_class("tether.v1.ActionChunk")))
    names = [f.name for f in fds.file]
    assert names[-1] == "tether/v1/policy.proto" and "tether/v1/common.proto" in names


def test_generated_code_is_marked():
    root = TESTDATA.parent
    for p in [*root.glob("python/tether_schemas/v1/*_pb2.py"), *root.glob("rust/src/generated/*.rs")]:
        assert re.search(r"@generated", p.read_text()[:200]), p
