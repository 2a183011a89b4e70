"""The yaw reader (`tether_vlm.yaw_reader`, `tether train-yaw-reader`): trained on real
rendered ALOHA scene views, it reads the cube's yaw from the pixels where a guess scores
22.5 deg; the saved checkpoint serves that yaw through the real vlm_encoder process, in the
target and the target token; requests without the camera's calibration are refused with a
message and the process keeps serving. A refining reader (`--refine-position`) learns where the
cube is in the crop better than the crop's jittered placement, and the encoder serves that
(x, y)."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import render_scene_views, start_vlm_and_expert

ALOHA = Path(__file__).resolve().parents[1] / "checkpoints" / "aloha"


@pytest.fixture(scope="module")
def views(tmp_path_factory) -> Path:
    return render_scene_views(tmp_path_factory.mktemp("views") / "aloha.npz", 400, 100_000,
                              "--hand-near", "0.3", "--hand-near-yaw", "0.785")


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Six more rendered scenes (seeds 900,000+): their JPEG views (as the gateway sends
    them) and the red cube's true (x, y, cos 4 yaw, sin 4 yaw)."""
    from tether_training.scene_views import SceneViews

    v = SceneViews.load(render_scene_views(tmp_path_factory.mktemp("scenes") / "aloha.npz", 6,
                                           900_000))
    return [(v.jpeg[r[0]], r[2]) for r in v.rows]


@pytest.fixture(scope="module")
def plain(tmp_path_factory) -> Path:
    """The shipped ALOHA checkpoint without a yaw reader (its own, if it has one, removed)."""
    from safetensors.torch import load_file, save_file

    out = tmp_path_factory.mktemp("plain") / "aloha"
    shutil.copytree(ALOHA, out)
    cfg = json.loads((out / "config.json").read_text())
    cfg["vlm"].pop("yaw_reader", None)
    (out / "config.json").write_text(json.dumps(cfg, indent=1))
    w = load_file(str(out / "vlm.safetensors"))
    save_file({k: v for k, v in w.items() if not k.startswith("yaw_reader.")},
              str(out / "vlm.safetensors"))
    return out


@pytest.fixture(scope="module")
def reader(views, plain, tmp_path_factory):
    """A reader trained briefly on the views: (trainer, checkpoint directory)."""
    from tether_training.yaw_reader import YawReaderTrainConfig, train_yaw_reader

    out = tmp_path_factory.mktemp("ckpt") / "reader"
    tr = train_yaw_reader(YawReaderTrainConfig(
        init=str(plain), scene_views=(str(views),), out=str(out), steps=400, batch=64,
        crop=24, channels=16, eval_every=400, seed=0, progress=False))
    return tr, out


@pytest.fixture(scope="module")
def refining(views, plain, tmp_path_factory):
    """A reader that also reads the position, trained briefly: (trainer, checkpoint)."""
    from tether_training.yaw_reader import YawReaderTrainConfig, train_yaw_reader

    out = tmp_path_factory.mktemp("ckpt") / "refining"
    tr = train_yaw_reader(YawReaderTrainConfig(
        init=str(plain), scene_views=(str(views),), out=str(out), steps=400, batch=64,
        crop=24, channels=16, jitter_px=3.0, eval_every=400, seed=0, refine_position=True,
        progress=False))
    return tr, out


def test_the_reader_learns_the_yaw_that_a_guess_misses(reader) -> None:
    tr, out = reader
    first, last = tr.log[0], tr.log[-1]
    assert first["val_centred_deg"] > 15.0, first      # untrained: about a guess's 22.5
    assert last["val_centred_deg"] < 8.0, last
    assert last["val_jittered_deg"] < 10.0, last
    assert np.mean(tr.losses[-50:]) < 0.5 * np.mean(tr.losses[:50])
    summary = json.loads((out / "yaw_reader.json").read_text())
    assert summary["scores"][-1] == last and (out / "yaw_reader.png").stat().st_size > 0


def test_the_checkpoint_is_the_init_plus_the_reader(reader, plain) -> None:
    from safetensors.torch import load_file

    _, out = reader
    init_cfg = json.loads((plain / "config.json").read_text())
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["vlm"].pop("yaw_reader") == {"camera": "top", "crop": 24,
                                            "rest_height": pytest.approx(0.02, abs=1e-3),
                                            "channels": 16, "refine_position": False}
    assert cfg == init_cfg
    assert (out / "expert.safetensors").read_bytes() == (plain / "expert.safetensors").read_bytes()
    old, new = load_file(str(plain / "vlm.safetensors")), load_file(str(out / "vlm.safetensors"))
    added = sorted(set(new) - set(old))
    assert added and all(k.startswith("yaw_reader.") for k in added)
    assert all(np.array_equal(old[k].numpy(), new[k].numpy()) for k in old)


def _describe(name: str):
    from tether_sim.embodiment import describe_scene
    from tether_sim.gateway import build_scene

    return describe_scene(build_scene(name), width=224, height=224, camera_rate_hz=30.0,
                          control_rate_hz=500.0)


def _serving(out: Path, plain: Path):
    """(ALOHA's cameras, the encoder of `out`, the reader-less one of `plain`, the prompt)."""
    from tether_vlm.model import load_encoder_weights, vlm_config_from_checkpoint
    from tether_vlm.prompt import Prompt
    from tether_vlm.yaw_reader import Camera

    cams = [Camera.from_proto(c) for c in _describe("aloha").cameras]
    enc = load_encoder_weights(out, vlm_config_from_checkpoint(out))
    without = load_encoder_weights(plain, vlm_config_from_checkpoint(plain))
    prompt = Prompt(instruction="transfer the red cube to the green square on the left side "
                                "of the table", embodiment="robot_aloha")
    return cams, enc, without, prompt


def _decoded(jpeg: list[bytes]) -> list[np.ndarray]:
    from tether_schemas.v1.robot_pb2 import Image, ImageEncoding
    from tether_vlm.images import decode_image

    return [decode_image(Image(encoding=ImageEncoding.IMAGE_ENCODING_JPEG, data=b))
            for b in jpeg]


def test_the_encoder_serves_the_readers_yaw_in_target_and_token(reader, plain, scenes) -> None:
    import torch
    from tether_training.served_target import yaw_error_deg
    from tether_vlm.yaw_reader import YawReaderError, crop_at, unit_features

    _, out = reader
    cams, with_reader, without, prompt = _serving(out, plain)
    errs_reader, errs_head = [], []
    for jpeg, truth in scenes[:4]:
        images = _decoded(jpeg)
        a = with_reader.encode(images, prompt, cameras=cams)
        b = without.encode(images, prompt)
        # the position is the head's in both; the yaw is the reader's, unit-norm
        np.testing.assert_allclose(a.target[:2], b.target[:2], atol=1e-5)
        assert abs(np.linalg.norm(a.target[2:]) - 1.0) < 1e-5
        uv = cams[0].pixel(np.array([a.target[0], a.target[1], 0.02]))
        with torch.no_grad():
            raw = with_reader.yaw_reader(torch.from_numpy(crop_at(images[0], uv, 24)[None]))
        np.testing.assert_allclose(a.target[2:], unit_features(raw.numpy())[0], atol=1e-3)
        # the token is the embedding of the served target, not of the head's
        assert not np.allclose(a.language_tokens[-1], b.language_tokens[-1], atol=1e-4)
        np.testing.assert_allclose(a.language_tokens[:-1], b.language_tokens[:-1], atol=1e-4)
        errs_reader.append(float(yaw_error_deg(a.target[None, 2:], truth[None, 2:])[0]))
        errs_head.append(float(yaw_error_deg(b.target[None, 2:], truth[None, 2:])[0]))
    assert np.median(errs_reader) < 10.0, (errs_reader, errs_head)
    with pytest.raises(YawReaderError, match="calibration"):
        with_reader.encode(images, prompt)
    with pytest.raises(YawReaderError, match="'top'"):
        with_reader.encode(images, prompt, cameras=cams[1:])


def test_the_service_refuses_a_request_without_the_camera_and_keeps_serving(
        reader, scenes, launch, free_port) -> None:
    from conftest import close_bus, open_bus
    from tether_bus import RemoteError
    from tether_schemas import ErrorCode
    from tether_schemas.tensors import from_tensor
    from tether_schemas.v1.policy_pb2 import VlmEncodeRequest, VlmFeatures
    from tether_schemas.v1.robot_pb2 import Image, ImageEncoding

    _, out = reader
    desc = _describe("aloha")
    jpeg, _ = scenes[4]
    ep = f"tcp/127.0.0.1:{free_port}"
    proc = launch.python_module("vlm", "tether_vlm", "--model", "aloha", "--checkpoint",
                                str(out), "--listen", ep, env={"HF_HUB_OFFLINE": "1"})
    assert proc.wait_for_log("ready", 90), proc.log_text()
    bus = open_bus(ep)
    try:
        req = VlmEncodeRequest(images=[
            Image(camera=c.name, encoding=ImageEncoding.IMAGE_ENCODING_JPEG, data=b,
                  width=224, height=224) for c, b in zip(desc.cameras, jpeg)],
            cameras=desc.cameras)
        req.prompt.instruction = "transfer the red cube to the green square on the left side"
        req.prompt.embodiment = "robot_aloha"
        feats = None
        for _ in range(20):  # the queryable may need a moment to be routed
            try:
                feats = bus.query("encode", req, VlmFeatures, timeout_s=10, model="aloha")
                break
            except Exception:  # QueryTimeout while routes settle
                time.sleep(0.2)
        assert feats is not None, proc.log_text()
        target = from_tensor(feats.target)
        assert abs(np.linalg.norm(target[2:]) - 1.0) < 1e-4
        bare = VlmEncodeRequest(images=req.images, prompt=req.prompt)
        with pytest.raises(RemoteError, match="calibration") as e:
            bus.query("encode", bare, VlmFeatures, timeout_s=10, model="aloha")
        assert e.value.error.code == ErrorCode.ERROR_CODE_INVALID_ARGUMENT
        short = VlmEncodeRequest(images=req.images, prompt=req.prompt,
                                 cameras=desc.cameras[:1])
        with pytest.raises(RemoteError, match="1 cameras for 3 images"):
            bus.query("encode", short, VlmFeatures, timeout_s=10, model="aloha")
        swapped = VlmEncodeRequest(images=req.images, prompt=req.prompt,
                                   cameras=[desc.cameras[1], desc.cameras[0], desc.cameras[2]])
        with pytest.raises(RemoteError, match="images\\[0\\] is camera 'top'"):
            bus.query("encode", swapped, VlmFeatures, timeout_s=10, model="aloha")
        again = from_tensor(bus.query("encode", req, VlmFeatures, timeout_s=10,
                                      model="aloha").target)
        np.testing.assert_allclose(again, target, atol=1e-5)
    finally:
        close_bus(bus)
    assert proc.stop(timeout_s=10) == 0, proc.log_text()


def test_bad_configs_and_inputs_are_refused(tmp_path, views) -> None:
    from tether_training.yaw_reader import YawReaderTrainConfig, YawReaderTrainError
    from tether_vlm.configs import ConfigError, from_dict
    from tether_vlm.config import VlmConfig
    from tether_vlm.yaw_reader import Camera, YawReaderConfig, YawReaderError, pose_matrix

    with pytest.raises(YawReaderTrainError, match="is the init"):
        YawReaderTrainConfig(init=str(ALOHA), scene_views=(str(views),), out=str(ALOHA))
    with pytest.raises(YawReaderTrainError, match="at least one"):
        YawReaderTrainConfig(init=str(ALOHA), scene_views=(), out=str(tmp_path / "x"))
    with pytest.raises(ConfigError, match="multiple of 4"):
        YawReaderConfig(crop=30)
    with pytest.raises(YawReaderTrainError, match="multiple of 4"):
        YawReaderTrainConfig(init=str(ALOHA), scene_views=(str(views),), out=str(tmp_path / "x"),
                             crop=30)
    data = json.loads((ALOHA / "config.json").read_text())["vlm"]
    with pytest.raises(ConfigError, match="did you mean 'crop'"):
        from_dict(VlmConfig, {**data, "yaw_reader": {"camera": "top", "crops": 24}})
    cfg = from_dict(VlmConfig, {**data, "yaw_reader": {"camera": "top", "crop": 24}})
    assert cfg.yaw_reader == YawReaderConfig(camera="top", crop=24)
    no_norms = {k: v for k, v in data.items() if k != "target_norms"}
    with pytest.raises(ConfigError, match="needs target_norms"):
        from_dict(VlmConfig, {**no_norms, "yaw_reader": {}})
    wrist = Camera(name="wrist", width=224, height=224, fx=200, fy=200, cx=112, cy=112,
                   t_base_cam=None)
    with pytest.raises(YawReaderError, match="not fixed"):
        wrist.pixel(np.zeros(3))
    up = Camera(name="up", width=224, height=224, fx=200, fy=200, cx=112, cy=112,
                t_base_cam=pose_matrix((1, 0, 0, 0), (0, 0, 1.0)))   # looks along +z
    with pytest.raises(YawReaderError, match="behind"):
        up.pixel(np.zeros(3))
    with pytest.raises(YawReaderError, match="not finite"):
        up.pixel(np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(YawReaderError, match="not a pose"):
        pose_matrix((0, 0, 0, 0), (0, 0, 0))


def test_the_expert_sends_the_cameras_and_samples_with_the_readers_yaw(reader, scenes,
                                                                     tmp_path) -> None:
    """Through the real action expert and VLM encoder processes: the expert's request carries
    the description's cameras (without them the encoder would refuse), and the chunk is
    sampled with the reader's unit-norm yaw (the expert's --target-log)."""
    from tether_bus import Bus, TransportConfig, open_session
    from tether_schemas.tensors import from_tensor
    from tether_schemas.v1.policy_pb2 import ActionChunk, InferenceRequest
    from tether_schemas.v1.robot_pb2 import Image, ImageEncoding
    from tether_sim.embodiment import describe_scene
    from tether_sim.gateway import build_scene
    from tether_training.procs import Stack

    _, out = reader
    scene = build_scene("aloha")
    desc = describe_scene(scene, width=224, height=224, camera_rate_hz=30.0,
                          control_rate_hz=500.0)
    jpeg, _ = scenes[5]
    req = InferenceRequest(embodiment=desc, step=0, timeout_ms=20000)
    req.observation.state.position.extend(np.asarray(scene.home, float).tolist())
    for c, b in zip(desc.cameras, jpeg):
        req.observation.images.append(Image(camera=c.name, width=224, height=224, data=b,
                                            encoding=ImageEncoding.IMAGE_ENCODING_JPEG))
    req.prompt.embodiment = desc.platform
    req.prompt.instruction = "transfer the red cube to the green square on the left side"
    req.prompt.fps = 30
    served = tmp_path / "served.jsonl"
    with Stack(tmp_path / "logs") as stack:
        vlm_ep, pol_ep = start_vlm_and_expert(stack, out, served)
        session = open_session(TransportConfig(mode="peer", connect=(pol_ep, vlm_ep)))
        bus = Bus(session, name="test")
        try:
            reply, last = None, None
            for _ in range(20):   # a fresh queryable's route may need a moment
                try:
                    reply = bus.query("infer", req, ActionChunk, timeout_s=30.0, model="aloha")
                    break
                except Exception as e:  # QueryTimeout while routes settle
                    last = e
                    time.sleep(0.3)
            assert reply is not None, last
        finally:
            bus.close()
            session.close()
    assert np.isfinite(from_tensor(reply.waypoints)).all()
    target = json.loads(served.read_text().splitlines()[-1])["target"]
    assert abs(np.hypot(target[2], target[3]) - 1.0) < 1e-3, target


def test_a_refining_reader_finds_the_cube_in_its_crop(refining) -> None:
    tr, out = refining
    first, last = tr.log[0], tr.log[-1]
    # the jittered crops' centres are the head's error the reader corrects (sd 3 px)
    assert first["val_placed_cm"] == last["val_placed_cm"] > 1.0, last
    assert last["val_read_cm"] < 0.6 * last["val_placed_cm"], last
    assert last["val_read_cm"] < 0.8 * first["val_read_cm"], (first, last)
    assert last["val_jittered_deg"] < 12.0, last
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["vlm"]["yaw_reader"]["refine_position"] is True


def test_the_encoder_serves_a_refining_readers_position(refining, plain, scenes) -> None:
    import torch
    from tether_vlm.yaw_reader import crop_at, refined_xy, unit_features

    _, out = refining
    cams, enc, without, prompt = _serving(out, plain)
    rest = enc.cfg.yaw_reader.rest_height
    moved = []
    for jpeg, _ in scenes[:4]:
        images = _decoded(jpeg)
        a, b = enc.encode(images, prompt, cameras=cams), without.encode(images, prompt)
        # the crop is placed at the head's (x, y), then again where the reader saw the cube;
        # the served (x, y) and yaw are the second read's
        xy = b.target[:2]
        for _ in range(2):
            uv = cams[0].pixel(np.array([xy[0], xy[1], rest]))
            with torch.no_grad():
                raw = enc.yaw_reader(torch.from_numpy(crop_at(images[0], uv, 24)[None]))
            xy = refined_xy(cams[0], uv, raw.numpy()[0, 2:], 24, rest)
        np.testing.assert_allclose(a.target[:2], xy, atol=1e-4)
        np.testing.assert_allclose(a.target[2:], unit_features(raw.numpy()[0, :2]), atol=1e-3)
        moved.append(float(np.linalg.norm(a.target[:2] - b.target[:2])))
        # at most half a crop from where it was placed (1.77 px/cm in ALOHA's top view)
        assert moved[-1] < 12 / 1.77 / 100 + 0.01, moved
    assert max(moved) > 1e-3, moved


def test_ground_point_is_the_inverse_of_pixel_on_the_plane() -> None:
    from tether_vlm.yaw_reader import Camera, YawReaderError, pose_matrix, refined_xy

    for name in ("aloha", "ur5e"):
        desc = _describe(name)
        cam = Camera.from_proto(desc.cameras[0])
        for p in ([0.0, 0.2, 0.02], [0.5, -0.1, 0.025], [0.45, 0.15, 0.0]):
            uv = cam.pixel(np.array(p))
            np.testing.assert_allclose(cam.ground_point(uv, p[2]), p[:2], atol=1e-9)
        uv = cam.pixel(np.array([0.0, 0.2, 0.02]))
        # a raw offset far outside the crop is clipped to its edge
        far = refined_xy(cam, uv, np.array([100.0, 0.0]), 24, 0.02)
        edge = refined_xy(cam, uv, np.array([12 / 4.0, 0.0]), 24, 0.02)
        np.testing.assert_allclose(far, edge, atol=1e-9)
    up = Camera(name="up", width=224, height=224, fx=200, fy=200, cx=112, cy=112,
                t_base_cam=pose_matrix((1, 0, 0, 0), (0, 0, 1.0)))   # looks along +z
    with pytest.raises(YawReaderError, match="does not see the plane"):
        up.ground_point(np.array([0.5, 0.5]), 0.0)
