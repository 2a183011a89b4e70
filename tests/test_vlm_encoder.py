"""VLM encoder: real tiny Qwen3.5 backbone built from a config, prompt, history, service."""

from __future__ import annotations

import io
import time

import numpy as np
import pytest
import torch

from tether_vlm.config import vlm_preset
from tether_vlm.configs import ConfigError, from_dict
from tether_vlm.images import patch_coords, to_patches
from tether_vlm.model import History, VlmEncoder, build_encoder, qwen_config
from tether_vlm.prompt import Prompt, bin_speed, prompt_text
from tether_vlm.tokenizer import Tokenizer

torch.set_num_threads(2)
CFG = vlm_preset("tiny")
S = CFG.image_size
PROMPT = Prompt("robot_aloha", "Take the toy off the table and put it on the mat.", 1100, 30,
                "arm side")


def views(rng, n=3, size=S):
    return [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(n)]


@pytest.fixture(scope="module")
def enc() -> VlmEncoder:
    return build_encoder(CFG, seed=0)


@pytest.fixture(scope="module")
def enc_ctx() -> VlmEncoder:
    return build_encoder(vlm_preset("tiny-context"), seed=0)


def test_byte_tokenizer_layout_and_roundtrip():
    tok = Tokenizer.byte_level()
    assert tok.vocab_size == 278
    assert tok.special.image_pad == 268 and tok.special.im_end == 258
    text = "instruction: Grasp the cube ✓"
    ids = tok.encode(text)
    assert ids[:3] == list(b"ins")
    assert tok._tok.decode(ids) == text


def test_prompt_fields_in_order_and_absent_fields_dropped():
    t = prompt_text(PROMPT)
    assert t.splitlines() == [
        "embodiment: robot_aloha",
        "instruction: Take the toy off the table and put it on the mat.",
        "speed: 1000", "fps: 30", "camera view direction: arm side"]
    assert prompt_text(Prompt(instruction="go")) == "instruction: go"
    assert bin_speed(1300) == 1500 and bin_speed(100) == 500 and bin_speed(0) == 0
    with_hist = prompt_text(PROMPT, history_images=2, current_images=3)
    assert "first 2 image(s)" in with_hist.splitlines()[1]


def test_patch_layout_matches_transformers_processor():
    from transformers import Qwen2VLImageProcessor

    rng = np.random.default_rng(0)
    img = views(rng, 1)[0]
    proc = Qwen2VLImageProcessor(image_mean=[0.5] * 3, image_std=[0.5] * 3, patch_size=16,
                                 merge_size=2, temporal_patch_size=2,
                                 size={"shortest_edge": S * S, "longest_edge": S * S})
    ref = proc(images=[img], return_tensors="pt")
    ours, grid = to_patches([img], S, 16, 2)
    assert grid.tolist() == ref["image_grid_thw"].tolist()
    torch.testing.assert_close(ours, ref["pixel_values"].float(), atol=1e-5, rtol=0)


def test_linear_patch_embed_equals_the_conv3d_it_replaces(enc):
    """The patch embedding runs as a matmul (model.linear_patch_embed); the Conv3d it stands
    for, with the same weights, gives the same tokens, and gradients reach the same weights."""
    embed = enc.backbone.visual.patch_embed
    pixels, _ = to_patches(views(np.random.default_rng(3), 2), S, 16, 2)
    conv = embed.proj
    want = conv(pixels.view(-1, conv.in_channels, *conv.kernel_size)).view(-1, conv.out_channels)
    got = embed(pixels)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    with torch.enable_grad():
        conv.weight.grad = None
        embed(pixels).square().sum().backward()
        assert conv.weight.grad is not None and float(conv.weight.grad.abs().sum()) > 0
        conv.weight.grad = None


def test_encode_shapes_camera_index_and_coords(enc):
    rng = np.random.default_rng(1)
    out = enc.encode(views(rng, 3), PROMPT)
    n = CFG.tokens_per_view
    assert out.visual_tokens.shape == (3 * n, CFG.hidden)
    assert out.visual_camera_index.tolist() == [0] * n + [1] * n + [2] * n
    c = out.visual_patch_coords
    assert c.shape == (3 * n, 2) and (c > 0).all() and (c < 1).all()
    np.testing.assert_allclose(c[:n], patch_coords(S, 16, 2))
    assert out.language_tokens.shape[1] == CFG.hidden and out.language_tokens.shape[0] > 50
    assert np.isfinite(out.visual_tokens).all() and np.isfinite(out.language_tokens).all()


def test_inputs_change_outputs_and_encode_is_deterministic(enc):
    rng = np.random.default_rng(2)
    imgs = views(rng, 2)
    a = enc.encode(imgs, PROMPT)
    np.testing.assert_array_equal(a.visual_tokens, enc.encode(imgs, PROMPT).visual_tokens)
    b = enc.encode(imgs, Prompt(instruction="Open the drawer."))
    assert a.language_tokens.shape != b.language_tokens.shape or \
        np.abs(a.language_tokens - b.language_tokens).max() > 1e-4
    c = enc.encode([imgs[0], views(rng, 1)[0]], PROMPT)
    assert np.abs(a.visual_tokens - c.visual_tokens).max() > 1e-4


def test_text_first_lets_visual_tokens_read_the_instruction():
    """Causal layers: with the images first (Qwen-VL's order) a visual token cannot see the
    instruction; with `text_first` it can, and the ids still hold every image pad and the
    whole prompt."""
    import dataclasses

    from tether_vlm.sequence import request_sequence

    rng = np.random.default_rng(5)
    imgs = views(rng, 2)
    other = Prompt(instruction="pick up the blue cube")
    for text_first in (False, True):
        cfg = dataclasses.replace(CFG, text_first=text_first)
        e = build_encoder(cfg, seed=0)
        a, b = e.encode(imgs, PROMPT), e.encode(imgs, other)
        moved = float(np.abs(a.visual_tokens - b.visual_tokens).max())
        assert (moved > 1e-4) == text_first, (text_first, moved)
        seq = request_sequence(cfg, e.tokenizer, 2, "hello", 3)
        sp = e.tokenizer.special
        assert sum(seq.types) == 2 * cfg.tokens_per_view
        assert seq.ids[seq.history_start:seq.history_start + 3] == [sp.pad] * 3
        first_image = seq.types.index(1)
        assert (seq.history_start < first_image) == text_first


def test_target_token_is_one_more_language_token_and_needs_text_first():
    """The target token comes last, after the same text tokens as without it, and follows the
    named object: another instruction over the same views moves it. Images first, refused."""
    import dataclasses

    rng = np.random.default_rng(6)
    imgs = views(rng, 2)
    tf = dataclasses.replace(CFG, text_first=True)
    plain = build_encoder(tf, seed=0).encode(imgs, PROMPT)
    e = build_encoder(dataclasses.replace(tf, target_token=True), seed=0)
    a = e.encode(imgs, PROMPT)
    b = e.encode(imgs, Prompt(instruction="pick up the blue cube"))
    assert a.language_tokens.shape[0] == plain.language_tokens.shape[0] + 1
    assert np.allclose(a.language_tokens[:-1], plain.language_tokens, atol=1e-5)
    assert np.abs(a.language_tokens[-1] - b.language_tokens[-1]).max() > 1e-5
    with pytest.raises(ConfigError, match="needs text_first"):
        dataclasses.replace(CFG, target_token=True)


def test_any_image_size_is_resized(enc):
    rng = np.random.default_rng(3)
    out = enc.encode([rng.integers(0, 256, (120, 200, 3), dtype=np.uint8)], PROMPT)
    assert out.visual_tokens.shape == (CFG.tokens_per_view, CFG.hidden)


def test_context_free_variant_ignores_history(enc):
    rng = np.random.default_rng(4)
    imgs = views(rng, 2)
    h = [History((views(rng, 1)[0],), np.ones(80, np.float32), np.ones((16, 80), np.float32))]
    a, b = enc.encode(imgs, PROMPT), enc.encode(imgs, PROMPT, h)
    np.testing.assert_array_equal(a.language_tokens, b.language_tokens)


def test_history_tokens_unified_mode(enc_ctx):
    cfg = enc_ctx.cfg
    rng = np.random.default_rng(5)
    imgs = views(rng, 2)
    start = enc_ctx.encode(imgs, PROMPT)  # episode start: zero placeholders
    blank = History((np.zeros((S, S, 3), np.uint8),), np.zeros(80, np.float32),
                    np.zeros((cfg.context_steps, 80), np.float32))
    explicit = enc_ctx.encode(imgs, PROMPT, [blank] * cfg.context_chunks)
    np.testing.assert_allclose(start.language_tokens, explicit.language_tokens, atol=1e-5)
    # Only the current views' tokens are visual tokens.
    assert start.visual_tokens.shape[0] == 2 * cfg.tokens_per_view
    h = [History((views(rng, 1)[0],), rng.normal(size=80).astype(np.float32),
                 rng.normal(size=(10, 80)).astype(np.float32)) for _ in range(3)]
    real = enc_ctx.encode(imgs, PROMPT, h)
    assert real.language_tokens.shape == start.language_tokens.shape  # layout is fixed
    assert np.abs(real.language_tokens - start.language_tokens).max() > 1e-4
    assert np.abs(real.visual_tokens - start.visual_tokens).max() > 1e-6
    # History tokens: (1 + K') per chunk more language tokens than the context-free layout.
    free = build_encoder(CFG, seed=0).encode(imgs, PROMPT)
    extra = cfg.context_chunks * (1 + cfg.context_action_tokens)
    assert real.language_tokens.shape[0] > free.language_tokens.shape[0] + extra


def test_full_preset_on_meta():
    full = vlm_preset("full")
    with torch.device("meta"):
        enc = VlmEncoder(full)
    n = sum(p.numel() for p in enc.parameters())
    assert full.hidden == 2560 and enc.backbone.config.text_config.hidden_size == 2560
    assert enc.backbone.config.vision_config.out_hidden_size == 2560
    assert 4.0e9 < n < 5.0e9, n   # Qwen3.5-4B sized backbone (embeddings included)
    types = enc.backbone.config.text_config.layer_types
    assert types.count("full_attention") == 8 and types.count("linear_attention") == 24


def test_config_rejects_unknown_keys_and_bad_presets():
    with pytest.raises(ConfigError, match="did you mean 'image_size'"):
        from_dict(type(CFG), {**CFG.__dict__, "image_sise": 3})
    with pytest.raises(ConfigError, match="did you mean 'tiny'"):
        vlm_preset("tinny")
    with pytest.raises(ConfigError):
        type(CFG)(**{**CFG.__dict__, "image_size": 150})


def test_hf_backbone_weights_load(tmp_path, enc):
    """A local HF Qwen3_5ForConditionalGeneration dir loads into the backbone (offline)."""
    from transformers import Qwen3_5ForConditionalGeneration

    torch.manual_seed(123)
    hf = Qwen3_5ForConditionalGeneration(qwen_config(CFG, enc.tokenizer))
    hf.save_pretrained(str(tmp_path))
    enc.tokenizer.save(tmp_path)
    mine = build_encoder(CFG, seed=0)
    mine.load_hf_backbone(tmp_path)
    ref = hf.model.state_dict()
    for k, v in mine.backbone.state_dict().items():
        torch.testing.assert_close(v, ref[k], rtol=0, atol=0)
    # Sizes come from the HF config.json; the whole encoder can be built from the dir alone.
    from tether_vlm.model import config_from_hf
    from tether_vlm.service import load_encoder

    assert config_from_hf(tmp_path, vlm_preset("full")).hidden == CFG.hidden
    enc2 = load_encoder("tiny", None, tmp_path, 0, "cpu")
    rng = np.random.default_rng(8)
    imgs = views(rng, 2)
    np.testing.assert_allclose(enc2.encode(imgs, PROMPT).visual_tokens,
                               mine.encode(imgs, PROMPT).visual_tokens, atol=1e-5)


def test_encode_time_tiny(enc):
    """Sanity bound only: the 2 CPU cores are shared, so the real figure (~15 ms for 3 views
    when idle) is measured in docs/model.md, not asserted here."""
    rng = np.random.default_rng(6)
    imgs = views(rng, 3)
    enc.encode(imgs, PROMPT)
    ts = []
    for _ in range(5):
        t0 = time.perf_counter()
        enc.encode(imgs, PROMPT)
        ts.append(time.perf_counter() - t0)
    assert min(ts) < 1.5, ts


# -- the service over loopback Zenoh -----------------------------------------------------

def _jpeg(a: np.ndarray, camera: str):
    from PIL import Image as PILImage
    from tether_schemas.v1.robot_pb2 import Image, ImageEncoding

    buf = io.BytesIO()
    PILImage.fromarray(a).save(buf, format="JPEG", quality=90)
    return Image(camera=camera, encoding=ImageEncoding.IMAGE_ENCODING_JPEG, width=a.shape[1],
                 height=a.shape[0], data=buf.getvalue())


def test_service_encode_errors_and_sigterm(launch, free_port):
    from conftest import close_bus, open_bus
    from tether_bus import RemoteError
    from tether_schemas import ErrorCode
    from tether_schemas.tensors import from_tensor
    from tether_schemas.v1.policy_pb2 import VlmEncodeRequest, VlmFeatures

    ep = f"tcp/127.0.0.1:{free_port}"
    proc = launch.python_module("vlm", "tether_vlm", "--model", "tiny", "--listen", ep,
                                env={"HF_HUB_OFFLINE": "1"})
    assert proc.wait_for_log("ready", 60), proc.log_text()
    bus = open_bus(ep)
    try:
        alive = bus.session.liveliness().get("tether/alive/vlm_encoder/*", timeout=5)
        assert any(r.ok is not None for r in alive)
        rng = np.random.default_rng(7)
        req = VlmEncodeRequest(images=[_jpeg(v, f"cam{i}") for i, v in enumerate(views(rng, 3))])
        req.prompt.instruction = "Pick up the cube."
        req.prompt.embodiment = "robot_aloha"
        req.header.trace_id = "ab" * 16
        feats = None
        for _ in range(20):  # the queryable may need a moment to be routed
            try:
                feats = bus.query("encode", req, VlmFeatures, timeout_s=10, model="tiny")
                break
            except Exception:  # QueryTimeout while routes settle
                time.sleep(0.2)
        assert feats is not None, proc.log_text()
        vis = from_tensor(feats.visual_tokens)
        assert vis.shape == (3 * CFG.tokens_per_view, CFG.hidden)
        assert from_tensor(feats.visual_camera_index).max() == 2
        assert from_tensor(feats.language_tokens).shape[1] == CFG.hidden
        assert feats.model_id == "tiny" and feats.encode_ms > 0
        assert feats.header.trace_id == "ab" * 16
        with pytest.raises(RemoteError) as e:
            bus.query("encode", VlmEncodeRequest(), VlmFeatures, timeout_s=10, model="tiny")
        assert e.value.error.code == ErrorCode.ERROR_CODE_MISSING_CAMERA
        bad = VlmEncodeRequest(images=[req.images[0]])
        bad.images[0].data = b"not a jpeg"
        with pytest.raises(RemoteError, match="cannot decode"):
            bus.query("encode", bad, VlmFeatures, timeout_s=10, model="tiny")
        # ... and it keeps serving.
        assert bus.query("encode", req, VlmFeatures, timeout_s=10, model="tiny").visual_tokens
    finally:
        close_bus(bus)
    assert proc.stop(timeout_s=10) == 0, proc.log_text()
