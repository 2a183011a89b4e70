"""Action expert (DiT) properties: shapes, masks, CaPE invariance, parameter counts, loss."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from tether_expert.loss import flow_matching_loss, loss_mask, sample_time, step_validity
from tether_expert.model import ActionExpert, ExpertContext, count_parameters, expert_preset
from tether_expert.model.packing import arm_blocks, modelled_dims, pack, unpack

torch.set_num_threads(2)
CFG = expert_preset("tiny")


def rand_pose(g: torch.Generator, dtype=torch.float64, trans: float = 1.0) -> torch.Tensor:
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))
    if torch.det(q) < 0:
        q[:, 0] *= -1
    t = torch.eye(4, dtype=torch.float64)
    t[:3, :3] = q
    t[:3, 3] = torch.randn(3, generator=g, dtype=torch.float64) * trans
    return t.to(dtype)


def make_ctx(g: torch.Generator, n_ee: int, *, b: int = 1, n_cam: int = 3, dtype=torch.float32,
             mask: torch.Tensor | None = None) -> ExpertContext:
    nv, nl = 25 * n_cam, 40
    cams = torch.stack([torch.stack([rand_pose(g, dtype) for _ in range(n_cam)])
                        for _ in range(b)])
    ee_types = torch.tensor([[1]] if n_ee == 1 else [[2, 3]]).expand(b, -1)
    tm = torch.ones(b, n_ee, 40, dtype=dtype) if mask is None else mask.to(dtype)
    return ExpertContext(
        state=torch.randn(b, n_ee, 40, generator=g, dtype=dtype), token_mask=tm,
        ee_types=ee_types.clone(), calibrated=torch.ones(b, dtype=torch.long),
        visual=torch.randn(b, nv, CFG.d_vlm, generator=g, dtype=dtype),
        visual_coords=torch.rand(b, nv, 2, generator=g, dtype=dtype),
        visual_camera=torch.arange(n_cam).repeat_interleave(25)[None].expand(b, -1).clone(),
        camera_poses=cams,
        # Arm 0 references camera 0; arm 1 its own "wrist" camera 2.
        reference_poses=cams[:, [0, 2][:n_ee]].clone(),
        language=torch.randn(b, nl, CFG.d_vlm, generator=g, dtype=dtype))


@pytest.fixture(scope="module")
def model() -> ActionExpert:
    torch.manual_seed(1)
    return ActionExpert(CFG).eval()


@pytest.fixture(scope="module")
def model64(model) -> ActionExpert:
    m = ActionExpert(CFG)
    m.load_state_dict(model.state_dict())
    return m.double().eval()


@pytest.mark.parametrize("n_ee", [1, 2])
def test_shapes(model, n_ee):
    g = torch.Generator().manual_seed(n_ee)
    ctx = make_ctx(g, n_ee, b=2)
    x = torch.randn(2, CFG.chunk_len, n_ee, 40, generator=g)
    with torch.no_grad():
        v = model(ctx, x, torch.rand(2, generator=g))
    assert v.shape == (2, CFG.chunk_len, n_ee, 40)
    assert torch.isfinite(v).all()


def test_packing_roundtrip():
    rng = np.random.default_rng(0)
    for mask_blocks in ([0], [1], [0, 1]):
        mask = np.zeros(80, bool)
        for b in mask_blocks:
            mask[b * 29:b * 29 + 17] = True
        blocks = arm_blocks(mask)
        assert blocks == mask_blocks
        x = torch.as_tensor(rng.normal(size=(5, 80)))
        tok = pack(x, blocks, 40)
        assert tok.shape == (5, len(blocks), 40)
        assert (tok[..., 29:] == 0).all()
        back = unpack(tok, blocks).numpy()
        keep = modelled_dims(blocks)
        np.testing.assert_array_equal(back[:, keep], x.numpy()[:, keep])
        assert (back[:, ~keep] == 0).all()


@pytest.mark.parametrize("n_ee", [1, 2])
def test_masked_dims_do_not_influence_output(model, n_ee):
    g = torch.Generator().manual_seed(10 + n_ee)
    mask = torch.zeros(1, n_ee, 40)
    mask[:, :, :7] = 1          # joints only
    mask[:, 0, 16] = 1          # one gripper
    ctx = make_ctx(g, n_ee, mask=mask)
    x = torch.randn(1, CFG.chunk_len, n_ee, 40, generator=g)
    t = torch.rand(1, generator=g)
    junk = (1 - mask) * torch.randn(1, n_ee, 40, generator=g) * 100
    ctx2 = dataclasses.replace(ctx, state=ctx.state + junk)
    x2 = x + (1 - mask[:, None]) * torch.randn(x.shape, generator=g) * 100
    with torch.no_grad():
        v1, v2 = model(ctx, x, t), model(ctx2, x2, t)
    torch.testing.assert_close(v1, v2, rtol=0, atol=1e-6)
    assert (v1[..., (1 - mask[0]).bool()] == 0).all(), "masked dims must be zero in the output"
    # ... while populated inputs do matter.
    x3 = x + mask[:, None] * 0.5
    with torch.no_grad():
        assert (model(ctx, x3, t) - v1).abs().max() > 1e-4


def test_expert_without_state_input_ignores_the_state(model):
    """state_input=False: the state token carries nothing, so no state changes the output
    (the same weights with state_input read it)."""
    g = torch.Generator().manual_seed(21)
    blind = ActionExpert(dataclasses.replace(CFG, state_input=False)).eval()
    blind.load_state_dict(model.state_dict())
    ctx = make_ctx(g, 2)
    ctx2 = dataclasses.replace(ctx, state=ctx.state + 20 * torch.randn(ctx.state.shape,
                                                                        generator=g))
    x = torch.randn(1, CFG.chunk_len, 2, 40, generator=g)
    t = torch.rand(1, generator=g)
    with torch.no_grad():
        torch.testing.assert_close(blind(ctx, x, t), blind(ctx2, x, t), rtol=0, atol=0)
        # An untrained net (small init) depends on the state only weakly, but it does.
        assert (model(ctx, x, t) - model(ctx2, x, t)).abs().max() > 1e-6


@pytest.mark.parametrize("n_ee", [1, 2])
def test_cape_invariance_to_rigid_transform_of_all_cameras(model64, n_ee):
    g = torch.Generator().manual_seed(20 + n_ee)
    ctx = make_ctx(g, n_ee, dtype=torch.float64)
    x = torch.randn(1, CFG.chunk_len, n_ee, 40, generator=g, dtype=torch.float64)
    t = torch.rand(1, generator=g, dtype=torch.float64)
    m = rand_pose(g, torch.float64, trans=2.0)  # new world frame: T_new_base
    moved = dataclasses.replace(ctx, camera_poses=m @ ctx.camera_poses,
                                reference_poses=m @ ctx.reference_poses)
    with torch.no_grad():
        v, v_all = model64(ctx, x, t), model64(moved, x, t)
        one = ctx.camera_poses.clone()
        one[0, 1] = rand_pose(g, torch.float64) @ one[0, 1]  # move camera 1 only
        v_one = model64(dataclasses.replace(ctx, camera_poses=one), x, t)
    scale = v.abs().mean().item()
    assert (v - v_all).abs().max().item() < 1e-10 * max(scale, 1.0)
    assert (v - v_one).abs().max().item() > 1e-6, "moving one camera must change the output"


def test_cape_invariance_float32(model):
    """Same property at serving precision, with a tolerance for float32 rounding."""
    g = torch.Generator().manual_seed(30)
    ctx = make_ctx(g, 2)
    x = torch.randn(1, CFG.chunk_len, 2, 40, generator=g)
    t = torch.tensor([0.3])
    m = rand_pose(g, torch.float32)
    moved = dataclasses.replace(ctx, camera_poses=m @ ctx.camera_poses,
                                reference_poses=m @ ctx.reference_poses)
    with torch.no_grad():
        torch.testing.assert_close(model(moved, x, t), model(ctx, x, t), rtol=1e-4, atol=1e-5)


def test_uncalibrated_ignores_poses(model):
    g = torch.Generator().manual_seed(40)
    ctx = dataclasses.replace(make_ctx(g, 2), calibrated=torch.zeros(1, dtype=torch.long))
    other = dataclasses.replace(ctx, camera_poses=torch.randn(1, 3, 4, 4, generator=g))
    x = torch.randn(1, CFG.chunk_len, 2, 40, generator=g)
    t = torch.tensor([0.5])
    with torch.no_grad():
        torch.testing.assert_close(model(ctx, x, t), model(other, x, t), rtol=0, atol=0)


def _expected_params(c) -> int:
    """Analytic count of the DiT of MODEL.md section 1 (biases included)."""
    d, f, dv, tok, h = c.hidden, c.ffn_hidden, c.d_vlm, c.token_dim, c.chunk_len
    lin = lambda i, o: i * o + o  # noqa: E731
    block = (lin(d, 3 * d) + lin(d, d)                      # self-attention
             + lin(d, d) + lin(dv, 2 * d) + lin(d, d)       # cross-attention
             + 2 * lin(d, f) + lin(f, d)                    # SwiGLU
             + lin(d, 9 * d))                               # adaLN modulation
    top = (lin(tok, d) + lin(tok, d) + lin(d, d) + c.n_query_tokens * d + (h + 1) * d
           + lin(256, d) + lin(d, d) + 6 * d + 2 * d + lin(2, dv)
           + lin(d, 2 * d) + lin(d, tok))
    return c.depth * block + top


def test_full_preset_on_meta_and_parameter_counts():
    full = expert_preset("full")
    assert (full.depth, full.hidden, full.heads, full.head_dim) == (10, 768, 12, 64)
    assert (full.cape_dims, full.head_dim - full.cape_dims) == (32, 32)
    with torch.device("meta"):
        net = ActionExpert(full)
    n = count_parameters(net)
    assert n == _expected_params(full)
    assert 150e6 < n < 200e6  # ~178 M for 10 x 768 with D_vlm = 2560
    tiny = ActionExpert(CFG)
    assert count_parameters(tiny) == _expected_params(CFG)
    assert sum(1 for b in net.blocks if b.visual) == 5  # even blocks: visual


def test_step_validity_and_loss_mask():
    valid = torch.tensor([[1, 1, 0, 1, 1], [1, 1, 1, 1, 1]])
    sv = step_validity(valid)
    assert sv.tolist() == [[True, True, False, False, False], [True] * 5]
    tm = torch.zeros(2, 1, 40)
    tm[:, :, :7] = 1
    m = loss_mask(tm, sv, hand_valid=torch.tensor([[1], [0]]))
    assert m.shape == (2, 5, 1, 40)
    assert m[0].sum() == 2 * 7 and m[1].sum() == 0


def test_beta_time_distribution():
    t = sample_time(200_000, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert 0 <= t.min() and t.max() <= 1
    # Beta(1, 1.5): mean 1 / 2.5 = 0.4
    assert abs(t.mean().item() - 0.4) < 0.005


def test_loss_masking_and_per_sample_weighting(model):
    g = torch.Generator().manual_seed(50)
    mask = torch.zeros(2, 2, 40)
    mask[0, :, :17] = 1   # sample 0: both arms
    mask[1, 0, :7] = 1    # sample 1: few dims
    ctx = make_ctx(g, 2, b=2, mask=mask)
    a = torch.randn(2, CFG.chunk_len, 2, 40, generator=g)
    m = loss_mask(ctx.token_mask, torch.ones(2, CFG.chunk_len))
    k = 2
    t = torch.rand(2 * k, generator=g)
    eps = torch.randn(2 * k, CFG.chunk_len, 2, 40, generator=g)
    loss = flow_matching_loss(model, ctx, a, m, k_repeat=k, t=t, noise=eps)
    # Garbage at masked entries of the targets changes nothing.
    a_junk = a + (1 - m) * 50
    eps_junk = eps + (1 - m.repeat_interleave(k, 0)) * 50
    loss2 = flow_matching_loss(model, ctx, a_junk, m, k_repeat=k, t=t, noise=eps_junk)
    torch.testing.assert_close(loss, loss2)
    # Reference: per-sample means over valid entries, then the mean over samples.
    with torch.no_grad():
        prep_ctx = dataclasses.replace(ctx, **{f: getattr(ctx, f).repeat_interleave(k, 0) for f in (
            "state", "token_mask", "ee_types", "calibrated", "visual", "visual_coords",
            "visual_camera", "camera_poses", "reference_poses", "language")})
        ar, mr = a.repeat_interleave(k, 0), m.repeat_interleave(k, 0)
        tt = t[:, None, None, None]
        pred = model(prep_ctx, (1 - tt) * eps + tt * ar, t)
        err = ((pred - (ar - eps)) ** 2 * mr).flatten(1).sum(1) / mr.flatten(1).sum(1)
    torch.testing.assert_close(loss.detach(), err.mean())
    loss.backward()
    assert model.out.weight.grad is not None and torch.isfinite(model.out.weight.grad).all()
    model.zero_grad(set_to_none=True)


def test_loss_default_draws(model):
    g = torch.Generator().manual_seed(60)
    ctx = make_ctx(g, 1)
    a = torch.randn(1, CFG.chunk_len, 1, 40, generator=g)
    m = loss_mask(ctx.token_mask, torch.ones(1, CFG.chunk_len))
    with torch.no_grad():
        loss = flow_matching_loss(model, ctx, a, m, generator=g)
    assert torch.isfinite(loss) and loss > 0


# -- checkpoints ---------------------------------------------------------------------------

def test_checkpoint_roundtrip_and_strict_config(tmp_path):
    import json

    from tether_expert.checkpoint import (
        build_policy, load_checkpoint, main, policy_preset, save_checkpoint,
    )
    from tether_vlm.configs import ConfigError

    assert main(["--init", "tiny", "--out", str(tmp_path / "a"), "--seed", "3"]) == 0
    for f in ("config.json", "vlm.safetensors", "expert.safetensors", "stats.json"):
        assert (tmp_path / "a" / f).exists()
    loaded = load_checkpoint(tmp_path / "a", vlm=True)
    fresh = build_policy(policy_preset("tiny"), seed=3)
    for a, b in ((loaded.expert, fresh.expert), (loaded.vlm, fresh.vlm)):
        sa, sb = a.state_dict(), b.state_dict()
        assert sa.keys() == sb.keys()
        assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert loaded.cfg == fresh.cfg and loaded.cfg.chunk_len == 32
    assert set(loaded.stats) == set(loaded.cfg.embodiments)
    # Another seed gives other weights; a re-save loads back identically.
    other = build_policy(policy_preset("tiny"), seed=4)
    assert not torch.equal(other.expert.out.weight, fresh.expert.out.weight)
    save_checkpoint(tmp_path / "b", loaded)
    again = load_checkpoint(tmp_path / "b")
    assert torch.equal(again.expert.out.weight, loaded.expert.out.weight)
    # Unknown keys fail loudly.
    cfg = json.loads((tmp_path / "a" / "config.json").read_text())
    cfg["expert"]["hiden"] = 3
    (tmp_path / "a" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ConfigError, match="did you mean 'hidden'"):
        load_checkpoint(tmp_path / "a")
    assert main(["--init", "tinny", "--out", str(tmp_path / "c")]) == 2
    # The serving temperature: old configs lack it (1); a checkpoint may set it, the service
    # uses it unless told otherwise, and a negative one is refused on load.
    from dataclasses import replace

    from tether_expert.service import PolicyService, ServiceConfig

    assert loaded.cfg.noise_scale == 1.0
    cold = replace(loaded, cfg=replace(loaded.cfg, noise_scale=0.0))
    save_checkpoint(tmp_path / "d", cold)
    cold = load_checkpoint(tmp_path / "d")
    assert cold.cfg.noise_scale == 0.0
    assert PolicyService(cold, ServiceConfig("tiny", "tiny")).noise_scale == 0.0
    assert PolicyService(cold, ServiceConfig("tiny", "tiny", noise_scale=0.5)).noise_scale == 0.5
    with pytest.raises(ValueError, match="num_steps 0: must be >= 1"):
        ServiceConfig("tiny", "tiny", num_steps=0)
    cfg = json.loads((tmp_path / "d" / "config.json").read_text())
    cfg["noise_scale"] = -1
    (tmp_path / "d" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ConfigError, match="noise_scale"):
        load_checkpoint(tmp_path / "d")
