"""The action expert: a flow-matching Diffusion Transformer (MODEL.md sections 1 and 3).

Token sequence: [learnable queries | N_ee state tokens | H x N_ee noisy action tokens].
Each block: adaLN self-attention over the whole sequence, adaLN cross-attention to the VLM
(even blocks: visual tokens, odd blocks: language tokens) with CaPE + temporal RoPE, adaLN
SwiGLU FFN. Conditioning per token = timestep + end-effector type + calibration flag.
Inputs at masked dims are zeroed before the network and outputs at masked dims are zero, so
masked dims can neither influence nor appear in a prediction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from tether_expert.model.cape import (
    SideEncoding, camera_to_world, decode_output, encode_key, encode_query, rope_angles,
    world_to_camera,
)
from tether_expert.model.config import ExpertConfig
from tether_expert.model.target import FEATURE_DIM, target_features, target_mlp

N_EE_TYPES = 6  # END_EFFECTOR_TYPE_* codebook incl. UNSPECIFIED (used by query tokens)


@dataclass
class ExpertContext:
    """Everything the expert conditions on, batched (B samples with the same N_ee).

    Poses are T_base_cam (OpenCV camera frame); ignored (identity) where calibrated == 0.
    """

    state: torch.Tensor          # [B, N_ee, 40] normalised, packed
    token_mask: torch.Tensor     # [B, N_ee, 40] 1 = populated dim
    ee_types: torch.Tensor       # [B, N_ee] long
    calibrated: torch.Tensor     # [B] long (0/1)
    visual: torch.Tensor         # [B, N_vis, D_vlm]
    visual_coords: torch.Tensor  # [B, N_vis, 2] normalised patch centres
    visual_camera: torch.Tensor  # [B, N_vis] long, index into camera_poses
    camera_poses: torch.Tensor   # [B, N_cam, 4, 4]
    reference_poses: torch.Tensor  # [B, N_ee, 4, 4]
    language: torch.Tensor       # [B, N_lang, D_vlm]
    state_mask: torch.Tensor | None = None      # [B, N_ee, 40]; None = token_mask
    visual_valid: torch.Tensor | None = None    # [B, N_vis] bool (padding in a batch)
    language_valid: torch.Tensor | None = None  # [B, N_lang] bool
    # The VLM's target (VlmFeatures.target), read with ExpertConfig.target_input:
    target: torch.Tensor | None = None          # [B, 4] x, y (m, base), cos/sin 4 yaw
    target_present: torch.Tensor | None = None  # [B] bool; None: wherever target is set


@dataclass
class Prepared:
    """Per-observation work done once and reused by every denoising step."""

    static_tokens: torch.Tensor  # [B, Nq + N_ee, D] query + state tokens
    cond_static: torch.Tensor    # [B, L, D] ee-type + flag embedding per token
    token_mask: torch.Tensor
    cross_kv: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]]  # per block k, v, mask
    q_vis: SideEncoding
    q_lang: SideEncoding
    n_ee: int


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device) / half)
    a = (t.float()[:, None] * 1000.0) * freqs[None]
    return torch.cat([a.cos(), a.sin()], -1).to(t.dtype if t.is_floating_point() else torch.float32)


class SwiGLU(nn.Module):
    def __init__(self, d: int, hidden: int) -> None:
        super().__init__()
        self.w1 = nn.Linear(d, hidden)
        self.w3 = nn.Linear(d, hidden)
        self.w2 = nn.Linear(hidden, d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.w2(F.silu(self.w1(x)) * self.w3(x))


class Block(nn.Module):
    def __init__(self, cfg: ExpertConfig, index: int) -> None:
        super().__init__()
        d = cfg.hidden
        self.cfg = cfg
        self.visual = index % 2 == 0  # even blocks: visual tokens; odd: language tokens
        self.norm1 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(d, 3 * d)
        self.self_out = nn.Linear(d, d)
        self.norm2 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.cross_q = nn.Linear(d, d)
        self.cross_kv = nn.Linear(cfg.d_vlm, 2 * d)
        self.cross_out = nn.Linear(d, d)
        self.norm3 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.ffn = SwiGLU(d, cfg.ffn_hidden)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(d, 9 * d))

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        b, l, _ = x.shape
        return x.view(b, l, self.cfg.heads, self.cfg.head_dim).transpose(1, 2)

    def _merge(self, x: torch.Tensor) -> torch.Tensor:
        b, h, l, hd = x.shape
        return x.transpose(1, 2).reshape(b, l, h * hd)

    def prepare_kv(self, tokens: torch.Tensor, enc: SideEncoding, valid: torch.Tensor | None):
        k, v = self.cross_kv(tokens).chunk(2, -1)
        cape = self.cfg.cape_dims
        mask = valid[:, None, None, :] if valid is not None else None
        return encode_key(self._heads(k), enc, cape), encode_key(self._heads(v), enc, cape), mask

    def forward(self, x: torch.Tensor, c: torch.Tensor, kv, q_enc: SideEncoding) -> torch.Tensor:
        m = self.ada(c).chunk(9, -1)
        h = self.norm1(x) * (1 + m[1]) + m[0]
        q, k, v = (self._heads(t) for t in self.qkv(h).chunk(3, -1))
        x = x + m[2] * self.self_out(self._merge(F.scaled_dot_product_attention(q, k, v)))
        h = self.norm2(x) * (1 + m[4]) + m[3]
        cape = self.cfg.cape_dims
        q = encode_query(self._heads(self.cross_q(h)), q_enc, cape)
        ck, cv, mask = kv
        o = F.scaled_dot_product_attention(q, ck, cv, attn_mask=mask)
        x = x + m[5] * self.cross_out(self._merge(decode_output(o, q_enc, cape)))
        h = self.norm3(x) * (1 + m[7]) + m[6]
        return x + m[8] * self.ffn(h)


class ActionExpert(nn.Module):
    def __init__(self, cfg: ExpertConfig) -> None:
        super().__init__()
        d = cfg.hidden
        self.cfg = cfg
        self.action_in = nn.Linear(cfg.token_dim, d)
        self.state_mlp = nn.Sequential(nn.Linear(cfg.token_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.queries = nn.Parameter(torch.empty(cfg.n_query_tokens, d))
        self.pos_emb = nn.Embedding(cfg.chunk_len + 1, d)  # 0: state, 1 + i: action i
        self.t_mlp = nn.Sequential(nn.Linear(256, d), nn.SiLU(), nn.Linear(d, d))
        self.ee_emb = nn.Embedding(N_EE_TYPES, d)
        self.flag_emb = nn.Embedding(2, d)
        self.intrinsics = nn.Linear(2, cfg.d_vlm)  # patch coords -> added to image tokens
        self.blocks = nn.ModuleList(Block(cfg, i) for i in range(cfg.depth))
        self.final_norm = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.final_ada = nn.Sequential(nn.SiLU(), nn.Linear(d, 2 * d))
        self.out = nn.Linear(d, cfg.token_dim)
        self.apply(self._init)
        nn.init.normal_(self.queries, std=0.02)
        if cfg.target_input:   # last, so the other weights draw the same init either way
            self.target_mlp = target_mlp(d)

    @staticmethod
    def _init(m: nn.Module) -> None:
        # Small random init everywhere (no adaLN-Zero): an untrained checkpoint must still
        # depend on every input, or the masking / invariance / RTC tests would be vacuous.
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=0.02)
            nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, std=0.02)

    # -- geometry -------------------------------------------------------------------------
    def _token_layout(self, n_ee: int, device) -> tuple[torch.Tensor, torch.Tensor]:
        """(temporal index, end-effector index) of every sequence token; queries use arm 0."""
        h, nq = self.cfg.chunk_len, self.cfg.n_query_tokens
        pos = torch.cat([torch.zeros(nq + n_ee, dtype=torch.long, device=device),
                         torch.arange(1, h + 1, device=device).repeat_interleave(n_ee)])
        ee = torch.cat([torch.zeros(nq, dtype=torch.long, device=device),
                        torch.arange(n_ee, device=device),
                        torch.arange(n_ee, device=device).repeat(h)])
        return pos, ee

    def prepare(self, ctx: ExpertContext) -> Prepared:
        cfg = self.cfg
        b, n_ee, _ = ctx.state.shape
        dtype, dev = ctx.state.dtype, ctx.state.device
        pos, ee_idx = self._token_layout(n_ee, dev)
        eye = torch.eye(4, dtype=dtype, device=dev)
        calib = ctx.calibrated.bool()[:, None, None, None]
        cams = torch.where(calib, ctx.camera_poses.to(dtype), eye)
        refs = torch.where(calib, ctx.reference_poses.to(dtype), eye)
        s = cfg.cape_translation_scale

        # Query side: each token carries its arm's reference camera (queries: arm 0's).
        g_tok = world_to_camera(refs, s)[:, ee_idx]                       # [B, L, 4, 4]
        cos, sin = rope_angles(pos[None].expand(b, -1), cfg.rope_dims, cfg.rope_theta, dtype)
        q_vis = SideEncoding(g_tok, cos, sin)
        q_lang = SideEncoding(None, cos, sin)  # language has no camera: RoPE only

        # Key side: image tokens carry their own camera; all VLM tokens sit at time 0.
        n_vis, n_lang = ctx.visual.shape[1], ctx.language.shape[1]
        vis_cam = torch.gather(cams, 1, ctx.visual_camera[..., None, None].expand(-1, -1, 4, 4))
        zc, zs = rope_angles(torch.zeros(b, n_vis, device=dev), cfg.rope_dims, cfg.rope_theta, dtype)
        k_vis = SideEncoding(camera_to_world(vis_cam, s), zc, zs)
        lc, ls = rope_angles(torch.zeros(b, n_lang, device=dev), cfg.rope_dims, cfg.rope_theta, dtype)
        k_lang = SideEncoding(None, lc, ls)
        visual = ctx.visual.to(dtype) + self.intrinsics(ctx.visual_coords.to(dtype))
        language = ctx.language.to(dtype)
        cross_kv = [blk.prepare_kv(visual, k_vis, ctx.visual_valid) if blk.visual
                    else blk.prepare_kv(language, k_lang, ctx.language_valid)
                    for blk in self.blocks]

        # State and action masks differ (6D rotation in the state, rotation vector in actions).
        state = ctx.state * (ctx.token_mask if ctx.state_mask is None else ctx.state_mask)
        if not cfg.state_input:
            state = torch.zeros_like(state)
        arm = self.state_mlp(state) + self.pos_emb.weight[0]
        if cfg.target_input:
            arm = arm + self.target_mlp(self._target_features(ctx, refs))
        static = torch.cat([self.queries[None].expand(b, -1, -1).to(dtype), arm], 1)
        ee_type = torch.cat([torch.zeros(b, cfg.n_query_tokens, dtype=torch.long, device=dev),
                             ctx.ee_types, ctx.ee_types.repeat(1, cfg.chunk_len)], 1)
        cond = self.ee_emb(ee_type) + self.flag_emb(ctx.calibrated.long())[:, None]
        return Prepared(static, cond, ctx.token_mask, cross_kv, q_vis, q_lang, n_ee)

    @staticmethod
    def _target_features(ctx: ExpertContext, refs: torch.Tensor) -> torch.Tensor:
        """[B, N_ee, FEATURE_DIM] from the context's target (zeros where it has none)."""
        b = refs.shape[0]
        if ctx.target is None:
            return refs.new_zeros(b, refs.shape[1], FEATURE_DIM)
        present = (ctx.target_present if ctx.target_present is not None
                   else torch.ones(b, dtype=torch.bool, device=refs.device))
        target = torch.where(present[:, None], ctx.target.to(refs.dtype), 0.0)
        return target_features(target, present, refs)

    def velocity(self, prep: Prepared, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """x_t [B, H, N_ee, 40] at flow time t [B] -> velocity [B, H, N_ee, 40]."""
        cfg = self.cfg
        b, h, n_ee, _ = x_t.shape
        mask = prep.token_mask[:, None]
        act = self.action_in(x_t * mask) + self.pos_emb.weight[1:h + 1, None]
        x = torch.cat([prep.static_tokens, act.reshape(b, h * n_ee, -1)], 1)
        c = prep.cond_static + self.t_mlp(timestep_embedding(t, 256).to(x.dtype))[:, None]
        for blk, kv in zip(self.blocks, prep.cross_kv):
            x = blk(x, c, kv, prep.q_vis if blk.visual else prep.q_lang)
        n_static = cfg.n_query_tokens + n_ee
        shift, scale = self.final_ada(c[:, n_static:]).chunk(2, -1)
        y = self.out(self.final_norm(x[:, n_static:]) * (1 + scale) + shift)
        return y.view(b, h, n_ee, -1) * mask

    def forward(self, ctx: ExpertContext, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self.velocity(self.prepare(ctx), x_t, t)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
