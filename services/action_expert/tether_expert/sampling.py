"""Flow-matching sampling with optional Real-Time Chunking guidance (MODEL.md 6, RTC.md).

Euler integration from noise (tau = 0) to data (tau = 1) in the normalised action space of
the embodiment. With RTC, each step also pulls the one-step clean estimate towards the
remainder Y of the previous chunk on the dims the embodiment populates:

    v = f(A, tau);  A_hat = A + (1 - tau) v;  e = W * mask * (Y - A_hat)
    g = e^T dA_hat/dA  (VJP through the network, or e for the identity shortcut)
    w = min(beta, (tau^2 + (1 - tau)^2) / (tau (1 - tau)));  A <- A + (v + w g) / n
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from tether_expert.anchor import anchor_offset, turn_chunk, yaw_turns
from tether_expert.model.dit import ActionExpert, ExpertContext
from tether_expert.model.packing import CANONICAL_DIM, arm_blocks, pack, unpack
from tether_expert.normalize import NormStats, clip_normalized, relative_dims

SCHEDULES = ("exp", "linear", "hard")
JACOBIANS = ("vjp", "identity")


class SamplingError(ValueError):
    """Inputs to `sample` are inconsistent (shapes, dims, NaN)."""


@dataclass(frozen=True)
class RtcConfig:
    """Guidance towards the previous chunk. `prefix` is canonical (unnormalised) [n, 80]:
    row j is the action planned for absolute step prefix_start_step + j."""

    prefix: np.ndarray
    prefix_start_step: int
    delay_steps: int
    execution_horizon: int
    schedule: str = "exp"        # exp | linear | hard
    jacobian: str = "vjp"        # vjp | identity
    beta: float = 5.0

    def __post_init__(self) -> None:
        p = np.asarray(self.prefix, np.float32)
        if p.ndim != 2 or p.shape[1] != CANONICAL_DIM or len(p) == 0:
            raise SamplingError(f"rtc prefix must be [n>=1, 80], got {list(p.shape)}")
        if not np.isfinite(p).all():
            raise SamplingError("rtc prefix contains NaN/inf")
        if self.schedule not in SCHEDULES:
            raise SamplingError(f"rtc schedule {self.schedule!r} not in {SCHEDULES}")
        if self.jacobian not in JACOBIANS:
            raise SamplingError(f"rtc jacobian {self.jacobian!r} not in {JACOBIANS}")
        if self.delay_steps < 0 or self.execution_horizon < 0 or not self.beta >= 0:
            raise SamplingError("delay_steps, execution_horizon, beta must be >= 0")
        object.__setattr__(self, "prefix", p)


@dataclass(frozen=True)
class PolicyInputs:
    """One observation, in the expert's terms. Poses are T_base_cam, OpenCV camera frame."""

    state: np.ndarray                # float [80] canonical
    mask: np.ndarray                 # bool [80] action dims the embodiment populates
    ee_types: tuple[int, ...]        # END_EFFECTOR_TYPE per populated arm block, in order
    calibrated: bool
    visual_tokens: np.ndarray        # [N_vis, D_vlm]
    visual_camera_index: np.ndarray  # [N_vis]
    visual_patch_coords: np.ndarray  # [N_vis, 2]
    language_tokens: np.ndarray      # [N_lang, D_vlm]
    camera_poses: np.ndarray         # [N_cam, 4, 4]
    reference_poses: np.ndarray      # [N_ee, 4, 4]
    state_mask: np.ndarray | None = None  # bool [80] state dims; None = `mask`
    blocks: tuple[int, ...] = field(default=())  # filled from the masks when empty
    target: np.ndarray | None = None      # [4] VlmFeatures.target; None = the VLM sent none


def soft_mask(h: int, d: int, s: int, schedule: str = "exp") -> np.ndarray:
    """W[i] over chunk index i (RTC.md): 1 for i < d, decaying to 0 at H - s, 0 after."""
    end = h - s
    d = min(d, end)
    w = np.zeros(h, np.float64)
    w[:max(d, 0)] = 1.0
    if schedule == "hard":
        return w
    for i in range(max(d, 0), max(end, 0)):
        c = (end - i) / (end - d + 1)
        w[i] = c * (math.e ** c - 1) / (math.e - 1) if schedule == "exp" else c
    return w


def guidance_weight(tau: float, beta: float) -> float:
    if tau <= 0.0 or tau >= 1.0:
        return beta
    return min(beta, (tau ** 2 + (1 - tau) ** 2) / (tau * (1 - tau)))


def align_prefix(prefix: np.ndarray, prefix_start_step: int, chunk_step: int, h: int
                 ) -> np.ndarray:
    """Y[i] = the prefix action for absolute step chunk_step + i. Steps past the prefix's end
    repeat its last action (never zeros: zero decodes to the dataset middle), steps before its
    start repeat its first."""
    j = np.arange(h) + (int(chunk_step) - int(prefix_start_step))
    return prefix[np.clip(j, 0, len(prefix) - 1)]


def build_context(inp: PolicyInputs, stats: NormStats, token_dim: int,
                  dtype: torch.dtype = torch.float32, relative: bool = False,
                  anchor: bool = False, carry: bool = False, height: bool = False,
                  receiver: str = ""
                  ) -> tuple[ExpertContext, list[int], np.ndarray | None]:
    """The expert's context, its arm blocks, and the normalised offset [80] that the modelled
    chunk is measured from (None when it would be 0): with `relative`, the state at the
    relative joint slots; with `anchor` / `carry`, the anchored translation shift of open /
    closed arms, with `height` their height too, with `receiver` the dual-arm side that never
    reaches (`tether_expert.anchor`)."""
    mask = np.asarray(inp.mask, bool).reshape(-1)
    smask = mask if inp.state_mask is None else np.asarray(inp.state_mask, bool).reshape(-1)
    state = np.asarray(inp.state, np.float64).reshape(-1)
    if mask.shape != (CANONICAL_DIM,) or state.shape != (CANONICAL_DIM,) or \
            smask.shape != (CANONICAL_DIM,):
        raise SamplingError(f"state and masks must have 80 dims, got {state.shape} / {mask.shape}")
    if not np.isfinite(state[smask]).all():
        raise SamplingError("state has NaN/inf at populated dims")
    blocks = list(inp.blocks) or arm_blocks(mask | smask)
    if not blocks:
        raise SamplingError("mask populates no arm block")
    if len(inp.ee_types) != len(blocks):
        raise SamplingError(f"{len(inp.ee_types)} end-effector types for {len(blocks)} arm tokens")
    refs = np.asarray(inp.reference_poses, np.float64)
    if refs.shape != (len(blocks), 4, 4):
        raise SamplingError(f"reference_poses must be [{len(blocks)}, 4, 4], got {list(refs.shape)}")
    target = None
    if inp.target is not None:
        target = np.asarray(inp.target, np.float64).reshape(-1)
        if target.shape != (4,) or not np.isfinite(target).all():
            raise SamplingError(f"target must be 4 finite numbers, got {target.tolist()}")
    state_n = np.where(smask, stats.normalize(np.where(smask, state, 0.0)), 0.0)
    offset = np.where(relative_dims(mask, smask), state_n, 0.0) if relative else None
    if anchor or carry:
        shift = anchor_offset(state, state_n, target, refs, bool(inp.calibrated), blocks,
                              *stats.action_range(), reach=anchor, carry=carry, height=height,
                              ee_types=inp.ee_types, receiver=receiver)
        offset = np.where(mask, shift, 0.0) + (0.0 if offset is None else offset)

    def t(x, dt=dtype):
        return torch.as_tensor(np.array(x), dtype=dt)[None]  # copy: inputs may be read-only

    maskf = mask.astype(np.float32)
    ctx = ExpertContext(
        state=pack(t(state_n), blocks, token_dim),
        token_mask=pack(t(maskf), blocks, token_dim),
        state_mask=pack(t(smask.astype(np.float32)), blocks, token_dim),
        ee_types=t(np.asarray(inp.ee_types, np.int64), torch.long),
        calibrated=torch.tensor([int(bool(inp.calibrated))]),
        visual=t(inp.visual_tokens), visual_coords=t(inp.visual_patch_coords),
        visual_camera=t(np.asarray(inp.visual_camera_index, np.int64), torch.long),
        camera_poses=t(inp.camera_poses), reference_poses=t(refs),
        language=t(inp.language_tokens),
        target=None if target is None else t(target))
    return ctx, blocks, offset


def anchor_turns(inp: PolicyInputs, stats: NormStats, blocks: list[int], receiver: str,
                 carry: bool = False) -> list[float] | None:
    """Per arm block, the turn ExpertConfig.anchor_yaw models that arm's rotation from
    (`tether_expert.anchor.yaw_turns`: reaching arms to the target's yaw, with `carry`,
    ExpertConfig.anchor_carry, carrying arms to yaw 0); None where no arm is turned. `inp` is
    checked by build_context first."""
    state = np.asarray(inp.state, np.float64).reshape(-1)
    smask = np.asarray(inp.mask if inp.state_mask is None else inp.state_mask, bool).reshape(-1)
    state_n = np.where(smask, stats.normalize(np.where(smask, state, 0.0)), 0.0)
    target = None if inp.target is None else np.asarray(inp.target, np.float64)
    turns = yaw_turns(state, state_n, target, blocks, inp.ee_types, carry=carry,
                      receiver=receiver)
    return turns if any(turns) else None


def valid_noise_scale(scale: float) -> bool:
    """A sampling temperature `sample` accepts: finite and >= 0."""
    return math.isfinite(scale) and scale >= 0


def sample(model: ActionExpert, inp: PolicyInputs, stats: NormStats, *, num_steps: int = 4,
           chunk_step: int = 0, rtc: RtcConfig | None = None, noise: np.ndarray | None = None,
           seed: int | None = None, noise_scale: float = 1.0) -> np.ndarray:
    """One action chunk, canonical float32 [H, 80]; zeros at dims the mask leaves out.

    `noise` ([H, 80], standard normal) or `seed` fixes the initial sample. `noise_scale`
    multiplies it (a sampling temperature): below 1 the chunk moves toward the flow's
    average one, which trades the variety of the demonstrations for repeatable precision;
    0 makes sampling deterministic.
    """
    if not valid_noise_scale(noise_scale):
        raise SamplingError(f"noise_scale {noise_scale}: must be finite and >= 0")
    cfg = model.cfg
    h = cfg.chunk_len
    dtype = next(model.parameters()).dtype
    ctx, blocks, offset = build_context(inp, stats, cfg.token_dim, dtype,
                                        relative=cfg.relative_joints,
                                        anchor=cfg.anchor_target, carry=cfg.anchor_carry,
                                        height=cfg.anchor_height,
                                        receiver=cfg.anchor_receiver)
    turns = anchor_turns(inp, stats, blocks, cfg.anchor_receiver, cfg.anchor_carry) \
        if cfg.anchor_yaw else None
    mask80 = np.asarray(inp.mask, bool)
    if noise is None:
        g = torch.Generator().manual_seed(seed) if seed is not None else None
        noise_t = torch.randn(1, h, CANONICAL_DIM, generator=g, dtype=dtype)
    else:
        noise_t = torch.as_tensor(np.asarray(noise), dtype=dtype).reshape(1, h, CANONICAL_DIM)
    tmask = ctx.token_mask[:, None]                                 # [1, 1, N_ee, 40]
    a = pack(noise_t * noise_scale, blocks, cfg.token_dim) * tmask

    y = w_idx = None
    if rtc is not None:
        y80 = align_prefix(rtc.prefix, rtc.prefix_start_step, chunk_step, h)
        if turns is not None:       # the prefix in the frame the chunk is modelled in
            y80 = turn_chunk(y80, turns, inp.reference_poses, bool(inp.calibrated), blocks, -1.0)
        y_n = np.where(mask80, stats.normalize_action(np.where(mask80, y80, 0.0)), 0.0)
        if offset is not None:
            y_n = y_n - offset
        y = pack(torch.as_tensor(y_n, dtype=dtype)[None], blocks, cfg.token_dim) * tmask
        w = soft_mask(h, rtc.delay_steps, rtc.execution_horizon, rtc.schedule)
        w_idx = torch.as_tensor(w, dtype=dtype)[None, :, None, None] * tmask

    # no_grad, not inference_mode: the VJP variant reuses these tensors under autograd.
    with torch.no_grad():
        prep = model.prepare(ctx)
    dt = 1.0 / num_steps
    for i in range(num_steps):
        tau = i * dt
        t = torch.full((1,), tau, dtype=dtype)
        if rtc is None or rtc.beta == 0.0:
            with torch.inference_mode():
                v = model.velocity(prep, a, t)
            a = a + dt * v
            continue
        wt = guidance_weight(tau, rtc.beta)
        if rtc.jacobian == "identity":
            with torch.inference_mode():
                v = model.velocity(prep, a, t)
                a_hat = a + (1.0 - tau) * v
                g = w_idx * (y - a_hat)
        else:
            with torch.enable_grad():
                a_req = a.detach().requires_grad_(True)
                v = model.velocity(prep, a_req, t)
                a_hat = a_req + (1.0 - tau) * v
                e = (w_idx * (y - a_hat)).detach()
                (g,) = torch.autograd.grad(a_hat, a_req, grad_outputs=e)
            v, g = v.detach(), g.detach()
        a = (a + dt * (v + wt * g)) * tmask
    out_n = unpack(a, blocks)[0].detach().cpu().numpy().astype(np.float64)
    if offset is not None:
        out_n = out_n + offset
    out = stats.unnormalize_action(clip_normalized(out_n))
    if turns is not None:
        out = turn_chunk(out, turns, inp.reference_poses, bool(inp.calibrated), blocks, 1.0)
    return np.where(mask80, out, 0.0).astype(np.float32)
