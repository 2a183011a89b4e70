"""The target token (`VlmConfig.target_token`): where the VLM thinks the named object is, as one
more language token for the action expert.

With the text first, the visual tokens can read the instruction, and an attention pool with
one learned query (`VisualPool`) learns to pick the named object's tokens (docs/training.md,
"Text first"). `named` reads the pooled feature and says where that object rests, in the
training targets' normalised units (x, y and its quarter-turn yaw features; training's
auxiliary loss teaches it, `tether_training.heads`). `embed` turns those four numbers into a
D-wide token that the encoder appends to its language tokens.

Why: session 8 measured that a text-first VLM points at the named cube on new scenes (99 %)
while the expert, fit to 140 layouts, did not reach it (the grasp median 9 cm away). Four
numbers that say where to go are a much smaller thing for the expert to learn to follow than
the same fact spread over the visual tokens. The prediction is detached before `embed`: the
token carries what the localisation loss taught, and the expert's loss cannot bend the
coordinates into something else.
"""

from __future__ import annotations

import math

import torch
from torch import nn

TARGET_DIM = 4   # x, y (normalised), and the quarter-turn yaw features


class VisualPool(nn.Module):
    """Attention pooling with one learned query: visual tokens [B, N, D] -> [B, D]. With the
    text first, the tokens can read the instruction, so one fixed query can learn to pick
    the named object's tokens."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.query = nn.Parameter(torch.randn(width) * 0.02)
        self.key = nn.Linear(width, width)
        self.scale = 1.0 / math.sqrt(width)

    def scores(self, tokens: torch.Tensor) -> torch.Tensor:
        """Attention logits [B, N] (what pointing trains to peak at the named cube)."""
        return self.key(tokens) @ self.query * self.scale

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        w = torch.softmax(self.scores(tokens), dim=1)
        return (w[..., None] * tokens).sum(1)


def named_head(width: int) -> nn.Module:
    """Pooled feature [B, D] -> the named object's normalised target [B, TARGET_DIM]."""
    return nn.Sequential(nn.Linear(width, 128), nn.GELU(), nn.Linear(128, TARGET_DIM))


class TargetToken(nn.Module):
    """Visual tokens of the current views [B, N, D] -> (target [B, 4], token [B, D])."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.pool = VisualPool(width)
        self.named = named_head(width)
        self.embed = nn.Sequential(nn.Linear(TARGET_DIM, width), nn.SiLU(),
                                   nn.Linear(width, width))

    def forward(self, visual: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        target = self.named(self.pool(visual))
        return target, self.token(target)

    def token(self, target: torch.Tensor) -> torch.Tensor:
        """The token of a (normalised) target [B, 4]: what the encoder serves, once a yaw
        reader has replaced the head's yaw features (tether_vlm.yaw_reader)."""
        return self.embed(target.detach())
