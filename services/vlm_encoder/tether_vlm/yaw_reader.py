"""The yaw reader (`VlmConfig.yaw_reader`): the named object's yaw, read from the pixels around
where the target head says it is.

Why (sessions 40-41, docs/training-history.md): served the true yaw, a yaw-anchored expert
closes the ALOHA gripper within a few degrees of the cube's faces; the VLM's own yaw stays a
guess. Its visual tokens are 32 px wide, and the cube is about 8 px wide in the 224-px top
view: the trunk's tokens, and any head trained on them, read the yaw to 17 deg at best (a
guess scores 22.5). The pixels do say it: the cube's edges are plainly turned in a 24-px crop.
So the head's position places a crop, and a small convolutional net reads the yaw from the
crop at full resolution (a fovea): 1.4 deg median on held-out scene views, half of them with
the open hand over the cube (`tether train-yaw-reader`, docs/training.md).

Serving: the head's (x, y) is projected into the reader's camera with the calibration the
request carries (`VlmEncodeRequest.cameras`; the camera must be fixed in the base), at the
height objects rest at, and the crop around that pixel gives (cos 4 yaw, sin 4 yaw). They
replace the head's yaw features, in the served target and in the target token both. The crop
follows the head's position, so the object read is the one the instruction names.

With `refine_position` (session 48) the reader also reads where in the crop the object's centre
is (px from the crop's centre), and the served (x, y) moves there: the point of the rest-height
plane under that pixel. The head's tokens place the UR5e's cube a median 2.4 cm off, 3-4 px of
its oblique `front` view, and the crop sees the cube's edges at the pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from tether_vlm.configs import ConfigError


class YawReaderError(ValueError):
    """A request a yaw reader cannot read: its camera missing, not fixed, or the point behind."""


@dataclass(frozen=True)
class YawReaderConfig:
    camera: str = "top"          # the view it reads (a camera fixed in the robot base)
    crop: int = 24               # px: the square read around the object's pixel
    rest_height: float = 0.02    # m: the height (base frame) the object's centre rests at
    channels: int = 32
    refine_position: bool = False   # also read the object's offset in the crop (px)

    def __post_init__(self) -> None:
        if not self.camera:
            raise ConfigError("yaw_reader.camera: a camera name is needed")
        if self.crop < 8 or self.crop % 4:
            raise ConfigError(f"yaw_reader.crop {self.crop}: a multiple of 4, at least 8 px")
        if self.channels < 1:
            raise ConfigError(f"yaw_reader.channels {self.channels}: at least 1")
        if not math.isfinite(self.rest_height):
            raise ConfigError(f"yaw_reader.rest_height {self.rest_height}: not finite")


@dataclass(frozen=True)
class Camera:
    """What the reader needs of a CameraInfo: pinhole intrinsics and T_base_camera (OpenCV)."""

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    t_base_cam: np.ndarray | None   # 4x4; None when the camera is not fixed in the base

    @classmethod
    def from_proto(cls, info) -> "Camera":
        k = info.intrinsics
        t = None
        if info.mount.WhichOneof("mount") == "fixed_in_base":
            p = info.mount.fixed_in_base
            t = pose_matrix((p.rotation.w, p.rotation.x, p.rotation.y, p.rotation.z),
                            (p.translation.x, p.translation.y, p.translation.z))
        return cls(name=info.name, width=int(k.width), height=int(k.height), fx=k.fx, fy=k.fy,
                   cx=k.cx, cy=k.cy, t_base_cam=t)

    def pixel(self, point: np.ndarray) -> np.ndarray:
        """Normalised image coordinates (u, v) of a base-frame point; pixel centres at
        integers (OpenCV), so (0, 0) is the image's corner (as `dataset.cube_pixels`)."""
        if self.t_base_cam is None:
            raise YawReaderError(f"camera {self.name!r} is not fixed in the robot base: the "
                                 f"yaw reader cannot project into it")
        if self.width <= 0 or self.height <= 0 or self.fx <= 0 or self.fy <= 0:
            raise YawReaderError(f"camera {self.name!r}: intrinsics {self.width}x{self.height} "
                                 f"fx={self.fx} fy={self.fy} are not a calibration")
        if not np.isfinite(point).all():
            raise YawReaderError(f"the object's position {list(point)} is not finite")
        r, t = self.t_base_cam[:3, :3], self.t_base_cam[:3, 3]
        x, y, z = r.T @ (np.asarray(point, np.float64) - t)
        if z <= 1e-3:
            raise YawReaderError(f"camera {self.name!r}: the object at {np.round(point, 3)} "
                                 f"is behind it")
        return np.array([(self.fx * x / z + self.cx + 0.5) / self.width,
                         (self.fy * y / z + self.cy + 0.5) / self.height])

    def ground_point(self, uv: np.ndarray, z: float) -> np.ndarray:
        """Base-frame (x, y) of the point at height `z` that normalised (u, v) sees: the
        inverse of `pixel` on that plane. YawReaderError when the ray misses it."""
        if self.t_base_cam is None:
            raise YawReaderError(f"camera {self.name!r} is not fixed in the robot base: the "
                                 f"yaw reader cannot project from it")
        r, t = self.t_base_cam[:3, :3], self.t_base_cam[:3, 3]
        ray = r @ np.array([(uv[0] * self.width - 0.5 - self.cx) / self.fx,
                            (uv[1] * self.height - 0.5 - self.cy) / self.fy, 1.0])
        if abs(ray[2]) < 1e-9 or (z - t[2]) / ray[2] <= 0:
            raise YawReaderError(f"camera {self.name!r}: pixel {np.round(uv, 3)} does not see "
                                 f"the plane z={z:.3f} m")
        return (t + ray * (z - t[2]) / ray[2])[:2]


def pose_matrix(wxyz, xyz) -> np.ndarray:
    """4x4 from a (w, x, y, z) quaternion (normalised here) and a translation."""
    q = np.asarray(wxyz, np.float64)
    n = float(np.linalg.norm(q))
    if not math.isfinite(n) or n < 1e-9 or not np.isfinite(xyz).all():
        raise YawReaderError(f"camera pose q={list(wxyz)} t={list(xyz)} is not a pose")
    w, x, y, z = q / n
    m = np.eye(4)
    m[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                 [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                 [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    m[:3, 3] = xyz
    return m


def crop_at(image: np.ndarray, uv: np.ndarray, size: int) -> np.ndarray:
    """The size x size uint8 square of `image` [H, W, 3] centred on normalised (u, v); what
    lies outside the image is black (an object near the edge is still read)."""
    h, w = image.shape[:2]
    half = size // 2
    cx, cy = (int(c) for c in crop_centre_px((h, w), uv))
    out = np.zeros((size, size, 3), np.uint8)
    x0, y0 = cx - half, cy - half
    sx0, sy0 = max(x0, 0), max(y0, 0)
    sx1, sy1 = min(x0 + size, w), min(y0 + size, h)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = image[sy0:sy1, sx0:sx1]
    return out


def _conv(c_in: int, c_out: int, stride: int = 1) -> list[nn.Module]:
    # batch norm: without it, 400 steps on 360 scenes stayed at 19 deg; with it, 1.1 deg
    return [nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1), nn.BatchNorm2d(c_out),
            nn.GELU()]


OFFSET_UNITS_PX = 4.0   # the reader's raw offset outputs are px / this (about unit scale)


class YawReader(nn.Module):
    """Crops [B, S, S, 3] uint8 -> raw (cos 4 yaw, sin 4 yaw) [B, 2], and with refine_position
    the object's centre's offset from the crop's centre, (du, dv) / OFFSET_UNITS_PX, after
    them [B, 4]. Stride-1 convolutions first, so the cube's edges are seen at the pixel; two
    stride-2 stages; a flattened map (not a pooled one: where in the crop the cube sits
    matters)."""

    def __init__(self, cfg: YawReaderConfig) -> None:
        super().__init__()
        c = cfg.channels
        side = cfg.crop // 4
        self.net = nn.Sequential(
            *_conv(3, c), *_conv(c, c), *_conv(c, 2 * c, 2), *_conv(2 * c, 2 * c),
            *_conv(2 * c, c, 2),
            nn.Flatten(), nn.Linear(c * side * side, 64), nn.GELU(),
            nn.Linear(64, 4 if cfg.refine_position else 2))

    def forward(self, crops: torch.Tensor) -> torch.Tensor:
        x = crops.permute(0, 3, 1, 2).float() / 255.0 - 0.5
        return self.net(x)


def crop_centre_px(image_hw: tuple[int, int], uv: np.ndarray) -> np.ndarray:
    """Where `crop_at` centres its crop, in px of the image (u * W, v * H; the crop's centre
    is a pixel corner)."""
    h, w = image_hw
    return np.array([round(uv[0] * w), round(uv[1] * h)], np.float64)


def refined_xy(camera: Camera, uv: np.ndarray, raw_offset: np.ndarray, crop: int,
               rest_height: float) -> np.ndarray:
    """Base-frame (x, y) of the object a refining reader saw: its raw offset outputs [2] from
    the centre of the crop placed at `uv`, clipped to the crop (the object it read is inside
    it), on the plane the object rests on."""
    off = np.clip(np.asarray(raw_offset, np.float64) * OFFSET_UNITS_PX, -crop / 2, crop / 2)
    px = crop_centre_px((camera.height, camera.width), uv) + off
    return camera.ground_point(px / (camera.width, camera.height), rest_height)


REFINE_PASSES = 2   # a refining reader reads again where it first saw the object, centred


def read_at(reader: "YawReader", image: np.ndarray, camera: Camera, uv: np.ndarray,
            cfg: YawReaderConfig) -> tuple[np.ndarray | None, np.ndarray]:
    """(base-frame (x, y) the reader saw the object at, or None when it does not refine; unit
    (cos 4 yaw, sin 4 yaw)) from the crop of `image` placed at normalised `uv`. A refining
    reader's second pass is centred on its first answer, where it was trained best."""
    device = next(reader.parameters()).device
    xy = None
    for _ in range(REFINE_PASSES if cfg.refine_position else 1):
        crop = crop_at(image, uv, cfg.crop)
        with torch.inference_mode():
            raw = reader(torch.from_numpy(crop[None]).to(device)).float().cpu().numpy()[0]
        if cfg.refine_position:
            xy = refined_xy(camera, uv, raw[2:], cfg.crop, cfg.rest_height)
            uv = camera.pixel(np.array([xy[0], xy[1], cfg.rest_height]))
    return xy, unit_features(raw[:2])


def unit_features(raw: np.ndarray) -> np.ndarray:
    """Raw reader outputs [..., 2] -> unit (cos 4 yaw, sin 4 yaw), the norm every training
    target has (a zero output reads as yaw 0)."""
    raw = np.asarray(raw, np.float32)
    n = np.linalg.norm(raw, axis=-1, keepdims=True)
    unit = np.where(n > 1e-6, raw / np.maximum(n, 1e-6), np.array([1.0, 0.0], np.float32))
    return unit.astype(np.float32)


def find_camera(cameras: list[Camera], name: str) -> int:
    """Index of the reader's camera among the request's, or a YawReaderError that says what
    the request had."""
    for i, c in enumerate(cameras):
        if c.name == name:
            return i
    have = ", ".join(repr(c.name) for c in cameras) or "none"
    raise YawReaderError(f"the checkpoint's yaw reader reads camera {name!r}, and the request's "
                         f"cameras (VlmEncodeRequest.cameras) are {have}")
