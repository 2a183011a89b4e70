"""The expert's target input (`ExpertConfig.target_input`, `tether_expert.model.target`): the
VLM's target in metres on the wire (VlmFeatures.target), re-expressed per arm in the reference
camera's axes, read by the expert, trained from the recorded target with noise, and served
through the real VLM encoder and action expert processes."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import time

import numpy as np
import pytest
import torch

from test_training import _serve_one_request, _small_cfg, recording  # noqa: F401 (fixture)


def _pose(yaw: float, t: tuple[float, float, float]) -> torch.Tensor:
    """T_base_cam of a camera looking straight down (OpenCV: z forward = base -z), its x axis
    at `yaw` in the base frame."""
    c, s = math.cos(yaw), math.sin(yaw)
    x = torch.tensor([c, s, 0.0])
    z = torch.tensor([0.0, 0.0, -1.0])
    y = torch.cross(z, x, dim=0)
    m = torch.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2] = x, y, z
    m[:3, 3] = torch.tensor(t)
    return m


def test_target_features_are_the_offset_in_the_reference_camera_axes() -> None:
    from tether_expert.model.target import FEATURE_DIM, OFFSET_UNIT_M, target_features

    yaw, obj_yaw = 0.4, 0.9
    refs = torch.stack([_pose(yaw, (0.3, -0.1, 0.5)), _pose(0.0, (0.0, 0.0, 0.4))])[None]
    target = torch.tensor([[0.5, 0.1, math.cos(4 * obj_yaw), math.sin(4 * obj_yaw)]])
    f = target_features(target, torch.tensor([True]), refs)
    assert f.shape == (1, 2, FEATURE_DIM)
    # arm 0: the base offset (0.2, 0.2) in the axes of a camera turned by `yaw`
    rot = refs[0, 0, :3, :3].numpy()
    np.testing.assert_allclose(f[0, 0, :3].numpy(), rot.T @ [0.2, 0.2, 0.0] / OFFSET_UNIT_M,
                               atol=1e-6)
    along_x = 0.2 * math.cos(yaw) + 0.2 * math.sin(yaw)                 # d . camera x
    assert float(f[0, 0, 0]) == pytest.approx(along_x / OFFSET_UNIT_M, abs=1e-6)
    assert abs(float(f[0, 0, 2])) < 1e-6                               # horizontal only
    assert np.hypot(*f[0, 0, :2].numpy()) == pytest.approx(np.hypot(0.2, 0.2) / OFFSET_UNIT_M,
                                                           rel=1e-6)
    # the object's yaw relative to the camera's, as quarter-turn features
    rel = 4 * (obj_yaw - yaw)
    np.testing.assert_allclose(f[0, 0, 3:5].numpy(), [math.cos(rel), math.sin(rel)], atol=1e-6)
    assert float(f[0, 0, 5]) == 1.0
    # arm 1, a camera at the origin with yaw 0: the base offset itself
    np.testing.assert_allclose(f[0, 1, :2].numpy(), [0.5 / OFFSET_UNIT_M, -0.1 / OFFSET_UNIT_M],
                               atol=1e-6)
    # absent: every feature is zero, the flag included
    assert not target_features(target, torch.tensor([False]), refs).any()


def _ctx(expert, target=None, present=None):
    from tether_expert.model.dit import ExpertContext

    torch.manual_seed(0)
    d = expert.cfg.d_vlm
    return ExpertContext(
        state=torch.randn(1, 1, 40), token_mask=torch.ones(1, 1, 40),
        ee_types=torch.ones(1, 1, dtype=torch.long), calibrated=torch.ones(1, dtype=torch.long),
        visual=torch.randn(1, 16, d), visual_coords=torch.rand(1, 16, 2),
        visual_camera=torch.zeros(1, 16, dtype=torch.long),
        camera_poses=_pose(0.3, (0.2, 0.0, 0.5))[None, None],
        reference_poses=_pose(0.3, (0.2, 0.0, 0.5))[None, None],
        language=torch.randn(1, 5, d), target=target, target_present=present)


def test_expert_reads_the_target_only_when_present_and_only_if_configured() -> None:
    from dataclasses import replace

    from tether_expert.model.config import expert_preset
    from tether_expert.model.dit import ActionExpert

    cfg = expert_preset("tiny")
    torch.manual_seed(1)
    plain = ActionExpert(cfg).eval()
    torch.manual_seed(1)
    reading = ActionExpert(replace(cfg, target_input=True)).eval()
    # the other weights draw the same init with and without it (it is built last)
    for k, v in plain.state_dict().items():
        assert torch.equal(v, reading.state_dict()[k]), k
    x, t = torch.randn(1, cfg.chunk_len, 1, 40), torch.tensor([0.5])
    a = torch.tensor([[0.5, 0.1, 1.0, 0.0]])
    b = torch.tensor([[0.3, -0.2, 1.0, 0.0]])
    with torch.no_grad():
        va = reading(_ctx(reading, a), x, t)
        vb = reading(_ctx(reading, b), x, t)
        none = reading(_ctx(reading), x, t)
        absent = reading(_ctx(reading, a, torch.tensor([False])), x, t)
        p_a = plain(_ctx(plain, a), x, t)
        p_b = plain(_ctx(plain, b), x, t)
    # an untrained net passes every input on weakly (0.02-std weights); identical inputs give
    # bit-identical outputs, so any difference is the target's
    assert (va - vb).abs().max() > 1e-6, "the target must reach the prediction"
    torch.testing.assert_close(none, absent)   # absent = no target at all
    torch.testing.assert_close(p_a, p_b)       # an expert without the input ignores it


def test_sampling_refuses_a_non_finite_target() -> None:
    from tether_expert.normalize import NormStats
    from tether_expert.sampling import PolicyInputs, SamplingError, build_context

    mask = np.zeros(80, bool)
    mask[:7] = True
    inp = PolicyInputs(state=np.zeros(80), mask=mask, ee_types=(1,), calibrated=True,
                       visual_tokens=np.zeros((4, 8), np.float32),
                       visual_camera_index=np.zeros(4, np.int32),
                       visual_patch_coords=np.zeros((4, 2), np.float32),
                       language_tokens=np.zeros((2, 8), np.float32),
                       camera_poses=np.eye(4)[None], reference_poses=np.eye(4)[None],
                       target=np.array([0.1, np.nan, 1.0, 0.0]))
    stats = NormStats(-np.ones(80), np.ones(80))
    with pytest.raises(SamplingError, match="target must be 4 finite"):
        build_context(inp, stats, 40)
    ctx, _, _ = build_context(PolicyInputs(**{**inp.__dict__, "target": np.array(
        [0.1, 0.2, 1.0, 0.0])}), stats, 40)
    assert ctx.target.shape == (1, 4) and ctx.target_present is None


def test_training_reads_the_recorded_target_with_noise_and_dropout(recording, tmp_path  # noqa: F811
                                                                   ) -> None:
    from tether_training.train import POST_GRASP_NOISE_M, TrainError, Trainer

    with pytest.raises(TrainError, match="target_token"):
        _small_cfg(recording, tmp_path / "x", target_input=True)
    tr = Trainer(_small_cfg(recording, tmp_path / "ti", steps=2, text_first=True,
                            target_token=True, target_input=True, target_noise=0.02))
    assert tr.expert.cfg.target_input and hasattr(tr.expert, "target_mlp")
    # the encoder now knows the units its token's (x, y) are trained in
    units = tr.vlm.cfg.target_units(tr.ds.platforms[0])
    off, scale = tr.target_norm[tr.ds.platforms[0]]["named"]
    assert units == pytest.approx((off[0], off[1], scale[0], scale[1]))
    samples = [tr.ds[i] for i in range(len(tr.ds))]
    pre = [s for s in samples if s.target is not None and s.target_valid]
    post = [s for s in samples if s.target is not None and not s.target_valid]
    assert pre, "the recording has samples before its grasp"
    exact, present = tr.target_inputs(pre, train=False)
    np.testing.assert_allclose(exact.numpy(), np.stack([s.target for s in pre]))
    assert present.all()
    reps = [tr.target_inputs(pre, train=True) for _ in range(40)]
    err = np.concatenate([(r[0].numpy() - exact.numpy())[:, :2].ravel() for r in reps])
    assert np.std(err) == pytest.approx(0.02, rel=0.25)
    drop = 1 - np.mean(np.concatenate([r[1].numpy() for r in reps]))
    assert drop == pytest.approx(tr.cfg.target_dropout, abs=0.08)
    # The recording's samples are before its grasp; after one, the same rows with the flag
    # off get the wider noise (the target may have moved with the hand).
    post = post or [dataclasses.replace(s, target_valid=False) for s in pre]
    noisy = np.concatenate([(tr.target_inputs(post, True)[0].numpy()
                             - np.stack([s.target for s in post]))[:, :2].ravel()
                            for _ in range(10)])
    assert np.std(noisy) == pytest.approx(POST_GRASP_NOISE_M, rel=0.3)
    # the expert's loss reaches the input MLP
    batch = tr.make_batch([0, 1])
    assert batch.target_in is not None and batch.target_in.shape == (2, 4)
    tr.opt.zero_grad(set_to_none=True)
    tr.loss(batch).backward()
    grads = [p.grad for p in tr.expert.target_mlp.parameters()]
    assert any(g is not None and g.abs().sum() > 0 for g in grads)


def test_target_input_is_served_through_the_real_processes(recording, tmp_path  # noqa: F811
                                                           ) -> None:
    """The VLM encoder process sends the target in metres, equal to its token's prediction
    through the checkpoint's units; the action expert process reads it: the same request
    with the units removed from the checkpoint (so no target is sent) gives another chunk,
    with the sampling noise at 0 so that each is deterministic."""
    from tether_expert.checkpoint import load_checkpoint
    from tether_schemas.tensors import from_tensor
    from tether_training.served_target import read_lines
    from tether_training.train import Trainer
    from tether_vlm.images import decode_image
    from tether_vlm.prompt import Prompt

    tr = Trainer(_small_cfg(recording, tmp_path / "ti", steps=2, text_first=True,
                            target_token=True, target_input=True))
    for _ in range(2):
        tr.step()
    ck = tr.save()
    pol = load_checkpoint(ck, expert=True, vlm=True)
    assert pol.cfg.expert.target_input and pol.cfg.vlm.target_norms == tr.vlm.cfg.target_norms
    t0 = time.time()
    served, feats, enc = _serve_one_request(ck, recording, tmp_path / "logs-a",
                                            noise_scale=0.0, encode_too=True,
                                            target_log=tmp_path / "served-a.jsonl")
    sent = from_tensor(feats.target)
    # the expert's --target-log: one line for the one chunk, with the target it sampled with
    lines = read_lines(tmp_path / "served-a.jsonl", "", t0, time.time())
    assert len(lines) == 1 and lines[0]["step"] == 0, lines
    np.testing.assert_allclose(lines[0]["target"], sent, atol=1e-4)
    views = [decode_image(m) for m in enc.images]
    local = pol.vlm.encode(views, Prompt.from_proto(enc.prompt))
    assert local.target is not None and sent.shape == (4,)
    np.testing.assert_allclose(sent, local.target, atol=1e-4)
    assert pol.vlm.encode(views, Prompt("", enc.prompt.instruction, 0, 30)).target is None, \
        "no units for a prompt without the platform"
    bare = tmp_path / "bare"
    shutil.copytree(ck, bare, ignore=shutil.ignore_patterns("logs*"))
    cfg = json.loads((bare / "config.json").read_text())
    cfg["vlm"]["target_norms"] = []
    (bare / "config.json").write_text(json.dumps(cfg))
    plain, feats_b, _ = _serve_one_request(bare, recording, tmp_path / "logs-b",
                                           noise_scale=0.0, encode_too=True,
                                           target_log=tmp_path / "served-b.jsonl")
    assert not feats_b.HasField("target")
    assert read_lines(tmp_path / "served-b.jsonl", "", t0, time.time()) == [], \
        "no target, no line"
    a, b = from_tensor(served.canonical), from_tensor(plain.canonical)
    assert np.abs(a - b).max() > 1e-5, "the expert process must read the sent target"
