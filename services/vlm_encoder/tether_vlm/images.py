"""Images -> Qwen-VL patch rows, without the (slow, general) HF processor.

The layout reproduces Qwen2VLImageProcessor for a single image (temporal patch = the frame
repeated), which a test checks against transformers; it is done here in torch because the
processor alone costs more than the whole tiny forward pass.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

TEMPORAL_PATCH = 2
# Qwen3-VL / Qwen3.5 normalise with mean = std = 0.5.
MEAN = 0.5
STD = 0.5


def to_patches(images: list[np.ndarray], size: int, patch: int, merge: int
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """uint8 HxWx3 images (any size) -> (pixel rows [sum(g*g), 3*2*p*p], grid_thw [n, 3])."""
    rows = []
    g = size // patch
    for img in images:
        a = np.asarray(img)
        if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
            raise ValueError(f"image must be uint8 HxWx3, got {a.dtype} {list(a.shape)}")
        x = torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1)[None].float()
        if x.shape[-2:] != (size, size):
            x = F.interpolate(x, size=(size, size), mode="bicubic", align_corners=False,
                              antialias=True)
        x = ((x / 255.0) - MEAN) / STD
        x = x.expand(TEMPORAL_PATCH, -1, -1, -1)  # [tp, C, H, W]
        x = x.reshape(1, TEMPORAL_PATCH, 3, g // merge, merge, patch, g // merge, merge, patch)
        x = x.permute(0, 3, 6, 4, 7, 2, 1, 5, 8)
        rows.append(x.reshape(g * g, 3 * TEMPORAL_PATCH * patch * patch))
    grid = torch.tensor([[1, g, g]] * len(images), dtype=torch.long)
    return torch.cat(rows, 0), grid


def patch_coords(size: int, patch: int, merge: int) -> np.ndarray:
    """Normalised (u, v) in [0, 1] of each merged token's centre, in the LLM's token order
    (row-major over the merged grid)."""
    n = size // (patch * merge)
    c = (np.arange(n, dtype=np.float32) + 0.5) / n
    v, u = np.meshgrid(c, c, indexing="ij")
    return np.stack([u.ravel(), v.ravel()], axis=1)
