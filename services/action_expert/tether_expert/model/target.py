"""The target input (`ExpertConfig.target_input`): the VLM's target, re-expressed per arm in the
axes the actions are in.

The VLM's target token says where the named object rests: (x, y) in the robot base frame and
its quarter-turn yaw features. Session 16 measured that an expert fed only that token (as one
more language token) learned in 2400 steps to point the VLM at the cube to 2.0 cm, but not to
reach it: the arm stopped a median 9.8 cm away. Turning a base-frame point into a reach needs
the arm's pose, and end-effector actions are deltas in the reference camera's axes, which turn
with the wrist. Both are geometry, not something to learn from 140 demonstrations, so they are
computed here: the horizontal offset from the reference camera to the target, rotated into that
camera's axes, and the target's yaw relative to the camera's. A reach is then close to copying
this offset into the action's translation slots.

Features per arm (6): offset in camera axes (3, in units of 20 cm), (cos, sin) of 4 x (object
yaw - camera yaw), and a present flag. With no target (flag 0) every feature is 0.
"""

from __future__ import annotations

import torch
from torch import nn

FEATURE_DIM = 6
OFFSET_UNIT_M = 0.2   # offsets up to about 0.6 m on the tables here -> |feature| <~ 3


def target_features(target: torch.Tensor, present: torch.Tensor, refs: torch.Tensor
                    ) -> torch.Tensor:
    """target [B, 4] (x, y metres, cos 4 yaw, sin 4 yaw), present [B] bool, refs [B, N_ee, 4, 4]
    (T_base_cam of each arm's reference camera) -> features [B, N_ee, FEATURE_DIM]."""
    dtype = refs.dtype
    target = target.to(dtype)
    rot, trans = refs[..., :3, :3], refs[..., :3, 3]                   # [B, N, 3, 3], [B, N, 3]
    d = torch.zeros_like(trans)
    d[..., :2] = target[:, None, :2] - trans[..., :2]                  # horizontal only
    offset = (rot.transpose(-1, -2) @ d[..., None]).squeeze(-1) / OFFSET_UNIT_M
    # The camera's yaw: where its x axis points in the base frame's horizontal plane.
    yaw = torch.atan2(rot[..., 1, 0], rot[..., 0, 0])                  # [B, N]
    c4, s4 = torch.cos(4 * yaw), torch.sin(4 * yaw)
    tc, ts = target[:, None, 2], target[:, None, 3]
    rel = torch.stack([tc * c4 + ts * s4, ts * c4 - tc * s4], -1)      # 4 (object - camera)
    flag = present.to(dtype)[:, None, None].expand(-1, refs.shape[1], 1)
    return torch.cat([offset, rel, torch.ones_like(flag)], -1) * flag


def target_mlp(width: int) -> nn.Module:
    """The MLP from the features to an addition to the arm's state token. Torch's default
    init, not the expert's small one: six numbers through two 0.02-std layers would move the
    arm token by about 1e-5 and start out unheard."""
    return nn.Sequential(nn.Linear(FEATURE_DIM, width), nn.SiLU(), nn.Linear(width, width))
