"""The policy service end to end over loopback Zenoh: vlm_encoder + action_expert processes,
a real tiny checkpoint, the real embodiment codec (ALOHA bimanual, UR5e single arm)."""

from __future__ import annotations

import io
import subprocess
import time

import numpy as np
import pytest

from conftest import PYTHON, REPO, close_bus, open_bus, untrained_checkpoint
from embodiments import aloha_description, random_q, ur5e_description
from tether_bus import RemoteError
from tether_schemas import ErrorCode
from tether_schemas.tensors import from_tensor, to_tensor
from tether_schemas.v1.policy_pb2 import ActionChunk, InferenceRequest, RtcMethod
from tether_schemas.v1.robot_pb2 import Image, ImageEncoding

H = 32


def _jpeg(a: np.ndarray, camera: str) -> Image:
    from PIL import Image as PILImage

    buf = io.BytesIO()
    PILImage.fromarray(a).save(buf, format="JPEG", quality=85)
    return Image(camera=camera, encoding=ImageEncoding.IMAGE_ENCODING_JPEG, width=a.shape[1],
                 height=a.shape[0], data=buf.getvalue())


def make_request(desc, rng, step: int = 0) -> InferenceRequest:
    req = InferenceRequest(embodiment=desc, step=step, timeout_ms=20000)
    req.observation.state.position.extend(random_q(desc, rng).tolist())
    for c in desc.cameras:
        req.observation.images.append(
            _jpeg(rng.integers(0, 256, (240, 320, 3), dtype=np.uint8), c.name))
    req.prompt.embodiment = desc.platform
    req.prompt.instruction = "Pick up the cube."
    req.prompt.fps = 30
    req.header.trace_id = "cd" * 16
    return req


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    ck = tmp_path_factory.mktemp("ck") / "tiny"
    return untrained_checkpoint(ck)


def launch_services(launch, ck, model: str, name: str = ""):
    """The VLM encoder and the action expert serving `ck` as `model`: (vlm, expert, the
    expert's endpoint). A chain as in deployment: client -> expert (front door) -> VLM
    encoder. Peers do not forward for each other, so each hop is an explicit connect to a
    listener."""
    from conftest import find_free_port

    vlm_ep, ep = (f"tcp/127.0.0.1:{find_free_port()}" for _ in range(2))
    env = {"HF_HUB_OFFLINE": "1"}
    vlm = launch.python_module(f"vlm{name}", "tether_vlm", "--model", model, "--checkpoint",
                               str(ck), "--listen", vlm_ep, env=env)
    assert vlm.wait_for_log("ready", 60), vlm.log_text()
    expert = launch.python_module(f"expert{name}", "tether_expert", "--model", model,
                                  "--checkpoint", str(ck), "--vlm-model", model,
                                  "--connect", vlm_ep, "--listen", ep, env=env)
    assert expert.wait_for_log("ready", 60), expert.log_text()
    return vlm, expert, ep


@pytest.fixture(scope="module")
def system(launch_module, checkpoint):
    vlm, expert, ep = launch_services(launch_module, checkpoint, "tiny")
    bus = open_bus(ep)
    yield bus, vlm, expert
    close_bus(bus)


def infer(bus, req, timeout_s: float = 30.0, model: str = "tiny") -> ActionChunk:
    last = None
    for _ in range(20):  # routes to a freshly declared queryable may need a moment
        try:
            return bus.query("infer", req, ActionChunk, timeout_s=timeout_s, model=model)
        except RemoteError:
            raise
        except Exception as e:  # QueryTimeout while routes settle
            last = e
            time.sleep(0.2)
    raise AssertionError(f"no answer: {last}")


@pytest.mark.parametrize("which", ["aloha", "ur5e"])
def test_infer_chunk(system, which):
    bus, _, expert = system
    desc = aloha_description() if which == "aloha" else ur5e_description()
    rng = np.random.default_rng(0)
    req = make_request(desc, rng, step=42)
    try:
        chunk = infer(bus, req)
    except RemoteError as e:  # show both services' logs: the failure is usually in there
        raise AssertionError(f"{e}\n--- vlm ---\n{system[1].log_text()[-3000:]}\n--- expert ---\n"
                             f"{expert.log_text()[-3000:]}") from None
    canon, mask = from_tensor(chunk.canonical), from_tensor(chunk.mask)
    wp = from_tensor(chunk.waypoints)
    assert canon.shape == (H, 80) and canon.dtype == np.float32
    assert mask.dtype == bool and mask.shape == (80,) and mask.any()
    assert (canon[:, ~mask] == 0).all()
    assert wp.shape == (H, len(desc.joints)) and wp.dtype == np.float64
    lo = np.array([j.min_position for j in desc.joints])
    hi = np.array([j.max_position for j in desc.joints])
    assert (wp >= lo - 1e-9).all() and (wp <= hi + 1e-9).all()
    assert chunk.step == 42 and chunk.dt == pytest.approx(1.0 / desc.policy_rate_hz)
    assert chunk.header.trace_id == "cd" * 16 and chunk.model_id == "tiny"
    t = chunk.timings
    assert t.total_ms > 0 and t.encode_ms > 0 and t.sample_ms > 0 and t.codec_ms > 0
    assert t.total_ms >= t.encode_ms + t.sample_ms


@pytest.mark.parametrize("method", [RtcMethod.RTC_METHOD_SOFT_VJP,
                                    RtcMethod.RTC_METHOD_SOFT_IDENTITY,
                                    RtcMethod.RTC_METHOD_HARD_MASK])
def test_infer_with_rtc_continues_previous_chunk(system, method):
    bus, _, _ = system
    desc = aloha_description()
    rng = np.random.default_rng(1)
    first = infer(bus, make_request(desc, rng, step=100))
    old = from_tensor(first.canonical)
    mask = from_tensor(first.mask)
    req = make_request(desc, rng, step=105)
    req.rtc.method = method
    req.rtc.prefix.CopyFrom(to_tensor(np.ascontiguousarray(old[5:])))
    req.rtc.prefix_start_step = 105
    req.rtc.delay_steps = 4
    req.rtc.execution_horizon = 10
    new = infer(bus, req)
    assert new.rtc_method == method
    c = from_tensor(new.canonical)
    # Identity stats: normalised == canonical, so the tolerance is in normalised units.
    assert np.abs(c[:4] - old[5:9])[:, mask].max() < 0.1


def _expect_error(bus, req, code, match: str):
    with pytest.raises(RemoteError, match=match) as e:
        bus.query("infer", req, ActionChunk, timeout_s=30, model="tiny")
    assert e.value.error.code == code, e.value.error.message


def test_bad_requests_get_errors_and_service_keeps_serving(system):
    bus, _, expert = system
    desc = aloha_description()
    rng = np.random.default_rng(2)
    infer(bus, make_request(desc, rng))  # routes up

    req = make_request(desc, rng)
    del req.observation.images[1]
    _expect_error(bus, req, ErrorCode.ERROR_CODE_MISSING_CAMERA, "lacks cameras")

    req = make_request(desc, rng)
    del req.observation.state.position[-1]
    _expect_error(bus, req, ErrorCode.ERROR_CODE_INVALID_ARGUMENT, "joints")

    req = make_request(desc, rng)
    req.observation.state.position[3] = float("nan")
    _expect_error(bus, req, ErrorCode.ERROR_CODE_INVALID_ARGUMENT, "NaN")

    req = make_request(desc, rng)
    req.embodiment.platform = "robot_unknown"
    _expect_error(bus, req, ErrorCode.ERROR_CODE_UNKNOWN_EMBODIMENT, "robot_unknown")

    req = make_request(desc, rng)
    req.rtc.method = RtcMethod.RTC_METHOD_SOFT_VJP
    req.rtc.prefix.CopyFrom(to_tensor(np.zeros((5, 79), np.float32)))
    _expect_error(bus, req, ErrorCode.ERROR_CODE_INVALID_ARGUMENT, "rtc.prefix")

    req = make_request(desc, rng)
    req.observation.images[0].data = b"\xff\xd8broken"
    _expect_error(bus, req, ErrorCode.ERROR_CODE_INVALID_ARGUMENT, "cannot decode")

    assert from_tensor(infer(bus, make_request(desc, rng)).canonical).shape == (H, 80)
    assert expert.alive()


def test_noise_scale_zero_serves_one_deterministic_chunk(system, launch_module, checkpoint):
    """`--noise-scale 0` reaches the sampler of a served expert: the same request gets the
    same chunk twice, where the default expert's fresh noise gives two different ones; a
    negative scale exits 2 with the reason."""
    from conftest import find_free_port

    bus, vlm, _ = system
    vlm_ep = next(a for i, a in enumerate(vlm.argv) if vlm.argv[i - 1] == "--listen")
    ep = f"tcp/127.0.0.1:{find_free_port()}"
    det = launch_module.python_module("expert-det", "tether_expert", "--model", "tiny-det",
                                      "--checkpoint", str(checkpoint), "--vlm-model", "tiny",
                                      "--noise-scale", "0", "--connect", vlm_ep,
                                      "--listen", ep, env={"HF_HUB_OFFLINE": "1"})
    assert det.wait_for_log("ready", 60), det.log_text()
    bus_det = open_bus(ep)
    try:
        req = make_request(ur5e_description(), np.random.default_rng(4))

        def chunk(b, model):
            for _ in range(20):
                try:
                    return from_tensor(b.query("infer", req, ActionChunk, timeout_s=30,
                                               model=model).canonical)
                except RemoteError:
                    raise
                except Exception:  # routes settling
                    time.sleep(0.2)
            raise AssertionError(det.log_text())

        np.testing.assert_array_equal(chunk(bus_det, "tiny-det"), chunk(bus_det, "tiny-det"))
        assert not np.array_equal(chunk(bus, "tiny"), chunk(bus, "tiny"))
    finally:
        close_bus(bus_det)
        det.stop(timeout_s=10)
    r = subprocess.run([PYTHON, "-m", "tether_expert", "--checkpoint", str(checkpoint),
                        "--noise-scale", "-1", "--listen", ep], cwd=REPO, capture_output=True,
                       text=True, timeout=120, env={"HF_HUB_OFFLINE": "1", "PATH": "/usr/bin:/bin"})
    assert r.returncode == 2 and "noise_scale" in r.stderr, r.stderr


SHIPPED_ONE_ROBOT = [
    ("aloha", "robot_aloha", aloha_description,
     "transfer the red cube to the green square on the left side"),
    ("ur5e", "robot_ur5e", ur5e_description, "pick up the green cube and put it in the bin"),
]


@pytest.mark.parametrize("name,platform,describe,instruction", SHIPPED_ONE_ROBOT,
                         ids=[r[0] for r in SHIPPED_ONE_ROBOT])
def test_shipped_one_robot_checkpoint_serves_the_same_chunk_twice_within_limits(
        launch_module, name, platform, describe, instruction):
    """checkpoints/aloha (what `./tether demo` serves by default) and checkpoints/ur5e (its
    `--embodiment ur5e`) are one-robot ee policies under 20 MB that sample at noise scale 0,
    the scale they were evaluated at: both services load each, and one request gets the same
    chunk twice, inside the limits."""
    from tether_expert.checkpoint import load_checkpoint

    ck = REPO / "checkpoints" / name
    size = sum(f.stat().st_size for f in ck.rglob("*") if f.is_file())
    assert size < 20e6, f"{ck} is {size / 1e6:.1f} MB"
    pol = load_checkpoint(ck, expert=True, vlm=True)
    assert pol.cfg.embodiments == (platform,) and pol.cfg.action_mode == "ee"
    assert pol.cfg.noise_scale == 0.0
    s = pol.stats[platform]
    assert np.all(s.q99 > s.q01) and not np.all(s.q01 == -1)
    vlm, expert, ep = launch_services(launch_module, ck, name, f"-{name}")
    bus = open_bus(ep)
    try:
        desc = describe()
        req = make_request(desc, np.random.default_rng(5), step=7)
        req.prompt.instruction = instruction
        first = infer(bus, req, model=name)
        again = infer(bus, req, model=name)
    finally:
        close_bus(bus)
        expert.stop(timeout_s=10)
        vlm.stop(timeout_s=10)
    wp = from_tensor(first.waypoints)
    assert wp.shape == (H, len(desc.joints)) and np.isfinite(wp).all()
    np.testing.assert_array_equal(wp, from_tensor(again.waypoints))
    lo = np.array([j.min_position for j in desc.joints])
    hi = np.array([j.max_position for j in desc.joints])
    assert (wp >= lo - 1e-9).all() and (wp <= hi + 1e-9).all()
    assert first.model_id == name and first.step == 7


def test_vlm_down_gives_unavailable_and_sigterm_is_clean(system):
    bus, vlm, expert = system
    assert vlm.stop(timeout_s=10) == 0, vlm.log_text()
    req = make_request(aloha_description(), np.random.default_rng(3))
    with pytest.raises(RemoteError) as e:
        bus.query("infer", req, ActionChunk, timeout_s=30, model="tiny")
    assert e.value.error.code == ErrorCode.ERROR_CODE_UNAVAILABLE
    assert expert.stop(timeout_s=10) == 0, expert.log_text()
