"""Flow sampling and Real-Time Chunking guidance (RTC.md) on a real (untrained) tiny DiT.

Tolerances are in normalised action units (the model's space; [-1, 1] spans q01..q99).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tether_expert.model import ActionExpert, expert_preset
from tether_expert.normalize import NormStats
from tether_expert.sampling import (
    PolicyInputs, RtcConfig, SamplingError, align_prefix, guidance_weight, sample, soft_mask,
)

torch.set_num_threads(2)
CFG = expert_preset("tiny")
H = CFG.chunk_len
PREFIX_TOL = 0.1   # max |new - Y| over the frozen prefix, normalised units
D, S = 4, 10       # delay and execution horizon used below


@pytest.fixture(scope="module")
def model() -> ActionExpert:
    torch.manual_seed(3)
    return ActionExpert(CFG).eval()


def bimanual_mask() -> np.ndarray:
    m = np.zeros(80, bool)
    m[0:17] = True
    m[29:46] = True
    return m


def make_inputs(rng: np.random.Generator, mask: np.ndarray, n_ee: int) -> PolicyInputs:
    eye = np.stack([np.eye(4)] * 3)
    return PolicyInputs(
        state=np.where(mask, rng.uniform(-0.8, 0.8, 80), 0.0), mask=mask,
        ee_types=(1,) if n_ee == 1 else (2, 3), calibrated=True,
        visual_tokens=rng.normal(size=(75, CFG.d_vlm)).astype(np.float32),
        visual_camera_index=np.repeat(np.arange(3), 25),
        visual_patch_coords=rng.random((75, 2)).astype(np.float32),
        language_tokens=rng.normal(size=(40, CFG.d_vlm)).astype(np.float32),
        camera_poses=eye, reference_poses=eye[:n_ee])


def smooth_chunk(rng: np.random.Generator, mask: np.ndarray, n: int) -> np.ndarray:
    """A plausible previous chunk: smooth per-dim trajectories inside [-0.8, 0.8]."""
    t = np.linspace(0, 1, n)[:, None]
    ph, fr = rng.uniform(0, 6, 80), rng.uniform(0.5, 2, 80)
    return np.where(mask, 0.8 * np.sin(ph + fr * t * np.pi), 0.0).astype(np.float32)


def test_soft_mask_matches_spec_example():
    # RTC.md's example (rounded there): W ~ [1, 1, 0.49, 0.19, 0.04, 0, 0, 0].
    w = soft_mask(8, 2, 3)
    np.testing.assert_allclose(w, [1, 1, 0.49, 0.19, 0.04, 0, 0, 0], atol=3e-3)
    c = np.array([3, 2, 1]) / 4
    np.testing.assert_allclose(w[2:5], c * (np.exp(c) - 1) / (np.e - 1), rtol=1e-12)
    assert soft_mask(8, 2, 3, "hard").tolist() == [1, 1, 0, 0, 0, 0, 0, 0]
    lin = soft_mask(8, 2, 3, "linear")
    np.testing.assert_allclose(lin[2:5], [0.75, 0.5, 0.25])
    assert soft_mask(8, 7, 3).tolist() == [1] * 5 + [0] * 3  # d clamped to H - s


def test_guidance_weight():
    assert guidance_weight(0.0, 5.0) == 5.0
    assert guidance_weight(0.5, 5.0) == pytest.approx(2.0)
    assert guidance_weight(0.5, 1.0) == 1.0
    assert guidance_weight(0.9, 5.0) == 5.0


def test_align_prefix_by_absolute_step_and_pad_with_last():
    prefix = np.arange(5 * 80, dtype=np.float32).reshape(5, 80)
    y = align_prefix(prefix, prefix_start_step=100, chunk_step=103, h=6)
    np.testing.assert_array_equal(y[0], prefix[3])
    np.testing.assert_array_equal(y[1], prefix[4])
    for i in range(2, 6):  # past the prefix: the last known action, never zeros
        np.testing.assert_array_equal(y[i], prefix[4])


@pytest.mark.parametrize("n_ee", [1, 2])
def test_naive_sample_shapes_and_masks(model, n_ee):
    rng = np.random.default_rng(n_ee)
    mask = bimanual_mask() if n_ee == 2 else np.r_[np.ones(17, bool), np.zeros(63, bool)]
    inp = make_inputs(rng, mask, n_ee)
    a = sample(model, inp, NormStats.identity(), seed=0)
    assert a.shape == (H, 80) and a.dtype == np.float32
    assert (a[:, ~mask] == 0).all()
    assert np.isfinite(a).all() and np.abs(a[:, mask]).max() > 0
    np.testing.assert_array_equal(a, sample(model, inp, NormStats.identity(), seed=0))
    assert not np.array_equal(a, sample(model, inp, NormStats.identity(), seed=1))


def test_noise_scale_is_a_temperature(model):
    """noise_scale multiplies the initial noise: 1 is the default sample, 0 is one
    deterministic chunk whatever the seed, and between them the chunk lies between; a
    negative or non-finite scale is refused."""
    rng = np.random.default_rng(5)
    mask = np.r_[np.ones(17, bool), np.zeros(63, bool)]
    inp = make_inputs(rng, mask, 1)
    ident = NormStats.identity()
    np.testing.assert_array_equal(sample(model, inp, ident, seed=0),
                                  sample(model, inp, ident, seed=0, noise_scale=1.0))
    zero = [sample(model, inp, ident, seed=s, noise_scale=0.0) for s in (0, 1)]
    np.testing.assert_array_equal(zero[0], zero[1])
    np.testing.assert_array_equal(zero[0], sample(model, inp, ident,
                                                  noise=np.zeros((H, 80))))
    spread = {k: np.std([sample(model, inp, ident, seed=s, noise_scale=k)[:, mask]
                         for s in range(6)], axis=0).mean() for k in (0.5, 1.0)}
    assert 0 < spread[0.5] < spread[1.0], spread
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(SamplingError, match="noise_scale"):
            sample(model, inp, ident, seed=0, noise_scale=bad)


def _run(model, inp, stats, prev_start, chunk_step, prefix, noise, **kw):
    rtc = RtcConfig(prefix=prefix, prefix_start_step=prev_start, delay_steps=D,
                    execution_horizon=S, **kw)
    return sample(model, inp, stats, chunk_step=chunk_step, rtc=rtc, noise=noise)


@pytest.mark.parametrize("jacobian", ["vjp", "identity"])
@pytest.mark.parametrize("schedule", ["exp", "linear", "hard"])
def test_rtc_prefix_matches_and_boundary_is_smooth(model, jacobian, schedule):
    rng = np.random.default_rng(7)
    mask = bimanual_mask()
    inp = make_inputs(rng, mask, 2)
    stats = NormStats.identity()
    old = smooth_chunk(rng, mask, H)
    # The old chunk started at step 200; the new observation is taken at step 203, so the
    # remainder sent by the smoother starts at 203 and is aligned by absolute step.
    k = 203
    prefix, start = old[3:], 203
    noise = rng.normal(size=(H, 80))
    naive = sample(model, inp, stats, noise=noise, chunk_step=k)
    new = _run(model, inp, stats, start, k, prefix, noise, schedule=schedule, jacobian=jacobian)
    y = align_prefix(prefix, start, k, H)
    err = np.abs(new[:D] - y[:D])[:, mask].max()
    naive_err = np.abs(naive[:D] - y[:D])[:, mask].max()
    assert err < PREFIX_TOL, f"prefix error {err:.3f}"
    assert naive_err > 5 * PREFIX_TOL
    if schedule != "hard":  # a hard mask leaves index D unguided (why RTC prefers soft)
        # Boundary: where execution switches (index D), the jump from the old plan.
        jump = np.abs(new[D] - y[D])[mask].mean()
        naive_jump = np.abs(naive[D] - y[D])[mask].mean()
        assert jump < 0.5 * naive_jump, (jump, naive_jump)
    assert (new[:, ~mask] == 0).all()


def test_beta_to_zero_is_naive_sampling(model):
    rng = np.random.default_rng(8)
    mask = bimanual_mask()
    inp = make_inputs(rng, mask, 2)
    stats = NormStats.identity()
    noise = rng.normal(size=(H, 80))
    prefix = smooth_chunk(rng, mask, H)
    naive = sample(model, inp, stats, noise=noise)
    for jac in ("vjp", "identity"):
        tiny_beta = _run(model, inp, stats, 0, 0, prefix, noise, beta=1e-7, jacobian=jac)
        np.testing.assert_allclose(tiny_beta, naive, atol=1e-5)


def test_masked_dims_untouched_by_guidance(model):
    rng = np.random.default_rng(9)
    mask = np.r_[np.ones(17, bool), np.zeros(63, bool)]  # single arm
    inp = make_inputs(rng, mask, 1)
    stats = NormStats.identity()
    noise = rng.normal(size=(H, 80))
    prefix = smooth_chunk(rng, mask, H)
    junk = prefix + np.where(mask, 0.0, rng.normal(size=prefix.shape) * 100).astype(np.float32)
    a = _run(model, inp, stats, 0, 0, prefix, noise)
    b = _run(model, inp, stats, 0, 0, junk, noise)
    np.testing.assert_array_equal(a[:, ~mask], 0)
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_short_prefix_is_padded_with_last_action(model):
    rng = np.random.default_rng(10)
    mask = bimanual_mask()
    inp = make_inputs(rng, mask, 2)
    stats = NormStats.identity()
    noise = rng.normal(size=(H, 80))
    prefix = 0.4 * smooth_chunk(rng, mask, 2) + 0.5 * mask  # far from 0 (the zero-pad bug)
    rtc = RtcConfig(prefix=prefix, prefix_start_step=50, delay_steps=6, execution_horizon=S)
    a = sample(model, inp, stats, chunk_step=50, rtc=rtc, noise=noise)
    np.testing.assert_allclose(a[2:6][:, mask], np.repeat(prefix[-1:], 4, 0)[:, mask],
                               atol=PREFIX_TOL)


def test_guidance_in_normalised_space(model):
    """With non-trivial stats, guidance still matches the prefix in canonical units."""
    rng = np.random.default_rng(11)
    mask = bimanual_mask()
    inp = make_inputs(rng, mask, 2)
    q01 = rng.uniform(-3, -1, 80)
    stats = NormStats(q01, q01 + rng.uniform(1, 4, 80))
    norm = smooth_chunk(rng, mask, H)
    prefix = np.where(mask, stats.unnormalize(norm), 0.0).astype(np.float32)
    noise = rng.normal(size=(H, 80))
    a = _run(model, inp, stats, 0, 0, prefix, noise)
    an = stats.normalize(a, clip=False)
    assert np.abs(an[:D] - norm[:D])[:, mask].max() < PREFIX_TOL


def test_bad_rtc_inputs_rejected():
    with pytest.raises(SamplingError):
        RtcConfig(prefix=np.zeros((3, 79)), prefix_start_step=0, delay_steps=1,
                  execution_horizon=4)
    with pytest.raises(SamplingError):
        RtcConfig(prefix=np.full((3, 80), np.nan), prefix_start_step=0, delay_steps=1,
                  execution_horizon=4)
    with pytest.raises(SamplingError):
        RtcConfig(prefix=np.zeros((3, 80)), prefix_start_step=0, delay_steps=1,
                  execution_horizon=4, schedule="cosine")


def test_relative_joints_are_measured_from_the_state(model):
    """An expert with relative_joints models joint slots as (action - state): with zero
    velocity and zero noise it serves the state itself there (hold still), where the
    absolute expert serves the middle of the range; other dims stay absolute."""
    import dataclasses

    rng = np.random.default_rng(11)
    mask = bimanual_mask()
    inp = make_inputs(rng, mask, 2)
    still = {}
    for rel in (False, True):
        m = ActionExpert(dataclasses.replace(CFG, relative_joints=rel)).eval()
        torch.nn.init.zeros_(m.out.weight)
        torch.nn.init.zeros_(m.out.bias)
        still[rel] = sample(m, inp, NormStats.identity(), noise=np.zeros((H, 80)))
    joints = np.zeros(80, bool)
    joints[0:7] = joints[29:36] = True
    np.testing.assert_allclose(still[True][:, joints], np.broadcast_to(inp.state[joints],
                                                                       (H, joints.sum())), atol=1e-6)
    assert (still[True][:, ~joints] == 0).all() and (still[False] == 0).all()
    # RTC guidance runs in the model's (relative) space: the absolute prefix still holds.
    rel = ActionExpert(dataclasses.replace(CFG, relative_joints=True)).eval()
    rel.load_state_dict(model.state_dict())
    old = smooth_chunk(rng, mask, H)
    noise = rng.normal(size=(H, 80))
    new = _run(rel, inp, NormStats.identity(), 203, 203, old[3:], noise, jacobian="identity")
    err = np.abs(new[:D] - align_prefix(old[3:], 203, 203, H)[:D])[:, mask].max()
    assert err < PREFIX_TOL, f"prefix error {err:.3f}"
