"""Relative positional encodings of the DiT cross-attention (MODEL.md section 3).

Per 64-dim head: `cape_dims` (32) carry CaPE, a camera-pose encoding in 4x4 blocks, and the
rest carry RoPE over the temporal index. Both follow GTA / PRoPE: with a per-token group
element g (a matrix), queries get g^T, keys and values g^-1, and attention outputs g, so

    score_ij = q_i^T g_i g_j^-1 k_j,      out_i = sum_j a_ij g_i g_j^-1 v_j.

For CaPE g = T_cam_base (world -> camera), so g_i g_j^-1 = T_ci_cj: only relative camera
poses enter and a rigid transform applied to every camera at once cancels exactly.
For RoPE g = R(pos), an orthogonal rotation, so only pos_i - pos_j enters.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


def world_to_camera(t_base_cam: torch.Tensor, scale: float) -> torch.Tensor:
    """[..., 4, 4] T_base_cam -> T_cam_base with translation scaled (closed-form rigid inverse).

    Scaling every translation by one factor is conjugation by diag(s, s, s, 1), a group
    homomorphism, so relative poses (and the invariance) are preserved.
    """
    r = t_base_cam[..., :3, :3]
    t = t_base_cam[..., :3, 3:] * scale
    rt = r.transpose(-1, -2)
    out = torch.zeros_like(t_base_cam)
    out[..., :3, :3] = rt
    out[..., :3, 3:] = -rt @ t
    out[..., 3, 3] = 1.0
    return out


def camera_to_world(t_base_cam: torch.Tensor, scale: float) -> torch.Tensor:
    """Inverse of world_to_camera: T_base_cam with translation scaled."""
    out = t_base_cam.clone()
    out[..., :3, 3] = out[..., :3, 3] * scale
    return out


@dataclass
class SideEncoding:
    """Per-token group elements of one side (queries or keys) of an attention call.

    mat: [B, L, 4, 4] or None (identity on the CaPE dims, e.g. language tokens).
    For the query side `mat` = g (T_cam_base); for the key side `mat` = g^-1 (T_base_cam).
    cos/sin: [B, 1, L, rope/2] of the temporal angle.
    """

    mat: torch.Tensor | None
    cos: torch.Tensor
    sin: torch.Tensor


def rope_angles(pos: torch.Tensor, rope_dims: int, theta: float, dtype: torch.dtype
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """pos [B, L] -> cos, sin [B, 1, L, rope_dims/2] in `dtype`."""
    half = rope_dims // 2
    freqs = theta ** (-torch.arange(half, dtype=torch.float64, device=pos.device) / half)
    ang = pos.double()[..., None] * freqs
    return ang.cos()[:, None].to(dtype), ang.sin()[:, None].to(dtype)


def _rotate(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, sign: float) -> torch.Tensor:
    """R(sign * angle) applied to half-split pairs (a, b)."""
    a, b = x.chunk(2, -1)
    s = sin * sign
    return torch.cat([a * cos - b * s, a * s + b * cos], -1)


def _blocks(x: torch.Tensor, cape: int) -> torch.Tensor:
    """[B, h, L, ...cape] -> [B, h, L, cape/4, 4]."""
    return x[..., :cape].unflatten(-1, (cape // 4, 4))


def encode_query(q: torch.Tensor, enc: SideEncoding, cape: int) -> torch.Tensor:
    """q [B, h, L, hd] -> g^T q (CaPE part), R(-pos) q (RoPE part)."""
    cam = q[..., :cape]
    if enc.mat is not None:
        cam = torch.einsum("blji,bhlnj->bhlni", enc.mat.to(q.dtype), _blocks(q, cape)).flatten(-2)
    return torch.cat([cam, _rotate(q[..., cape:], enc.cos, enc.sin, -1.0)], -1)


def encode_key(k: torch.Tensor, enc: SideEncoding, cape: int) -> torch.Tensor:
    """k or v [B, h, L, hd] -> g^-1 k (CaPE part; enc.mat already holds g^-1), R(-pos) k."""
    cam = k[..., :cape]
    if enc.mat is not None:
        cam = torch.einsum("blij,bhlnj->bhlni", enc.mat.to(k.dtype), _blocks(k, cape)).flatten(-2)
    return torch.cat([cam, _rotate(k[..., cape:], enc.cos, enc.sin, -1.0)], -1)


def decode_output(o: torch.Tensor, enc: SideEncoding, cape: int) -> torch.Tensor:
    """Attention output [B, h, L, hd] -> g o (CaPE part; enc is the query side), R(+pos) o."""
    cam = o[..., :cape]
    if enc.mat is not None:
        cam = torch.einsum("blij,bhlnj->bhlni", enc.mat.to(o.dtype), _blocks(o, cape)).flatten(-2)
    return torch.cat([cam, _rotate(o[..., cape:], enc.cos, enc.sin, 1.0)], -1)
