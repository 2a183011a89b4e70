"""Training-only modules of the localisation heads (`train.aux_heads`); not in checkpoints."""

from __future__ import annotations

import math

import torch
from torch import nn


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
        """Attention logits [B, N] (what `--aux-point` trains to peak at the named cube)."""
        return self.key(tokens) @ self.query * self.scale

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        w = torch.softmax(self.scores(tokens), dim=1)
        return (w[..., None] * tokens).sum(1)
