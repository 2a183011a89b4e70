"""Golden vectors: canonical proto3 JSON + binary encoding of every tether.v1 message.

    python schemas/golden.py           # (re)write schemas/testdata/
    python schemas/golden.py --check   # fail if testdata differs from what this script makes

For each message `M` there are at least `M.default.{json,binpb}` (every field at its default:
empty repeated fields, enums at 0) and `M.full.*` (every field set, recursively). Extra cases
cover NaN/inf floats, a large tensor and the second branch of oneofs. Floats are chosen
exactly representable so that both languages print the same JSON numbers.
Python (tests/test_schemas_golden.py) and Rust (schemas/rust/tests/golden.rs) both check
decode(binary) == JSON and encode(JSON) == binary, byte for byte.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
from google.protobuf import json_format
from google.protobuf.descriptor import FieldDescriptor as F

from tether_schemas import messages
from tether_schemas.tensors import to_tensor
from tether_schemas.v1.common_pb2 import Pose
from tether_schemas.v1.policy_pb2 import ActionChunk
from tether_schemas.v1.robot_pb2 import CameraMount, JointState

OUT = Path(__file__).resolve().parent / "testdata"


def _fill(msg, depth: int = 0, counter: list[int] | None = None) -> None:
    """Set every field of msg to a deterministic non-default value (first oneof branch)."""
    counter = counter if counter is not None else [0]
    seen_oneofs: set[str] = set()
    for f in msg.DESCRIPTOR.fields:
        if f.containing_oneof is not None:
            if f.containing_oneof.name in seen_oneofs:
                continue
            seen_oneofs.add(f.containing_oneof.name)
        counter[0] += 1
        n = counter[0]
        repeated = f.is_repeated
        if f.type == F.TYPE_MESSAGE:
            if depth > 3:
                continue
            if repeated:
                _fill(getattr(msg, f.name).add(), depth + 1, counter)
            else:
                _fill(getattr(msg, f.name), depth + 1, counter)
            continue
        if f.type == F.TYPE_ENUM:
            vals = [v.number for v in f.enum_type.values if v.number != 0]
            v = vals[n % len(vals)]
        elif f.type in (F.TYPE_DOUBLE, F.TYPE_FLOAT):
            v = n + 0.25
        elif f.type == F.TYPE_BOOL:
            v = True
        elif f.type == F.TYPE_STRING:
            v = f"{f.name}_{n}"
        elif f.type == F.TYPE_BYTES:
            v = bytes(range(n % 7, n % 7 + 5))
        elif f.type in (F.TYPE_INT64, F.TYPE_SINT64, F.TYPE_SFIXED64):
            v = -(10**12 + n)
        elif f.type in (F.TYPE_INT32, F.TYPE_SINT32, F.TYPE_SFIXED32):
            v = -n
        else:  # unsigned
            v = 10**12 + n if f.type in (F.TYPE_UINT64, F.TYPE_FIXED64) else n
        if repeated:
            getattr(msg, f.name).extend([v, v])
        else:
            setattr(msg, f.name, v)


def cases() -> dict[str, object]:
    out: dict[str, object] = {}
    for name, cls in sorted(messages().items()):
        short = name.split(".")[-1]
        out[f"{short}.default"] = cls()
        full = cls()
        _fill(full)
        out[f"{short}.full"] = full
    js = JointState(names=["a", "b", "c", "d"], position=[math.nan, math.inf, -math.inf, -0.0],
                    velocity=[1e-300, 1.5e300], effort=[])
    js.header.seq = 2**64 - 1
    js.header.stamp_ns = -(2**63)
    out["JointState.nonfinite"] = js
    big = ActionChunk(step=123456, dt=1 / 32)
    rng = np.random.default_rng(7)
    # values on a 1/1024 grid are exact in float32, so JSON and bytes agree in every language
    big.canonical.CopyFrom(to_tensor((rng.integers(-4096, 4096, (50, 80)) / 1024).astype("<f4")))
    big.mask.CopyFrom(to_tensor(np.arange(80) % 3 == 0))
    big.waypoints.CopyFrom(to_tensor((rng.integers(-4096, 4096, (50, 14)) / 512).astype("<f8")))
    out["ActionChunk.large"] = big
    mount = CameraMount()
    mount.attached.link = "wrist_link"
    mount.attached.link_to_camera.CopyFrom(Pose())
    out["CameraMount.attached"] = mount
    out["Tensor.nonfinite"] = to_tensor(np.array([np.nan, np.inf, -np.inf, 1.0], "<f4"))
    return out


def render(msg) -> tuple[str, bytes]:
    js = json_format.MessageToDict(msg)
    return json.dumps(js, indent=1, sort_keys=True) + "\n", msg.SerializeToString(
        deterministic=True)


def main() -> int:
    ap = argparse.ArgumentParser(description="write or check schemas/testdata golden vectors")
    ap.add_argument("--check", action="store_true")
    a = ap.parse_args()
    want = {}
    for case, msg in cases().items():
        text, data = render(msg)
        want[f"{case}.json"] = text.encode()
        want[f"{case}.binpb"] = data
    if a.check:
        have = {p.name: p.read_bytes() for p in OUT.glob("*.*") if p.suffix in (".json", ".binpb")}
        bad = sorted(set(want) ^ set(have) | {k for k in want if have.get(k) != want[k]})
        if bad:
            print("golden vectors are stale; run `python schemas/golden.py`:\n  " +
                  "\n  ".join(bad), file=sys.stderr)
            return 1
        print(f"golden vectors fresh ({len(want) // 2} cases)")
        return 0
    OUT.mkdir(exist_ok=True)
    for p in OUT.glob("*.*"):
        if p.suffix in (".json", ".binpb"):
            p.unlink()
    for name, data in want.items():
        (OUT / name).write_bytes(data)
    print(f"wrote {len(want) // 2} golden cases to {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
