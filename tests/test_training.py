"""Training pipeline on a short real recording (MuJoCo UR5e gateway + Rust smoother + scripted
sinusoid source + MCAP recorder as loopback processes, via `tether_training.demos`): dataset
shapes and masks, a few training steps lower the loss on a fixed batch, the checkpoint loads
and is served by the real policy processes, training is reproducible from the seed. The paraphrase tests are in test_paraphrase.py, the
evaluation's statistics and episode measures in test_eval_measures.py.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import sinusoid_recording
from test_paraphrase import INSTRUCTIONS, _words


# -- on a real recording --------------------------------------------------------------------
@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    return sinusoid_recording(tmp_path_factory.mktemp("demos"))


@pytest.fixture(scope="module")
def dataset(recording):
    from tether_training.dataset import DatasetConfig, EpisodeDataset

    return EpisodeDataset(str(recording), DatasetConfig(chunk_len=32, image_size=160, stride=4))


def test_dataset_shapes_and_masks(dataset) -> None:
    from tether_expert.model.packing import GRIPPER_DIMS

    assert len(dataset.episodes) == 1 and len(dataset) > 15, (len(dataset.episodes), len(dataset))
    first, last = dataset[0], dataset[len(dataset) - 1]
    for s in (first, last):
        assert s.images.shape == (2, 160, 160, 3) and s.images.dtype == np.uint8
        assert s.cameras == ("front", "wrist")
        assert s.state.shape == (80,) and s.actions.shape == (32, 80)
        # UR5e: 6 joints + gripper in joint mode; the state also has ee position + 6D rotation.
        assert np.flatnonzero(s.action_mask).tolist() == [0, 1, 2, 3, 4, 5, GRIPPER_DIMS[0]]
        assert s.state_mask.sum() == 16
        assert np.all(s.actions[:, ~s.action_mask] == 0) and np.all(s.state[~s.state_mask] == 0)
        assert s.camera_poses.shape == (2, 4, 4) and s.reference_poses.shape == (1, 4, 4)
        assert s.ee_types == (1,) and s.blocks == (0,) and s.calibrated
        v = s.step_valid
        assert v[0] and not np.any(v[np.argmin(v):]) if not v.all() else True  # monotone
        p = s.prompt
        assert (p.embodiment, p.fps, p.camera_view_direction) == ("robot_ur5e", 30, "opposite side")
        assert p.instruction == "pick up the red cube and place it in the grey bin"
        # The episode spans the recorder's start to the file's end: 5 s of motion plus the
        # smoother's start-up (slow on a loaded host), at 30 Hz.
        assert 100 < p.speed < 3000, p.speed
        # The first commanded action is near the observed joints (the arm tracks its setpoints).
        # The arm lags its setpoints by the smoother's latency, which grows on a loaded host
        # (0.185 rad measured once under load, so 0.15 was flaky there).
        err = np.abs(s.actions[0, :6] - s.state[:6]).max()
        assert err < 0.3, f"first action {err:.3f} rad from the observed joints"
    assert first.step_valid.all()
    assert not last.step_valid.all() and last.step_valid[:4].all(), last.step_valid
    steps = [dataset[i].step for i in range(3)]
    assert steps == [0, 4, 8]


def _small_cfg(recording, out, **kw):
    from tether_training.train import TrainConfig

    base = dict(episodes=(str(recording),), out=str(out), steps=6, seed=5, batch=2, k_repeat=4,
                lr=2e-3, warmup_steps=1, stride=4, progress=False)
    return TrainConfig(**{**base, **kw})


def test_training_reproducible_from_seed(recording, tmp_path) -> None:
    from tether_training.train import Trainer

    runs = []
    for i in range(2):
        tr = Trainer(_small_cfg(recording, tmp_path / f"r{i}", steps=3, batch=1, k_repeat=2))
        runs.append([tr.step() for _ in range(3)])
    assert runs[0] == runs[1], runs
    other = Trainer(_small_cfg(recording, tmp_path / "r2", steps=3, batch=1, k_repeat=2, seed=6))
    assert other.step() != runs[0][0]


def test_training_stops_at_the_time_limit_and_saves(recording, tmp_path, caplog) -> None:
    import logging

    from tether_training.train import TrainError, train

    with pytest.raises(TrainError, match="max_minutes"):
        _small_cfg(recording, tmp_path / "bad", max_minutes=-1)
    tr = train(_small_cfg(recording, tmp_path / "tl", steps=500, max_minutes=1e-6))
    assert len(tr.losses) <= 1 and tr.summary()["steps_done"] == len(tr.losses)
    assert (tmp_path / "tl" / "config.json").exists()
    assert (tmp_path / "tl" / "loss.png").exists()
    # without the bar, the log says how far it is (a line a minute, and the last step)
    with caplog.at_level(logging.INFO, logger="tether.training"):
        train(_small_cfg(recording, tmp_path / "pl", steps=2))
    assert any(r.getMessage().startswith("step 2/2: loss ") and "min left" in r.getMessage()
               for r in caplog.records), [r.getMessage() for r in caplog.records]


def test_anneal_by_clock_ends_the_decay_when_the_clock_stops(recording, tmp_path) -> None:
    """`--anneal-by-clock`: a run that --max-minutes stops long before its steps end still ends
    near min_lr_ratio; the same stop without it leaves the rate at its peak."""
    from tether_training.train import TrainError, train

    with pytest.raises(TrainError, match="anneal_by_clock needs max_minutes"):
        _small_cfg(recording, tmp_path / "bad", anneal_by_clock=True)
    end = {}
    for clock in (False, True):
        cfg = _small_cfg(recording, tmp_path / f"c{clock}", steps=100_000, max_minutes=0.06,
                         anneal_by_clock=clock)
        tr = train(cfg)
        assert 3 <= len(tr.losses) < cfg.steps
        end[clock] = tr.sched.get_last_lr()[0] / cfg.lr
    assert end[False] > 0.99 and end[True] < cfg.min_lr_ratio + 0.05, end


def test_training_lowers_loss_and_checkpoint_serves(recording, tmp_path) -> None:
    from tether_expert.checkpoint import load_checkpoint
    from tether_training.train import Trainer

    # The flow-matching loss alone: the auxiliary heads start from random weights (their
    # loss is far above the mean-predictor's for the first steps) and have their own test.
    cfg = _small_cfg(recording, tmp_path / "ck", aux_weight=0.0)
    tr = Trainer(cfg)
    fixed = tr.make_batch([0, len(tr.ds) // 2], train=False)
    before = tr.fixed_loss(fixed)
    for _ in range(cfg.steps):
        tr.step()
    after = tr.fixed_loss(fixed)
    print(f"fixed-batch loss {before:.4f} -> {after:.4f}; step {np.median(tr.step_s):.2f} s")
    assert after < 0.9 * before, (before, after, tr.losses)
    out = tr.save()
    assert (out / "loss.png").stat().st_size > 1000
    pol = load_checkpoint(out, expert=True, vlm=True)
    assert pol.cfg.embodiments == ("robot_ur5e",)
    s = pol.stats["robot_ur5e"]
    assert np.all(s.q99 > s.q01) and not np.all(s.q01 == -1)
    for k, v in tr.expert.state_dict().items():
        assert np.array_equal(v.numpy(), pol.expert.state_dict()[k].numpy()), k
    _serve_one_request(out, recording)


def test_shipped_checkpoint_loads_and_serves(recording, tmp_path) -> None:
    """checkpoints/tiny (what `./tether demo --embodiment ur5e` uses) is a trained UR5e policy
    that both services load and answer with."""
    from tether_expert.checkpoint import load_checkpoint

    ck = Path(__file__).resolve().parents[1] / "checkpoints" / "tiny"
    assert (ck / "config.json").exists(), f"{ck}: the shipped checkpoint is missing"
    size = sum(f.stat().st_size for f in ck.rglob("*") if f.is_file())
    assert size < 20e6, f"{ck} is {size / 1e6:.1f} MB"
    pol = load_checkpoint(ck, expert=True, vlm=True)
    assert "robot_ur5e" in pol.cfg.embodiments
    s = pol.stats["robot_ur5e"]
    assert np.all(s.q99 > s.q01) and not np.all(s.q01 == -1)
    _serve_one_request(ck, recording, tmp_path / "logs")


def _serve_one_request(ck: Path, recording: Path, log_dir: Path | None = None,
                       action_mode: str | None = None, noise_scale: float | None = None,
                       encode_too: bool = False, target_log: Path | None = None):
    """One request to the real VLM encoder and action expert serving `ck` (decoding in
    `action_mode`, None: the checkpoint's; sampling at `noise_scale`, None: the checkpoint's);
    returns the ActionChunk, or with `encode_too` (ActionChunk, VlmFeatures, VlmEncodeRequest):
    the VLM encoder process also asked directly, with the same views and prompt. `target_log`:
    the expert's --target-log."""
    from tether_bus import Bus, TransportConfig, open_session
    from tether_recorder.reader import open_episodes
    from tether_schemas.tensors import from_tensor
    from tether_schemas.v1.policy_pb2 import (
        ActionChunk, InferenceRequest, VlmEncodeRequest, VlmFeatures,
    )
    from tether_schemas.v1.robot_pb2 import Image, ImageEncoding
    from tether_training.procs import Stack, loopback

    ep = [e for e in open_episodes(recording, decode_images=False) if e.description][-1]
    desc = ep.description
    req = InferenceRequest(embodiment=desc, step=0, timeout_ms=20000)
    req.observation.state.position.extend(ep.joint_position[len(ep.joint_position) // 2].tolist())
    for c in desc.cameras:
        jpeg = ep.cameras[c.name].jpeg[0]
        req.observation.images.append(Image(camera=c.name, encoding=ImageEncoding.IMAGE_ENCODING_JPEG,
                                            width=224, height=224, data=jpeg))
    req.prompt.embodiment, req.prompt.instruction, req.prompt.fps = desc.platform, ep.instruction, 30
    vlm_ep, pol_ep = loopback(), loopback()
    with Stack(log_dir or ck / "logs") as stack:
        env = {"HF_HUB_OFFLINE": "1"}
        vlm = stack.python("vlm", "tether_vlm", "--model", "tiny", "--checkpoint", str(ck),
                           "--listen", vlm_ep, env=env)
        stack.need(vlm, "ready", 60)
        exp = stack.python("expert", "tether_expert", "--model", "tiny", "--checkpoint", str(ck),
                           "--vlm-model", "tiny", "--connect", vlm_ep, "--listen", pol_ep,
                           *(["--action-mode", action_mode] if action_mode else []),
                           *(["--noise-scale", str(noise_scale)] if noise_scale is not None
                             else []),
                           *(["--target-log", str(target_log)] if target_log else []), env=env)
        stack.need(exp, "ready", 60)
        session = open_session(TransportConfig(mode="peer", connect=(pol_ep, vlm_ep)))
        bus = Bus(session, name="test")
        try:
            reply, last = None, None
            for _ in range(20):   # a fresh queryable's route may need a moment
                try:
                    reply = bus.query("infer", req, ActionChunk, timeout_s=30.0, model="tiny")
                    break
                except Exception as e:  # QueryTimeout while routes settle
                    last = e
                    time.sleep(0.3)
            assert reply is not None, last
            if encode_too:
                enc = VlmEncodeRequest(images=req.observation.images, prompt=req.prompt)
                feats = bus.query("encode", enc, VlmFeatures, timeout_s=30.0, model="tiny")
        finally:
            bus.close()
            session.close()
    wp = from_tensor(reply.waypoints)
    assert wp.shape == (32, len(desc.joints)) and np.isfinite(wp).all()
    canonical = from_tensor(reply.canonical)
    assert canonical.shape == (32, 80)
    # Served like trained: for a joint-mode policy the ee slots are masked out (training never
    # fills them), not left holding the sampler's noise.
    from tether_expert.checkpoint import load_config
    from tether_expert.codec import layout as L
    if load_config(ck).action_mode == "joint":
        for sl in (L.block(0, L.EE_POS), L.block(0, L.EE_ROTVEC)):
            assert np.all(canonical[:, sl] == 0), canonical[:, sl]
    return (reply, feats, enc) if encode_too else reply


@pytest.mark.parametrize("preset,layout", [("tiny", "images"), ("tiny-context", "images"),
                                           ("tiny", "text"), ("tiny-context", "text"),
                                           ("tiny", "target"), ("tiny-context", "target")])
def test_batched_features_match_the_serving_encoder(preset, layout) -> None:
    """The training forward (batched, right-padded, with gradients) builds exactly the sequence
    that VlmEncoder.encode serves, history tokens included, in both layouts, and with the
    target token after each row's last real language token."""
    import dataclasses

    import torch
    from tether_expert.checkpoint import policy_preset
    from tether_training.forward import vlm_features
    from tether_vlm.model import History, build_encoder
    from tether_vlm.prompt import Prompt

    torch.set_num_threads(2)
    cfg = dataclasses.replace(policy_preset(preset).vlm, text_first=layout != "images",
                              target_token=layout == "target")
    enc = build_encoder(cfg, seed=1)
    rng = np.random.default_rng(0)
    s, c, k = cfg.image_size, cfg.context_chunks, cfg.context_steps
    imgs = rng.integers(0, 256, (2, 2, s, s, 3), dtype=np.uint8)
    prompts = [Prompt("robot_ur5e", "pick up the red cube", 600, 30, "opposite side"),
               Prompt("", "into the bin, please put the crimson block and more words", 0, 30, "")]
    hist = None
    if c:
        hist = (rng.integers(0, 256, (2, c, s, s, 3), dtype=np.uint8),
                rng.normal(size=(2, c, 80)).astype(np.float32),
                rng.normal(size=(2, c, k, 80)).astype(np.float32))
    with torch.no_grad():
        f = vlm_features(enc, imgs, prompts, hist)
    for i in range(2):
        h = [History((hist[0][i, j],), hist[1][i, j], hist[2][i, j]) for j in range(c)]
        o = enc.encode(list(imgs[i]), prompts[i], h)
        n = o.language_tokens.shape[0]
        assert int(f.language_valid[i].sum()) == n
        assert np.abs(o.visual_tokens - f.visual[i].numpy()).max() < 1e-4
        assert np.abs(o.language_tokens - f.language[i, :n].numpy()).max() < 1e-4
        assert np.all(f.language[i, n:].numpy() == 0)
        if layout == "target":   # the last real token is the target token of the row's views
            with torch.no_grad():
                _, tok = enc.target(torch.from_numpy(o.visual_tokens)[None])
            assert np.abs(o.language_tokens[-1] - tok[0].numpy()).max() < 1e-5
            assert f.target.shape == (2, 4)


def test_target_token_is_taught_by_localisation_read_by_the_expert_and_served(
        recording, tmp_path) -> None:
    """With `target_token` the named head and pool are the encoder's: the localisation loss
    trains them, the expert's loss reaches only the token's embedding (the prediction is
    detached), the checkpoint keeps them and both services serve it. A text-first checkpoint
    without one gets a fresh one; an images-first one, or a preset without text first, is
    refused."""
    import torch
    from tether_expert.checkpoint import load_checkpoint
    from tether_expert.loss import flow_matching_loss, loss_mask
    from tether_training.forward import expert_context, vlm_features
    from tether_training.train import TrainError, Trainer

    tr = Trainer(_small_cfg(recording, tmp_path / "tt", steps=2, text_first=True,
                            target_token=True, aux_point=True))
    target = tr.vlm.target
    assert tr.aux["named"] is target.named and tr.aux["named_pool"] is target.pool
    ids = [id(p) for g in tr.opt.param_groups for p in g["params"]]
    assert len(ids) == len(set(ids)), "a shared head's parameters once in the optimiser"
    batch = tr.make_batch([0, 1], train=False)
    feats = vlm_features(tr.vlm, batch.images, batch.prompts)
    mask = loss_mask(batch.token_mask, batch.step_valid)
    flow_matching_loss(tr.expert, expert_context(batch, feats), batch.actions, mask,
                       k_repeat=2).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in target.embed.parameters())
    assert all(p.grad is None or not p.grad.any() for p in target.named.parameters()), \
        "the expert's loss must not move the prediction"
    tr.opt.zero_grad(set_to_none=True)
    tr.aux_loss(batch, vlm_features(tr.vlm, batch.images, batch.prompts)).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in target.named.parameters())
    for _ in range(2):
        tr.step()
    out = tr.save()
    pol = load_checkpoint(out, expert=True, vlm=True)
    assert pol.cfg.vlm.target_token and pol.vlm.target is not None
    for k, v in tr.vlm.target.state_dict().items():
        assert torch.equal(v, pol.vlm.target.state_dict()[k]), k
    _serve_one_request(out, recording)
    # a fresh token on a text-first checkpoint, refused on an images-first one or a preset
    tf = Trainer(_small_cfg(recording, tmp_path / "tf", steps=1, text_first=True)).save()
    added = Trainer(_small_cfg(recording, tmp_path / "tf2", init=str(tf), target_token=True))
    assert added.vlm.target is not None and added.policy.cfg.vlm.target_token
    assert added.aux["named"] is added.vlm.target.named
    imf = Trainer(_small_cfg(recording, tmp_path / "if", steps=1)).save()
    with pytest.raises(TrainError, match="images first"):
        Trainer(_small_cfg(recording, tmp_path / "if2", init=str(imf), target_token=True))
    with pytest.raises(TrainError, match="text-first"):
        Trainer(_small_cfg(recording, tmp_path / "p", target_token=True))
    with pytest.raises(TrainError, match="aux_weight"):
        _small_cfg(recording, tmp_path / "q", text_first=True, target_token=True,
                   aux_weight=0.0)


def test_context_dataset_history_is_the_executed_past(recording, dataset) -> None:
    from tether_training.dataset import DatasetConfig, EpisodeDataset

    ctx = EpisodeDataset(str(recording), DatasetConfig(chunk_len=32, image_size=160, stride=4,
                                                       context_chunks=2, context_steps=16))
    s0 = ctx[0]
    assert s0.history_images.shape == (2, 160, 160, 3) and s0.history_actions.shape == (2, 16, 80)
    assert not s0.history_present.any() and not s0.history_images.any()  # zero placeholders
    by_step = {ctx[i].step: i for i in range(len(ctx))}
    s = ctx[by_step[48]]
    assert s.history_present.all()
    # Chunk 1 starts at step 32 and holds the 16 commands executed from there: the first 16
    # actions of the step-32 sample (chunk 0 likewise from step 16).
    for j, start in ((0, 16), (1, 32)):
        past = dataset[[dataset[i].step for i in range(len(dataset))].index(start)]
        assert np.allclose(s.history_actions[j], past.actions[:16])
        assert np.allclose(s.history_states[j], past.state)


def test_aux_target_is_where_the_reset_put_the_named_cube(recording, dataset) -> None:
    """The auxiliary target of every sample is the named cube as the seed placed it (an
    in-process reset of the same scene), valid from the start up to the first gripper close."""
    from dataclasses import replace

    from test_sim_gateway import _reset
    from tether_recorder.reader import open_episodes
    from tether_sim.gateway import build_scene
    from tether_training.dataset import first_grasp_ns, named_object, object_target

    ep = [e for e in open_episodes(recording, decode_images=False) if e.description][-1]
    scene = build_scene("ur5e")
    d = _reset(scene, ep.task, ep.seed)
    want = object_target(named_object(ep.instruction, scene.tasks[ep.task].objects(scene.model, d)))
    assert named_object(ep.instruction, ep.objects).name == "red_cube"
    for i in (0, len(dataset) - 1):
        np.testing.assert_allclose(dataset[i].target, want, atol=2e-3)
    # The sinusoid's gripper swing (a quarter of its range) is no grasp: valid throughout.
    assert first_grasp_ns(ep, ep.description) is None
    assert all(dataset[i].target_valid for i in range(len(dataset)))
    # A gripper command that closes at command m is the first grasp.
    g = list(ep.joint_names).index(ep.description.arms[0].gripper_joint)
    m = len(ep.command_time_ns) // 3
    cmd = ep.command_position.copy()
    cmd[m:, g] = 0.0
    assert first_grasp_ns(replace(ep, command_position=cmd), ep.description) == \
        ep.command_time_ns[m]


def test_cube_pixels_land_on_the_cube_in_the_rendered_image(dataset) -> None:
    """The projection of each cube's centre (recorded intrinsics, camera pose from the codec's
    FK) falls on pixels of that cube's colour in the frame MuJoCo rendered, and on the token
    grid `token_index` picks the merged token that covers it."""
    import torch

    from tether_training.dataset import CUBE_COLOURS
    from tether_training.heads import token_index

    s = dataset[0]
    assert s.cube_uv.shape == (3, 2) and bool(s.cube_uv_mask.all()), "three cubes in view"
    img = s.images[0].astype(int)
    size = img.shape[0]
    for c, (u, v) in enumerate(s.cube_uv):
        x, y = int(u * size), int(v * size)
        patch = img[max(y - 1, 0):y + 2, max(x - 1, 0):x + 2].reshape(-1, 3).mean(0)
        assert int(np.argmax(patch)) == c and patch[c] > 1.5 * np.delete(patch, c).max(), \
            (CUBE_COLOURS[c], patch)
    assert s.named_cube == CUBE_COLOURS.index("red")
    uv = torch.tensor([[0.0, 0.0], [0.999, 0.999], [0.5, 0.0], [0.0, 0.2], [1.0, 1.0]])
    assert token_index(uv, 7).tolist() == [0, 48, 3, 7, 48]


def test_aux_loss_trains_the_vlm_and_can_be_turned_off(recording, tmp_path) -> None:
    import torch

    from tether_training.train import TrainError, Trainer

    with pytest.raises(TrainError, match="aux_weight"):
        _small_cfg(recording, tmp_path / "bad", aux_weight=-1.0)
    tr = Trainer(_small_cfg(recording, tmp_path / "aux", batch=2, aux_point=True))
    batch = tr.make_batch([0, 1], train=False)
    assert batch.platform == "robot_ur5e" and bool(batch.cubes_mask.all()), "three cubes"
    assert set(tr.aux) == {"named", "cubes_robot_ur5e", "point_robot_ur5e", "named_query",
                           "named_key"}
    assert bool(batch.cube_uv_mask.all()) and batch.named_cube.tolist() == [0, 0], "red"
    from tether_training.forward import vlm_features

    feats = vlm_features(tr.vlm, batch.images, batch.prompts)
    aux = tr.aux_loss(batch, feats)
    assert aux is not None and torch.isfinite(aux) and float(aux.detach()) > 0
    assert set(tr.aux_parts) == {"named", "point", "named_point"}
    assert tr.aux_parts["point"] > 0 and tr.aux_parts["named_point"] > 0
    aux.backward()
    vision = [p for n, p in tr.vlm.named_parameters() if "visual" in n]
    assert vision and any(p.grad is not None and p.grad.abs().sum() > 0 for p in vision), \
        "the auxiliary loss must reach the vision tower"
    for name, head in tr.aux.items():
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in head.parameters()), name
    tr.step()
    assert np.isfinite(tr.aux_losses[-1]) and tr.summary()["aux_loss_last"] is not None
    plain = Trainer(_small_cfg(recording, tmp_path / "plain", batch=2))   # the default
    assert set(plain.aux) == {"named", "cubes_robot_ur5e"}
    assert plain.aux_loss(batch, feats) is not None and set(plain.aux_parts) == {"named"}
    off = Trainer(_small_cfg(recording, tmp_path / "off", batch=2, aux_weight=0.0))
    assert off.aux is None and off.aux_loss(batch, feats) is None
    off.step()
    assert np.isnan(off.aux_losses[-1]) and off.summary()["aux_loss_last"] is None


def test_target_object_is_the_named_cube() -> None:
    from tether_schemas import EpisodeStatus
    from tether_training.evaluate import Progress, target_object

    st = EpisodeStatus(instruction="pick up the green cube and place it in the grey bin")
    for name, z in (("red_cube", 0.025), ("green_cube", 0.025), ("bin", 0.015)):
        o = st.objects.add(name=name)
        o.pose.translation.z = z
    assert target_object(st).name == "green_cube"
    assert target_object(EpisodeStatus(instruction="wave")) is None
    p = Progress(None, st)          # no kinematics: lift only
    st.objects[1].pose.translation.z = 0.1
    p.update(st, None)
    assert p.lift == pytest.approx(0.075) and p.d_min is None


def test_paraphrase_cells_only_for_tasks_with_paraphrases() -> None:
    from tether_training.evaluate import KINDS, _kinds_for

    assert _kinds_for("pick_cube", INSTRUCTIONS[0], KINDS) == KINDS
    assert _kinds_for("transfer_cube", "transfer the red cube to the green square", KINDS) == \
        KINDS
    assert _kinds_for("wave", "wave at the camera", KINDS) == ("original",)
    assert _kinds_for("wave", "wave at the camera", ("held_out",)) == ()


def test_colour_jitter_is_brightness_then_contrast_then_saturation() -> None:
    """The fused per-view affine map equals the three steps applied one after another
    (within one grey level of rounding), keeps uint8 and shape, and 0 is off."""
    from tether_training.train import colour_jitter

    im = np.random.default_rng(0).integers(0, 256, (3, 2, 32, 32, 3), dtype=np.uint8)
    assert colour_jitter(im, np.random.default_rng(1), 0.0) is im
    got = colour_jitter(im, np.random.default_rng(1), 0.3)
    rng = np.random.default_rng(1)
    b, c, s = (rng.uniform(0.7, 1.3, (3, 2, 1, 1, 1)) for _ in range(3))
    x = im.astype(np.float64) * b
    m = x.mean(axis=(2, 3, 4), keepdims=True)
    x = (x - m) * c + m
    g = x.mean(axis=4, keepdims=True)
    want = np.clip(np.rint((x - g) * s + g), 0, 255)
    assert got.dtype == np.uint8 and got.shape == im.shape
    assert np.abs(got.astype(int) - want).max() <= 1 and (got != im).mean() > 0.5


# -- offline fit (`tether eval-offline`) ----------------------------------------------------
def test_offline_metrics_measure_the_chunk_against_the_recording(dataset) -> None:
    """The recorded chunk scores 0; the held state scores the hold-still baseline; a pan offset
    of d rad moves the gripper by the chord 2 r sin(d / 2), r its distance from the pan axis."""
    from tether_training.offline import frame_metrics, phase_of

    s = max((dataset[i] for i in range(len(dataset))),
            key=lambda s: np.ptp(s.actions[s.step_valid][:, :6], axis=0).max())
    codec = dataset.codec(s.episode)
    exact = frame_metrics(s, s.actions[None], codec)
    assert exact["joint_err"] == 0.0 and exact["ee_err_m"] < 1e-9 and exact["spread"] == 0.0
    assert exact["hold_joint_err"] > 1e-3 and exact["hold_ee_err_m"] > 1e-3, exact
    hold = np.broadcast_to(np.where(s.action_mask, s.state, 0.0), s.actions.shape)
    held = frame_metrics(s, hold[None], codec)
    assert held["joint_err"] == pytest.approx(exact["hold_joint_err"], rel=1e-6)
    assert held["ee_err_m"] == pytest.approx(exact["hold_ee_err_m"], rel=1e-6)
    assert held["head_ee_err_m"] == pytest.approx(exact["hold_head_ee_err_m"], rel=1e-6)
    assert exact["head_ee_err_m"] < 1e-9
    assert exact["hold_head_ee_err_m"] > 0, exact
    # Per arm: the UR5e has one, so its error is the overall one.
    assert len(exact["arm_ee_err_m"]) == 1 and exact["arm_ee_err_m"][0] < 1e-9
    assert held["arm_ee_err_m"][0] == pytest.approx(held["ee_err_m"], rel=1e-9)
    assert exact["arm_hold_ee_err_m"][0] == pytest.approx(exact["hold_ee_err_m"], rel=1e-9)
    d = 0.02
    off = s.actions.copy()
    off[:, 0] += d                               # shoulder pan, about the base z axis
    moved = frame_metrics(s, off[None], codec)
    q = codec.decode_chunk(s.actions[s.step_valid], s.joints)
    r = np.array([np.linalg.norm(codec.ee_poses(qi)[0][:2, 3]) for qi in q])
    assert moved["ee_err_m"] == pytest.approx(np.mean(2 * r * np.sin(d / 2)), rel=1e-3)
    assert moved["joint_err"] == pytest.approx(d / s.action_mask.sum(), rel=1e-4)
    assert [phase_of(0, True), phase_of(3, True), phase_of(3, False)] == ["start", "reach", "rest"]


def test_offline_summary_keeps_each_arm_apart() -> None:
    """A dual-arm platform's rows carry the gripper error per arm (frame means, in cm) beside the
    overall mean, and the table gets a per-arm column."""
    from tether_training.offline import FrameResult, format_table, summarise

    def frame(step, phase, arm, hold):
        return FrameResult("transfer_cube", "robot_aloha", 0, step, phase, 0.1, 0.2,
                           float(np.mean(arm)), float(np.mean(hold)), 0.01, 0.01, 0.1,
                           arm_ee_err_m=arm, arm_hold_ee_err_m=hold)

    rows = summarise([frame(0, "start", (0.01, 0.05), (0.02, 0.02)),
                      frame(30, "reach", (0.03, 0.07), (0.0, 0.02))])
    by_phase = {r["phase"]: r for r in rows}
    assert by_phase["all"]["arm_ee_err_cm"] == pytest.approx([2.0, 6.0])
    assert by_phase["all"]["arm_hold_ee_err_cm"] == pytest.approx([1.0, 2.0])
    assert by_phase["reach"]["arm_ee_err_cm"] == pytest.approx([3.0, 7.0])
    assert by_phase["all"]["ee_err_cm"] == pytest.approx(4.0)
    table = format_table(rows).splitlines()
    assert table[0].endswith("per arm (hold still)")
    assert table[-1].endswith("2.0 / 6.0 (1.0 / 2.0) cm"), table[-1]


def test_eval_offline_command_reports_the_fit_per_phase(recording, capsys) -> None:
    """`tether eval-offline` serves the recording's observations with the shipped checkpoint:
    a table and a JSON last line with per-phase rows; bad arguments get a clear error."""
    import json

    from tether_cli.main import main
    from tether_training.offline import MIN_HOLD_ERR

    ck = Path(__file__).resolve().parents[1] / "checkpoints" / "tiny"
    rc = main(["eval-offline", "--checkpoint", str(ck), "--episodes", str(recording),
               "--every", "45", "--draws", "2", "--no-progress"])
    out = capsys.readouterr().out.strip().splitlines()
    assert rc == 0, out
    rows = json.loads(out[-1])["results"]
    assert any(line.startswith("task | phase") for line in out[:-1])
    by_phase = {r["phase"]: r for r in rows}
    assert {r["task"] for r in rows} == {"pick_red_cube"}
    # A 5 s sinusoid: steps 0, 45, 90, ... ; the gripper never closes, so no "rest" phase.
    assert set(by_phase) == {"start", "reach", "all"}, by_phase
    assert by_phase["start"]["observations"] == 1 and by_phase["all"]["observations"] >= 3
    assert by_phase["all"]["observations"] == sum(by_phase[p]["observations"]
                                                  for p in ("start", "reach"))
    for r in rows:
        assert np.isfinite([r["joint_err"], r["ee_err_cm"], r["hold_ee_err_cm"]]).all(), r
        assert r["spread"] > 0 and r["joint_err"] > 0, r
        # The first chunk may be the smoother's start-up hold: no motion, no ratio.
        assert (r["ratio_to_hold"] is None) == (r["hold_joint_err"] < MIN_HOLD_ERR), r
    assert by_phase["all"]["hold_joint_err"] > 0 and by_phase["all"]["ratio_to_hold"] > 0
    for r in rows:   # one arm: the per-arm lists are the overall numbers, and no table column
        assert r["arm_ee_err_cm"] == pytest.approx([r["ee_err_cm"]], abs=0.011), r
        assert r["arm_hold_ee_err_cm"] == pytest.approx([r["hold_ee_err_cm"]], abs=0.011), r
    assert not any("per arm" in line for line in out[:-1])
    assert main(["eval-offline", "--checkpoint", str(ck), "--episodes", str(recording),
                 "--every", "0"]) == 2
    assert main(["eval-offline", "--checkpoint", str(ck), "--episodes", "/nonexistent/*.mcap",
                 "--no-progress"]) == 2


def test_relative_joint_targets_are_action_minus_state(dataset) -> None:
    """collate(relative_joints=True) subtracts the normalised state from the joint-slot
    targets only; the gripper and every other dim keep the absolute normalised action."""
    from tether_expert.model.packing import unpack
    from tether_expert.normalize import NormStats
    from tether_training.forward import collate
    from tether_vlm.prompt import Prompt

    samples = [dataset[0], dataset[len(dataset) // 2]]
    stats = {"robot_ur5e": NormStats(np.full(80, -4.0), np.full(80, 4.0))}  # no clipping
    prompts = [Prompt()] * 2
    a = collate(samples, stats, 40, prompts)
    r = collate(samples, stats, 40, prompts, relative_joints=True)
    blocks = list(samples[0].blocks)
    da = unpack(a.actions, blocks).numpy() - unpack(r.actions, blocks).numpy()  # [B, H, 80]
    for s, d in zip(samples, da):
        want = np.zeros(80, np.float32)
        want[:6] = s.state[:6] / 4.0                # normalised: half-span 4 around 0
        np.testing.assert_allclose(d, np.broadcast_to(want, d.shape), atol=1e-6)
    assert np.array_equal(a.state, r.state)


def test_state_noise_moves_the_input_but_not_where_the_targets_lead(dataset) -> None:
    """collate(state_noise=...) perturbs the populated non-gripper state dims only. Absolute
    targets are unchanged; relative targets are taken from the noisy state, so that
    state + target is still the demonstrated action (the net learns to steer back)."""
    from tether_expert.model.packing import GRIPPER_DIMS, unpack
    from tether_expert.normalize import NormStats
    from tether_training.forward import collate
    from tether_vlm.prompt import Prompt

    samples = [dataset[0], dataset[len(dataset) // 2]]
    stats = {"robot_ur5e": NormStats(np.full(80, -4.0), np.full(80, 4.0))}
    prompts = [Prompt()] * 2
    blocks = list(samples[0].blocks)
    clean = collate(samples, stats, 40, prompts, relative_joints=True)
    noisy = collate(samples, stats, 40, prompts, relative_joints=True, state_noise=0.1,
                    rng=np.random.default_rng(0))
    absolute = collate(samples, stats, 40, prompts, state_noise=0.1,
                       rng=np.random.default_rng(0))
    s_clean = unpack(clean.state, blocks).numpy()          # [B, 80]
    s_noisy = unpack(noisy.state, blocks).numpy()
    delta = s_noisy - s_clean
    mask = samples[0].state_mask
    grip = np.zeros(80, bool)
    grip[list(GRIPPER_DIMS)] = True
    assert np.all(delta[:, ~mask] == 0) and np.all(delta[:, grip] == 0)
    moved = delta[:, mask & ~grip]
    assert moved.size >= 2 * 15 and 0.05 < moved.std() < 0.2      # ~N(0, 0.1)
    # Relative: state + target is the same absolute action with and without noise.
    a_clean = unpack(clean.actions, blocks).numpy() + s_clean[:, None] * (
        np.arange(80) < 6)
    a_noisy = unpack(noisy.actions, blocks).numpy() + s_noisy[:, None] * (
        np.arange(80) < 6)
    np.testing.assert_allclose(a_noisy, a_clean, atol=1e-5)
    # Absolute: the targets do not change at all.
    plain = collate(samples, stats, 40, prompts)
    assert bool((absolute.actions == plain.actions).all())
    with pytest.raises(ValueError, match="rng"):
        collate(samples, stats, 40, prompts, state_noise=0.1)


def test_scene_views_train_the_localisation_heads_and_are_checked(recording, tmp_path) -> None:
    """Scene views add a localisation-only batch to every step (the heads and the vision tower
    get its gradient), the held-out scenes give an error in cm, and a file that does not fit
    the recordings is refused with the reason."""
    import subprocess
    import sys

    from tether_training.scene_views import SceneViews
    from tether_training.train import TrainError, Trainer, train

    # Rendered by the command, in its own process: an EGL renderer created in this process
    # before torch's lazy triton import has crashed that import (segfault) here.
    path = tmp_path / "views.npz"
    r = subprocess.run([sys.executable, "-m", "tether_cli", "scene-views", "--scenes", "6",
                        "--seed", "50", "--out", str(path), "--no-progress"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    views = SceneViews.load(path)
    tr = train(_small_cfg(recording, tmp_path / "sv", steps=3, scene_views=(str(path),),
                          scene_batch=3, scene_val=0.34, scene_val_every=2))
    assert len(tr.scene_losses) == 3 and all(np.isfinite(tr.scene_losses))
    assert [r["step"] for r in tr.scene_val_log] == [1, 2, 3]
    last = tr.scene_val_log[-1]
    assert last["rows"] == 6, "2 held-out scenes x 3 cubes"
    assert 0 < last["named_cm_median"] < 100 and 0 < last["cubes_cm_median"] < 100
    assert 0 < last["mean_guess_cm"] < 50
    # the same rows again in held-out wordings (what `tether eval --wordings held_out` asks)
    assert last["rows_held_out"] == 6 and 0 < last["named_cm_median_held_out"] < 100
    assert (tmp_path / "sv" / "localisation.png").stat().st_size > 1000
    assert tr.summary()["scene_validation"] == tr.scene_val_log
    # the scene batch's gradient alone reaches the vision tower and the heads
    tr.opt.zero_grad(set_to_none=True)
    tr.scene_loss().backward()
    vision = [p for n, p in tr.vlm.named_parameters() if "visual" in n]
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in vision)
    assert all(p.grad is not None for p in tr.aux["cubes_robot_ur5e"].parameters())
    # with the pointing heads, scene rows train them too, and validation says how often the
    # instruction's query points at the named cube's token
    tp = Trainer(_small_cfg(recording, tmp_path / "svp", scene_views=(str(path),),
                            scene_batch=3, scene_val=0.34, aux_point=True))
    tp.step()
    sb = tp.scenes.next(3, tp.aug.prompt, None)
    assert bool(sb.cube_uv_mask.any())
    from tether_training.forward import vlm_features

    tp.aux_loss(sb, vlm_features(tp.vlm, sb.images, sb.prompts))
    assert {"point", "named_point"} <= set(tp.aux_parts)
    r = tp.scene_validation()
    assert 0 <= r["named_point_acc"] <= r["named_point_on_a_cube"] <= 1
    assert 0 <= r["named_point_acc_held_out"] <= 1
    from tether_training.paraphrase import held_out_words
    from tether_training.train import held_out_prompt

    def asked(seed):
        return [p.instruction for _, b in
                tp.scenes.validation(16, 6, held_out_prompt(tp.aug, seed)) for p in b.prompts]

    held = held_out_words()
    recorded = [p.instruction for _, b in tp.scenes.validation(
        16, 6, lambda p: tp.aug.prompt(p, train=False)) for p in b.prompts]
    assert all(set(w.lower().replace(",", " ").split()) & held for w in asked(0)), asked(0)
    assert asked(0) == asked(0), "every validation asks the same wordings"
    # the colour the recording named is the one the held-out wording names
    from tether_training.paraphrase import COLOURS_TRAIN

    def colour(w):
        return next(c for c, ws in COLOURS_TRAIN.items() if _words(w) & set(ws))
    assert [colour(w) for w in asked(0)] == [colour(w) for w in recorded]
    assert tp.scenes.has_held_out_wordings(0)
    # text first: the named head reads an attention pool over the visual tokens, and the
    # pool's own scores are what the named pointing loss trains (no language query)
    tf = Trainer(_small_cfg(recording, tmp_path / "svt", scene_views=(str(path),),
                            scene_batch=3, scene_val=0.34, aux_point=True, text_first=True))
    assert tf.vlm.cfg.text_first and "named_pool" in tf.aux and "named_query" not in tf.aux
    tf.opt.zero_grad(set_to_none=True)
    tf.aux_loss(sb, vlm_features(tf.vlm, sb.images, sb.prompts)).backward()
    assert {"point", "named_point"} <= set(tf.aux_parts)
    assert all(p.grad is not None and p.grad.abs().sum() > 0
               for p in tf.aux["named_pool"].parameters())
    r = tf.scene_validation()
    assert 0 <= r["named_point_acc"] <= r["named_point_on_a_cube"] <= 1
    with pytest.raises(TrainError, match="images first"):
        Trainer(_small_cfg(recording, tmp_path / "svt2", init=str(tmp_path / "sv"),
                           text_first=True))
    # validation only (scene_batch 0): no scene loss, still a validation row
    tr0 = train(_small_cfg(recording, tmp_path / "sv0", steps=1, scene_views=(str(path),),
                           scene_batch=0, scene_val=0.34))
    assert tr0.scene_losses == [] and len(tr0.scene_val_log) == 1
    with pytest.raises(TrainError, match="aux_weight"):
        _small_cfg(recording, tmp_path / "x", scene_views=(str(path),), aux_weight=0.0)
    views.cameras = ("front",)
    views.jpeg = [row[:1] for row in views.jpeg]
    one_cam = views.save(tmp_path / "front-only.npz")
    with pytest.raises(TrainError, match="cameras"):
        Trainer(_small_cfg(recording, tmp_path / "y", scene_views=(str(one_cam),)))
    with pytest.raises(TrainError, match="no such scene-views file"):
        Trainer(_small_cfg(recording, tmp_path / "z", scene_views=(str(tmp_path / "no.npz"),)))
