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
        x = torch.from_numpy(np.array(a)).permute(2, 0, 1)[None].float()  # copy: may be read-only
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


class ImageDecodeError(ValueError):
    """An Image message does not hold a decodable frame."""


def decode_image(msg, *, field: str = "image") -> np.ndarray:
    """tether.v1.Image (JPEG, PNG, RGB8, MONO8) -> uint8 HxWx3."""
    import io

    from PIL import Image as PILImage
    from tether_schemas.v1.robot_pb2 import ImageEncoding

    enc = msg.encoding
    if enc in (ImageEncoding.IMAGE_ENCODING_JPEG, ImageEncoding.IMAGE_ENCODING_PNG):
        try:
            with PILImage.open(io.BytesIO(msg.data)) as im:
                return np.asarray(im.convert("RGB"))
        except Exception as e:  # Pillow raises many types for corrupt data
            raise ImageDecodeError(f"{field} ({msg.camera!r}): cannot decode "
                                   f"{ImageEncoding.Name(enc)}: {e}") from None
    if enc in (ImageEncoding.IMAGE_ENCODING_RGB8, ImageEncoding.IMAGE_ENCODING_MONO8):
        ch = 3 if enc == ImageEncoding.IMAGE_ENCODING_RGB8 else 1
        n = msg.width * msg.height * ch
        if n == 0 or len(msg.data) != n:
            raise ImageDecodeError(f"{field} ({msg.camera!r}): {len(msg.data)} bytes for "
                                   f"{msg.width}x{msg.height}x{ch}")
        a = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width, ch)
        return np.repeat(a, 3, 2) if ch == 1 else a
    raise ImageDecodeError(f"{field} ({msg.camera!r}): unsupported encoding {enc}")


def resize_rgb(a: np.ndarray, size: int) -> np.ndarray:
    """uint8 HxWx3 -> size x size (Pillow bicubic); a no-op at the right size."""
    if a.shape[:2] == (size, size):
        return a
    from PIL import Image as PILImage

    return np.asarray(PILImage.fromarray(a).resize((size, size), PILImage.BICUBIC))


def rgb8_message(a: np.ndarray, camera: str = ""):
    """uint8 HxWx3 -> tether.v1.Image (RGB8, raw)."""
    from tether_schemas.v1.robot_pb2 import Image, ImageEncoding

    a = np.ascontiguousarray(a, np.uint8)
    return Image(camera=camera, encoding=ImageEncoding.IMAGE_ENCODING_RGB8, width=a.shape[1],
                 height=a.shape[0], data=a.tobytes())
