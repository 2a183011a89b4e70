"""Canonical 80-dim vector <-> per-end-effector 40-dim tokens (MODEL.md section 2).

Each populated arm block (29 dims) becomes one token: dims 0..28 of the token, 11 reserved
zeros after it. The 22 shared reserved dims (58..79) have no token in this DiT and decode to 0.
"""

from __future__ import annotations

import numpy as np
import torch

CANONICAL_DIM = 80
ARM_DIMS = 29
N_ARM_BLOCKS = 2
GRIPPER_DIMS = (16, 16 + ARM_DIMS)  # gripper slot of each arm block


def arm_blocks(mask: np.ndarray) -> list[int]:
    """Arm blocks (0 = left/first, 1 = right/second) with any populated dim, in order."""
    m = np.asarray(mask, bool).reshape(CANONICAL_DIM)
    return [b for b in range(N_ARM_BLOCKS) if m[b * ARM_DIMS:(b + 1) * ARM_DIMS].any()]


def pack(x: torch.Tensor, blocks: list[int], token_dim: int) -> torch.Tensor:
    """[..., 80] -> [..., N_ee, token_dim]."""
    parts = [x[..., b * ARM_DIMS:(b + 1) * ARM_DIMS] for b in blocks]
    t = torch.stack(parts, -2)
    pad = token_dim - ARM_DIMS
    return torch.cat([t, t.new_zeros(*t.shape[:-1], pad)], -1) if pad else t


def unpack(t: torch.Tensor, blocks: list[int]) -> torch.Tensor:
    """[..., N_ee, token_dim] -> [..., 80] (unmodelled dims are 0)."""
    out = t.new_zeros(*t.shape[:-2], CANONICAL_DIM)
    for i, b in enumerate(blocks):
        out[..., b * ARM_DIMS:(b + 1) * ARM_DIMS] = t[..., i, :ARM_DIMS]
    return out


def modelled_dims(blocks: list[int]) -> np.ndarray:
    """bool [80]: dims that some token carries."""
    m = np.zeros(CANONICAL_DIM, bool)
    for b in blocks:
        m[b * ARM_DIMS:(b + 1) * ARM_DIMS] = True
    return m
