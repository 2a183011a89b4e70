"""Target hold (`tether_expert.target_hold`, `VlmEncodeRequest.held_target`): per robot and
episode, the action expert serves the median of the VLM's first estimates for the rest of the
episode; the encoder serves a held target and embeds it as the target token; through the real
vlm_encoder and action_expert processes a later view does not move the served target until a
new episode starts; a held target the encoder cannot serve is refused with a message and the
process keeps serving."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import render_scene_views, start_vlm_and_expert

ALOHA = Path(__file__).resolve().parents[1] / "checkpoints" / "aloha"
INSTRUCTION = "transfer the red cube to the green square on the left side of the table"


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Four rendered ALOHA scenes (seeds 910,000+): their JPEG views and the red cube's true
    (x, y, cos 4 yaw, sin 4 yaw)."""
    from tether_training.scene_views import SceneViews

    out = tmp_path_factory.mktemp("scenes") / "aloha.npz"
    v = SceneViews.load(render_scene_views(out, 4, 910_000))
    return [(v.jpeg[r[0]], r[2]) for r in v.rows]


def test_an_episode_holds_the_median_of_its_first_estimates() -> None:
    from tether_expert.service import ServiceConfig
    from tether_expert.target_hold import TargetHold
    from tether_training.evaluate import EvalConfig

    h = TargetHold(3)
    got = []
    for i, step in enumerate((0, 10, 20)):
        got.append(h.target_for("a", step, b"p"))
        h.observe("a", np.array([0.1 * i, 0.5 - 0.01 * i, 1.0, 0.0]))
    assert got == [None, None, None]
    want = np.array([0.1, 0.49, 1.0, 0.0], np.float32)
    np.testing.assert_allclose(h.target_for("a", 30, b"p"), want)
    h.observe("a", np.array([9.0, 9.0, 0.0, 1.0]))           # ignored once held
    np.testing.assert_allclose(h.target_for("a", 40, b"p"), want)
    assert h.target_for("b", 0, b"p") is None                # robots are independent
    np.testing.assert_allclose(h.held("a"), want)
    assert h.target_for("a", 5, b"p") is None                # step went back: new episode
    assert h.held("a") is None
    for _ in range(3):
        h.observe("a", np.array([0.2, 0.4, 0.0, 1.0]))
    np.testing.assert_allclose(h.target_for("a", 10, b"p"), [0.2, 0.4, 0.0, 1.0])
    assert h.target_for("a", 20, b"q") is None                # a new prompt: new episode
    off = TargetHold(0)
    for step in (0, 10, 20, 30):
        off.observe("a", np.zeros(4))
        assert off.target_for("a", step, b"p") is None
    for bad in (lambda: TargetHold(-1), lambda: ServiceConfig("m", "v", target_hold_chunks=-1),
                lambda: EvalConfig(checkpoint=ALOHA, tasks=("transfer_cube",),
                                   target_hold_chunks=-2)):
        with pytest.raises(ValueError, match="must be >= 0"):
            bad()


def _images(jpeg):
    from tether_vlm.images import decode_image
    from tether_schemas.v1.robot_pb2 import Image, ImageEncoding

    return [decode_image(Image(encoding=ImageEncoding.IMAGE_ENCODING_JPEG, data=b, width=224,
                               height=224)) for b in jpeg]


def test_the_encoder_serves_and_embeds_a_held_target(scenes) -> None:
    import torch
    from tether_sim.embodiment import describe_scene
    from tether_sim.gateway import build_scene
    from tether_vlm.config import vlm_preset
    from tether_vlm.model import (
        HeldTargetError, build_encoder, load_encoder_weights, vlm_config_from_checkpoint,
    )
    from tether_vlm.prompt import Prompt
    from tether_vlm.yaw_reader import Camera

    enc = load_encoder_weights(ALOHA, vlm_config_from_checkpoint(ALOHA))
    desc = describe_scene(build_scene("aloha"), width=224, height=224, camera_rate_hz=30.0,
                          control_rate_hz=500.0)
    cams = [Camera.from_proto(c) for c in desc.cameras]
    prompt = Prompt(embodiment=desc.platform, instruction=INSTRUCTION)
    images = _images(scenes[0][0])
    own = enc.encode(images, prompt, cameras=cams)
    held = np.array([own.target[0] + 0.05, own.target[1] - 0.03, 0.0, 1.0], np.float32)
    out = enc.encode(images, prompt, cameras=cams, held_target=held)
    np.testing.assert_array_equal(out.target, held)
    np.testing.assert_array_equal(out.visual_tokens, own.visual_tokens)
    np.testing.assert_array_equal(out.language_tokens[:-1], own.language_tokens[:-1])
    units = np.array(enc.cfg.target_units(desc.platform), np.float32)
    norm = held.copy()
    norm[:2] = (held[:2] - units[:2]) / units[2:]
    with torch.inference_mode():
        want = enc.target.token(torch.from_numpy(norm[None])).numpy()[0]
    np.testing.assert_allclose(out.language_tokens[-1], want, rtol=1e-5, atol=1e-6)
    assert np.abs(out.language_tokens[-1] - own.language_tokens[-1]).max() > 1e-3
    # held at its own estimate, the token is the one served without a hold
    again = enc.encode(images, prompt, cameras=cams, held_target=own.target)
    np.testing.assert_allclose(again.language_tokens[-1], own.language_tokens[-1], atol=1e-5)
    for bad, why in ((held[:3], "expected 4 finite"), (np.array([np.nan, 0, 1, 0]),
                                                       "expected 4 finite")):
        with pytest.raises(HeldTargetError, match=why):
            enc.encode(images, prompt, cameras=cams, held_target=bad)
    plain = build_encoder(vlm_preset("tiny"), seed=0)          # no target token
    with pytest.raises(HeldTargetError, match="has no target token"):
        plain.encode(images, prompt, held_target=held)


def _request(desc, scene, jpeg, step: int, episode: int = 0):
    from tether_schemas.v1.policy_pb2 import InferenceRequest
    from tether_schemas.v1.robot_pb2 import Image, ImageEncoding

    req = InferenceRequest(embodiment=desc, step=step, timeout_ms=20000, episode=episode)
    req.header.robot_id = "hold0"
    req.observation.state.position.extend(np.asarray(scene.home, float).tolist())
    for c, b in zip(desc.cameras, jpeg):
        req.observation.images.append(Image(camera=c.name, width=224, height=224, data=b,
                                            encoding=ImageEncoding.IMAGE_ENCODING_JPEG))
    req.prompt.embodiment = desc.platform
    req.prompt.instruction = INSTRUCTION
    req.prompt.fps = 30
    return req


def test_the_expert_holds_the_target_through_the_real_processes(scenes, tmp_path) -> None:
    """Requests at steps 0, 10, 20 with three scenes, then 30 with a fourth: the fourth chunk
    is sampled with the median of the first three targets, not the fourth view's. The next
    episode (InferenceRequest.episode 1, as the smoother sends after a reset; the step goes on)
    gets the fourth view's own target. The encoder refuses a held target of 3 values
    (INVALID_ARGUMENT) and keeps serving."""
    from tether_bus import Bus, RemoteError, TransportConfig, open_session
    from tether_schemas import ErrorCode
    from tether_schemas.tensors import from_tensor, to_tensor
    from tether_schemas.v1.policy_pb2 import ActionChunk, VlmEncodeRequest, VlmFeatures
    from tether_sim.embodiment import describe_scene
    from tether_sim.gateway import build_scene
    from tether_training.procs import Stack

    scene = build_scene("aloha")
    desc = describe_scene(scene, width=224, height=224, camera_rate_hz=30.0,
                          control_rate_hz=500.0)
    served = tmp_path / "served.jsonl"
    with Stack(tmp_path / "logs") as stack:
        vlm_ep, pol_ep = start_vlm_and_expert(stack, ALOHA, served)
        session = open_session(TransportConfig(mode="peer", connect=(pol_ep, vlm_ep)))
        bus = Bus(session, name="test")
        try:
            def infer(k: int, step: int, episode: int) -> ActionChunk:
                req, last = _request(desc, scene, scenes[k][0], step, episode), None
                for _ in range(20):   # a fresh queryable's route may need a moment
                    try:
                        return bus.query("infer", req, ActionChunk, timeout_s=30.0,
                                         model="aloha")
                    except Exception as e:  # QueryTimeout while routes settle
                        last = e
                        time.sleep(0.3)
                raise AssertionError(f"no chunk: {last}")

            for k, step, episode in ((0, 0, 0), (1, 10, 0), (2, 20, 0), (3, 30, 0), (3, 40, 1)):
                assert np.isfinite(from_tensor(infer(k, step, episode).waypoints)).all()
            enc = VlmEncodeRequest(images=_request(desc, scene, scenes[3][0], 0)
                                   .observation.images, cameras=desc.cameras)
            enc.prompt.embodiment, enc.prompt.instruction = desc.platform, INSTRUCTION
            enc.held_target.CopyFrom(to_tensor(np.zeros(3, np.float32)))
            with pytest.raises(RemoteError, match="held_target: expected 4") as e:
                bus.query("encode", enc, VlmFeatures, timeout_s=10, model="aloha")
            assert e.value.error.code == ErrorCode.ERROR_CODE_INVALID_ARGUMENT
            enc.ClearField("held_target")
            fourth = from_tensor(bus.query("encode", enc, VlmFeatures, timeout_s=10,
                                           model="aloha").target)
        finally:
            bus.close()
            session.close()
    t = np.array([json.loads(line)["target"] for line in served.read_text().splitlines()])
    assert t.shape == (5, 4), t
    np.testing.assert_allclose(t[3], np.median(t[:3], axis=0), atol=2e-5)
    np.testing.assert_allclose(t[4], fourth, atol=1e-4)        # a new episode: its own view
    true = np.array([s[1] for s in scenes])
    # the scenes' cubes are centimetres apart and the estimates follow them
    assert np.linalg.norm(t[:3, :2] - true[:3, :2], axis=1).max() < 0.03, (t, true)
    assert np.linalg.norm(t[4, :2] - t[3, :2]) > 0.02, t
