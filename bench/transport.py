"""Transport benchmark: the standard chunk request/reply over loopback Zenoh, typed vs raw.

Two processes: this one (the client, like the smoother) and a server it spawns (like the
action expert's front door). The server has two queryables:
  proto  the typed path: `Bus.queryable` checks the schema tag, parses the InferenceRequest,
         decodes it fully (3 JPEG views -> uint8 arrays, joint state, RTC prefix tensor) and
         answers an ActionChunk (canonical 50x80 f32, mask, waypoints 50x16 f64, timings);
  raw_jpeg  the same byte sizes as raw length-prefixed frames; the server decodes the same 3
         JPEGs and answers raw bytes of the reply's size: the same work without protobuf or
         the typed Bus. `ratio_p50` = proto / raw_jpeg is what tether's transport costs;
  raw    the floor: the same byte sizes echoed back without parsing (reported as well);
  proto_nojpeg  the typed path with the JPEG decode skipped.
Blocks of every kind alternate so that load from other processes on this shared host hits
both alike. Prints a table and, as the last line, one JSON object; writes result.json and a
latency histogram PNG to --out.
"""

from __future__ import annotations

import argparse
import io
import json
import logging
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image as PILImage

log = logging.getLogger("tether.bench.transport")

H, D, N_JOINTS = 50, 80, 16          # chunk horizon, canonical dims, native joints (bimanual)
CAMERAS = ("top", "left_wrist", "right_wrist")
SIZE = 224
MODEL = "bench"   # the catalogue's `infer` key (and its QoS) with model=bench
MODEL_NOJPEG = "bench-nojpeg"   # same, but the server leaves the JPEG bytes undecoded
RAW_KEY = "tether/bench/raw/echo"
RAW_JPEG_KEY = "tether/bench/raw/jpeg"   # raw framing, but the server decodes the JPEGs too
INSTRUCTION = "pick up the red cube and place it in the blue bowl on the left"


# -- payload -------------------------------------------------------------------------------
def realistic_image(seed: int) -> np.ndarray:
    """Gradient + blobs + sigma=8 noise: compresses like a camera frame (~16 KB at q=90)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:SIZE, 0:SIZE].astype(np.float32)
    img = np.stack([x / SIZE * 200, y / SIZE * 180, (x + y) / (2 * SIZE) * 160], -1) + 30
    for _ in range(6):
        cx, cy, r = rng.uniform(20, SIZE - 20, 2).tolist() + [rng.uniform(10, 40)]
        mask = (x - cx) ** 2 + (y - cy) ** 2 < r * r
        img[mask] = rng.uniform(0, 255, 3)
    img += rng.normal(0, 8, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    buf = io.BytesIO()
    PILImage.fromarray(rgb, mode="RGB").save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def description():
    """A complete bimanual EmbodimentDescription (16 joints, 3 cameras), as describe returns."""
    from tether_schemas import (
        ArmSlot, CameraInfo, CameraIntrinsics, EmbodimentDescription, EndEffectorType,
        JointLimit, ModelFormat,
    )

    desc = EmbodimentDescription(
        platform="robot_aloha", model_format=ModelFormat.MODEL_FORMAT_MJCF,
        model_uri="pkg://gym_aloha/assets/bimanual_viperx_transfer_cube.xml",
        control_rate_hz=500.0, policy_rate_hz=30.0, base_frame="world")
    arm = ["waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate"]
    for i, side in enumerate(("left", "right")):
        names = [f"{side}/{j}" for j in arm] + [f"{side}/left_finger", f"{side}/right_finger"]
        for n in names:
            desc.joints.append(JointLimit(name=n, min_position=-3.0, max_position=3.0,
                                          max_velocity=3.0, max_acceleration=20.0,
                                          max_jerk=400.0))
        ee = (EndEffectorType.END_EFFECTOR_TYPE_DUAL_ARM_LEFT if i == 0
              else EndEffectorType.END_EFFECTOR_TYPE_DUAL_ARM_RIGHT)
        desc.arms.append(ArmSlot(arm_index=i, ee_type=ee, arm_joints=names[:6],
                                 gripper_joint=names[6], ee_frame=f"{side}/gripper_link",
                                 reference_camera=f"{side}_wrist"))
    for name in CAMERAS:
        cam = CameraInfo(name=name, view_direction="arm side", calibrated=True, rate_hz=30.0,
                         intrinsics=CameraIntrinsics(width=SIZE, height=SIZE, fx=200.0,
                                                     fy=200.0, cx=112.0, cy=112.0))
        cam.mount.fixed_in_base.rotation.w = 1.0
        desc.cameras.append(cam)
    return desc


class RequestBuilder:
    """Builds the standard request the way the smoother does: latest JPEG frames (already
    compressed by the gateway), the latest state, the remainder of the current chunk."""

    def __init__(self) -> None:
        self.frames = [jpeg(realistic_image(i)) for i in range(len(CAMERAS))]
        self.desc = description()
        rng = np.random.default_rng(7)
        self.prefix = rng.normal(0, 0.3, (H, D)).astype(np.float32)
        self.q = rng.uniform(-1, 1, N_JOINTS)

    def build(self, step: int):
        from tether_schemas import (
            Image, ImageEncoding, InferenceRequest, JointState, PromptFields, RtcFields,
            RtcMethod,
        )
        from tether_schemas.tensors import to_tensor

        req = InferenceRequest(step=step, timeout_ms=500)
        req.embodiment.CopyFrom(self.desc)
        req.observation.state.CopyFrom(JointState(position=self.q.tolist(),
                                                  velocity=[0.0] * N_JOINTS))
        for name, data in zip(CAMERAS, self.frames):
            req.observation.images.append(Image(
                camera=name, encoding=ImageEncoding.IMAGE_ENCODING_JPEG, width=SIZE,
                height=SIZE, data=data, joint_position=self.q.tolist()))
        req.prompt.CopyFrom(PromptFields(embodiment="robot_aloha", instruction=INSTRUCTION,
                                         speed=1000, fps=30, camera_view_direction="arm side"))
        req.rtc.CopyFrom(RtcFields(method=RtcMethod.RTC_METHOD_SOFT_IDENTITY,
                                   prefix=to_tensor(self.prefix), prefix_start_step=step,
                                   delay_steps=4, execution_horizon=25))
        return req

    def raw(self, size: int, step: int) -> bytes:
        """The same content as opaque bytes (length-prefixed frames, arrays), padded to `size`."""
        parts = [step.to_bytes(8, "little")]
        for f in self.frames:
            parts += [len(f).to_bytes(4, "little"), f]
        parts += [self.q.tobytes(), self.prefix.tobytes()]
        body = b"".join(parts)
        return body + bytes(max(0, size - len(body)))


# -- server --------------------------------------------------------------------------------
def decode_jpeg(data: bytes) -> np.ndarray:
    im = PILImage.open(io.BytesIO(data))
    return np.asarray(im if im.mode == "RGB" else im.convert("RGB"))


def decode_request(req, *, jpeg: bool = True) -> dict:
    """Everything the action expert needs as arrays (JPEG decode included unless `jpeg` is
    False: the `bench-nojpeg` variant isolates what protobuf and the typed Bus cost)."""
    from tether_schemas import DType
    from tether_schemas.tensors import expect

    images = [decode_jpeg(im.data) if jpeg else im.data for im in req.observation.images]
    return dict(images=images, q=np.array(req.observation.state.position),
                prefix=expect(req.rtc.prefix, field="rtc.prefix", dtype=DType.DTYPE_FLOAT32,
                              shape=(None, D)),
                instruction=req.prompt.instruction, n_joints=len(req.embodiment.joints))


def transport(no_shm: bool, **kw):
    from tether_bus import TransportConfig

    # Same-host payloads over 3 KB go through /dev/shm by default; the WiFi hop has no SHM.
    extra = {"transport/shared_memory/enabled": False} if no_shm else {}
    return TransportConfig(mode="peer", extra=extra, **kw)


def serve(listen: str, no_shm: bool) -> int:
    from tether_bus import Bus, open_session
    from tether_schemas import ActionChunk, ActionMode, InferenceRequest, StageTimings
    from tether_schemas.tensors import to_tensor

    session = open_session(transport(no_shm, listen=(listen,)))
    bus = Bus(session, name="bench-server")
    mask = np.zeros(D, dtype=bool)
    mask[:58] = True
    wp = np.zeros((H, N_JOINTS))
    reply_size = {"n": 0}

    def on_infer(req: InferenceRequest, jpeg: bool = True) -> ActionChunk:
        t0 = time.perf_counter()
        obs = decode_request(req, jpeg=jpeg)
        t1 = time.perf_counter()
        canonical = obs["prefix"].copy()
        canonical[0, 0] = float(req.step)   # the client checks it came back
        waypoints = wp + obs["q"][None, : obs["n_joints"]]
        chunk = ActionChunk(step=req.step, dt=1 / 30, canonical=to_tensor(canonical),
                            mask=to_tensor(mask), waypoints=to_tensor(waypoints),
                            mode=ActionMode.ACTION_MODE_JOINT, model_id="bench",
                            rtc_method=req.rtc.method)
        t2 = time.perf_counter()
        chunk.timings.CopyFrom(StageTimings(decode_ms=(t1 - t0) * 1e3,
                                            total_ms=(t2 - t0) * 1e3))
        return chunk

    bus.queryable("infer", InferenceRequest, ActionChunk, on_infer, model=MODEL)
    bus.queryable("infer", InferenceRequest, ActionChunk, lambda r: on_infer(r, jpeg=False),
                  model=MODEL_NOJPEG)

    def on_raw(query) -> None:
        n = int.from_bytes(query.payload.to_bytes()[:8], "little") if query.payload else 0
        size = reply_size["n"] if n else 8
        query.reply(RAW_KEY, n.to_bytes(8, "little") + bytes(max(0, size - 8)))

    def on_size(query) -> None:   # the client tells the raw echo how big the typed reply is
        reply_size["n"] = int(query.payload.to_bytes())
        query.reply("tether/bench/raw/size", b"ok")

    def on_raw_jpeg(query) -> None:
        # Same server work as the typed path (3 JPEG decodes), raw length-prefixed framing.
        data = query.payload.to_bytes() if query.payload else b""
        n, off = int.from_bytes(data[:8], "little"), 8
        for _ in CAMERAS:
            ln = int.from_bytes(data[off:off + 4], "little")
            decode_jpeg(data[off + 4:off + 4 + ln])
            off += 4 + ln
        query.reply(RAW_JPEG_KEY, n.to_bytes(8, "little") + bytes(max(0, reply_size["n"] - 8)))

    raw_q = session.declare_queryable(RAW_KEY, on_raw)
    raw_jpeg_q = session.declare_queryable(RAW_JPEG_KEY, on_raw_jpeg)
    size_q = session.declare_queryable("tether/bench/raw/size", on_size)
    print("READY", flush=True)
    try:
        sys.stdin.read()   # until the client closes our stdin (or dies)
    finally:
        raw_q.undeclare()
        raw_jpeg_q.undeclare()
        size_q.undeclare()
        bus.close()
        session.close()
    return 0


# -- client --------------------------------------------------------------------------------
def percentiles(xs: list[float]) -> dict:
    a = np.asarray(xs)
    return {p: float(np.percentile(a, q)) for p, q in
            (("p50", 50), ("p90", 90), ("p99", 99))} | {"mean": float(a.mean())}


def in_process_codec(builder: RequestBuilder, n: int = 300) -> dict:
    """Median protobuf encode/decode of the request in this process (no transport, no JPEG)."""
    from tether_schemas import InferenceRequest

    req = builder.build(1)
    enc, dec, full = [], [], []
    for i in range(n):
        t0 = time.perf_counter()
        r = builder.build(i)
        t1 = time.perf_counter()
        data = r.SerializeToString()
        t2 = time.perf_counter()
        InferenceRequest().ParseFromString(data)
        t3 = time.perf_counter()
        decode_request(req)
        t4 = time.perf_counter()
        enc.append(t2 - t1)
        dec.append(t3 - t2)
        full.append(t4 - t3)
    return dict(encode_us=float(np.median(enc)) * 1e6, decode_us=float(np.median(dec)) * 1e6,
                full_decode_us=float(np.median(full)) * 1e6)


def wait_ready(session, proc: subprocess.Popen, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"bench server exited with {proc.returncode}")
        replies = list(session.get("tether/bench/raw/size", payload=b"0", timeout=0.5))
        if any(r.ok is not None for r in replies):
            return
        time.sleep(0.1)
    raise RuntimeError("bench server did not answer within %.0f s" % timeout_s)


def run_client(args, endpoint: str, proc: subprocess.Popen) -> dict:
    import zenoh
    from tether_bus import Bus, open_session
    from tether_schemas import ActionChunk, DType
    from tether_schemas.tensors import expect

    session = open_session(transport(args.no_shm, connect=(endpoint,)))
    bus = Bus(session, name="bench-client")
    try:
        wait_ready(session, proc)
        builder = RequestBuilder()
        req_size = len(builder.build(0).SerializeToString())
        probe = bus.query("infer", builder.build(0), ActionChunk, timeout_s=5.0, model=MODEL)
        reply_size = len(probe.SerializeToString())
        list(session.get("tether/bench/raw/size", payload=str(reply_size).encode(), timeout=2))
        qos = dict(congestion_control=zenoh.CongestionControl.BLOCK,
                   priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)

        def proto_rt(step: int, model: str = MODEL) -> tuple[float, float]:
            t0 = time.perf_counter()
            chunk = bus.query("infer", builder.build(step), ActionChunk, timeout_s=5.0,
                              model=model)
            canonical = expect(chunk.canonical, field="canonical", dtype=DType.DTYPE_FLOAT32,
                               shape=(H, D))
            expect(chunk.waypoints, field="waypoints", dtype=DType.DTYPE_FLOAT64,
                   shape=(H, N_JOINTS))
            t1 = time.perf_counter()
            if canonical[0, 0] != float(step):
                raise RuntimeError(f"reply of step {step} carries {canonical[0, 0]}")
            return (t1 - t0) * 1e3, chunk.timings.decode_ms

        def raw_rt(step: int, key: str = RAW_KEY) -> tuple[float, float]:
            t0 = time.perf_counter()
            payload = builder.raw(req_size, step)
            replies = session.get(key, payload=payload, timeout=5.0,
                                  consolidation=zenoh.ConsolidationMode.NONE, **qos)
            data = next(iter(replies)).ok.payload.to_bytes()
            t1 = time.perf_counter()
            if int.from_bytes(data[:8], "little") != step or len(data) != reply_size:
                raise RuntimeError(f"raw echo of step {step} is wrong ({len(data)} B)")
            return (t1 - t0) * 1e3, 0.0

        kinds = (("proto", proto_rt), ("raw", raw_rt),
                 ("raw_jpeg", lambda k: raw_rt(k, RAW_JPEG_KEY)),
                 ("proto_nojpeg", lambda k: proto_rt(k, MODEL_NOJPEG)))
        step = 1
        for _ in range(args.warmup):
            for _kind, fn in kinds:
                fn(step)
                step += 1
        res = {"proto": [], "raw": [], "raw_jpeg": [], "proto_nojpeg": [], "server_decode": []}
        block = max(1, args.block)
        done = 0
        while done < args.n:
            k = min(block, args.n - done)
            for kind, fn in kinds:
                for _ in range(k):
                    rtt, srv = fn(step)
                    step += 1
                    res[kind].append(rtt)
                    if kind == "proto":
                        res["server_decode"].append(srv)
            done += k
            print(f"  {done}/{args.n} round trips of each kind", file=sys.stderr, flush=True)
        res["req_size"], res["reply_size"] = req_size, reply_size
        res["jpeg_sizes"] = [len(f) for f in builder.frames]
        res["codec"] = in_process_codec(builder)
        return res
    finally:
        bus.close()
        session.close()


def histogram(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    hi = float(np.percentile(res["proto"] + res["raw"], 99.5))
    bins = np.linspace(0, hi, 60)
    ax.hist(res["raw"], bins=bins, alpha=0.6, label="raw bytes echo (same sizes)")
    ax.hist(res["raw_jpeg"], bins=bins, alpha=0.6, label="raw bytes + same JPEG decode")
    ax.hist(res["proto_nojpeg"], bins=bins, alpha=0.6, label="protobuf, no JPEG decode")
    ax.hist(res["proto"], bins=bins, alpha=0.6, label="protobuf + full decode (JPEG)")
    ax.set_xlabel("round trip (ms)")
    ax.set_ylabel("count")
    ax.set_title(f"chunk request {res['req_size']} B / reply {res['reply_size']} B, loopback Zenoh")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tether bench transport", description=__doc__.split("\n")[0])
    p.add_argument("--n", type=int, default=300, help="timed round trips of each kind")
    p.add_argument("--warmup", type=int, default=20, help="untimed round trips of each kind")
    p.add_argument("--block", type=int, default=50, help="round trips per alternating block")
    p.add_argument("--out", default="runs/bench-transport", help="folder for result.json + PNG")
    p.add_argument("--no-shm", action="store_true",
                   help="disable Zenoh shared memory (measure the loopback TCP path)")
    p.add_argument("--serve", metavar="ENDPOINT", help=argparse.SUPPRESS)  # server role
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if args.serve:
        return serve(args.serve, args.no_shm)

    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    server = subprocess.Popen([sys.executable, __file__, "--serve", endpoint,
                               *(["--no-shm"] if args.no_shm else [])],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    try:
        line = server.stdout.readline()
        if b"READY" not in line:
            raise RuntimeError(f"bench server failed to start: {line!r}")
        print(f"transport bench: server pid {server.pid} on {endpoint}; "
              f"{args.warmup} warm-up + {args.n} timed round trips per kind", file=sys.stderr)
        res = run_client(args, endpoint, server)
    finally:
        server.stdin.close()   # the server's stdin EOF is its signal to close cleanly
        try:
            server.wait(timeout=5)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()

    proto, raw = percentiles(res["proto"]), percentiles(res["raw"])
    nojpeg = percentiles(res["proto_nojpeg"])
    raw_jpeg = percentiles(res["raw_jpeg"])
    srv = percentiles(res["server_decode"])
    codec = res["codec"]
    print(f"\nrequest {res['req_size']} B (JPEG {res['jpeg_sizes']} B), reply "
          f"{res['reply_size']} B, {args.n} round trips each\n")
    print("| path | p50 ms | p90 ms | p99 ms | mean ms |\n|---|---|---|---|---|")
    for name, st in (("protobuf (typed Bus, full decode)", proto),
                     ("raw bytes, same JPEG decode", raw_jpeg), ("raw bytes echo", raw),
                     ("protobuf, server skips JPEG decode", nojpeg),
                     ("  server decode inside protobuf rt", srv)):
        print(f"| {name} | {st['p50']:.3f} | {st['p90']:.3f} | {st['p99']:.3f} | "
              f"{st['mean']:.3f} |")
    # Same work on both sides (the server decodes the 3 JPEGs in both), only the framing and
    # the typed Bus differ: that is what tether's transport costs over raw Zenoh.
    ratio = proto["p50"] / raw_jpeg["p50"]
    ratio_nojpeg = nojpeg["p50"] / raw["p50"]
    ratio_echo = proto["p50"] / raw["p50"]
    print(f"\nratio p50 {ratio:.2f} (typed vs raw, both decoding the JPEGs; goal <= 1.3); "
          f"without any JPEG decode {ratio_nojpeg:.2f}; typed vs bare echo {ratio_echo:.2f}")
    print(f"in-process request protobuf encode {codec['encode_us']:.0f} us, decode "
          f"{codec['decode_us']:.0f} us, full decode incl. 3 JPEG {codec['full_decode_us']:.0f} us")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result = dict(
        rtt_ms_p50=round(proto["p50"], 4), rtt_ms_p99=round(proto["p99"], 4),
        raw_rtt_ms_p50=round(raw_jpeg["p50"], 4), raw_rtt_ms_p99=round(raw_jpeg["p99"], 4),
        raw_echo_rtt_ms_p50=round(raw["p50"], 4),
        ratio_p50=round(ratio, 3), ratio_p50_nojpeg=round(ratio_nojpeg, 3),
        ratio_p50_vs_echo=round(ratio_echo, 3),
        nojpeg_rtt_ms_p50=round(nojpeg["p50"], 4),
        server_decode_ms_p50=round(srv["p50"], 4),
        encode_us=round(codec["encode_us"], 1), decode_us=round(codec["decode_us"], 1),
        full_decode_us=round(codec["full_decode_us"], 1),
        request_bytes=res["req_size"], reply_bytes=res["reply_size"], n=args.n,
        warmup=args.warmup, shm=not args.no_shm, histogram=str(out / "latency_hist.png"))
    histogram(res, out / "latency_hist.png")
    (out / "result.json").write_text(json.dumps(
        result | {"rtt_ms": res["proto"], "raw_rtt_ms": res["raw"],
                  "nojpeg_rtt_ms": res["proto_nojpeg"]}, indent=1))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
