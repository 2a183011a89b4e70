"""The vlm_encoder process: serves tether/vlm/<model>/encode (VlmEncodeRequest -> VlmFeatures)."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import numpy as np
import torch
from tether_bus import Bus, ReplyError
from tether_schemas import ErrorCode
from tether_schemas.tensors import TensorError, from_tensor, to_tensor
from tether_schemas.v1.policy_pb2 import VlmEncodeRequest, VlmFeatures

from tether_vlm.images import ImageDecodeError, decode_image
from tether_vlm.model import CANONICAL_DIM, HeldTargetError, History, VlmEncoder
from tether_vlm.prompt import Prompt
from tether_vlm.yaw_reader import Camera, YawReaderError

log = logging.getLogger("tether.vlm")
INVALID = ErrorCode.ERROR_CODE_INVALID_ARGUMENT


def parse_history(req: VlmEncodeRequest) -> list[History]:
    out = []
    for i, h in enumerate(req.history):
        where = f"history[{i}]"
        try:
            state = np.asarray(from_tensor(h.state, field=f"{where}.state"), np.float32)
            acts = np.asarray(from_tensor(h.actions, field=f"{where}.actions"), np.float32)
        except TensorError as e:
            raise ReplyError(INVALID, str(e)) from None
        if state.shape != (CANONICAL_DIM,):
            raise ReplyError(INVALID, f"{where}.state: shape {list(state.shape)}, expected [80]")
        if acts.ndim != 2 or acts.shape[1] != CANONICAL_DIM or len(acts) == 0:
            raise ReplyError(INVALID, f"{where}.actions: shape {list(acts.shape)}, expected [K, 80]")
        if not (np.isfinite(state).all() and np.isfinite(acts).all()):
            raise ReplyError(INVALID, f"{where}: NaN/inf in state or actions")
        try:
            imgs = tuple(decode_image(m, field=f"{where}.images[{j}]")
                         for j, m in enumerate(h.images))
        except ImageDecodeError as e:
            raise ReplyError(INVALID, str(e)) from None
        out.append(History(images=imgs, state=state, actions=acts))
    return out


class VlmService:
    """Cheap to construct; `start` declares the queryable and the liveliness token."""

    def __init__(self, encoder: VlmEncoder, model_id: str) -> None:
        self.encoder = encoder
        self.model_id = model_id
        self._lock = threading.Lock()  # one forward pass at a time (2 CPU cores / one GPU)
        self._bus: Bus | None = None
        self.served = 0

    def handle(self, req: VlmEncodeRequest) -> VlmFeatures:
        if not req.images:
            raise ReplyError(ErrorCode.ERROR_CODE_MISSING_CAMERA, "VlmEncodeRequest.images is empty")
        try:
            images = [decode_image(m, field=f"images[{i}]") for i, m in enumerate(req.images)]
        except ImageDecodeError as e:
            raise ReplyError(INVALID, str(e)) from None
        history = parse_history(req)
        if req.cameras and len(req.cameras) != len(images):
            raise ReplyError(INVALID, f"VlmEncodeRequest: {len(req.cameras)} cameras for "
                                      f"{len(images)} images (one each, in order, or none)")
        for i, (im, cam) in enumerate(zip(req.images, req.cameras)):
            if im.camera and im.camera != cam.name:
                raise ReplyError(INVALID, f"VlmEncodeRequest: images[{i}] is camera "
                                          f"{im.camera!r}, cameras[{i}] is {cam.name!r}")
        held = None
        if req.HasField("held_target"):
            try:
                held = from_tensor(req.held_target, field="held_target")
            except TensorError as e:
                raise ReplyError(INVALID, str(e)) from None
        t0 = time.perf_counter()
        try:
            cameras = [Camera.from_proto(c) for c in req.cameras]
            with self._lock:
                out = self.encoder.encode(images, Prompt.from_proto(req.prompt), history,
                                          cameras=cameras, held_target=held)
        except YawReaderError as e:
            raise ReplyError(INVALID, f"yaw reader: {e}") from None
        except HeldTargetError as e:
            raise ReplyError(INVALID, f"VlmEncodeRequest.{e}") from None
        ms = (time.perf_counter() - t0) * 1e3
        self.served += 1
        log.debug("encoded %d views + %d history in %.1f ms", len(images), len(history), ms)
        reply = VlmFeatures(
            visual_tokens=to_tensor(out.visual_tokens.astype(np.float32)),
            visual_camera_index=to_tensor(out.visual_camera_index.astype(np.int32)),
            visual_patch_coords=to_tensor(out.visual_patch_coords.astype(np.float32)),
            language_tokens=to_tensor(out.language_tokens.astype(np.float32)),
            model_id=self.model_id, encode_ms=ms)
        if out.target is not None:
            reply.target.CopyFrom(to_tensor(out.target.astype(np.float32)))
        reply.header.trace_id = req.header.trace_id
        reply.header.robot_id = req.header.robot_id
        return reply

    def warm_up(self, views: int = 3, rounds: int = 2) -> float:
        """Run the first forward passes before announcing readiness (they are several times
        slower: allocator and kernel selection), so that "ready" means "answers at speed"."""
        n = self.encoder.cfg.image_size
        black = [np.zeros((n, n, 3), np.uint8)] * views
        t0 = time.perf_counter()
        with self._lock:
            for _ in range(rounds):
                self.encoder.encode(black, Prompt(instruction="warm up"), [])
        return (time.perf_counter() - t0) * 1e3

    def start(self, bus: Bus) -> None:
        self._bus = bus
        log.info("warm-up: %.0f ms", self.warm_up())
        bus.queryable("encode", VlmEncodeRequest, VlmFeatures, self.handle, model=self.model_id)
        bus.liveliness_token("vlm_encoder")
        log.info("vlm_encoder %s ready (D_vlm=%d, %d tokens/view)", self.model_id,
                 self.encoder.cfg.hidden, self.encoder.cfg.tokens_per_view)

    def stop(self) -> None:
        if self._bus is not None:
            self._bus.close()
            self._bus = None


def load_encoder(model: str, checkpoint: Path | None, hf_backbone: Path | None, seed: int,
                 device: str) -> VlmEncoder:
    """From a tether checkpoint, from a HF Qwen3.5 dir (sizes from its config.json, weights
    assigned without a random init first), or a seeded random init of a preset."""
    from tether_vlm.config import vlm_preset
    from tether_vlm.model import (
        build_encoder, config_from_hf, load_encoder_weights, vlm_config_from_checkpoint,
    )
    from tether_vlm.tokenizer import Tokenizer

    if checkpoint is not None:
        enc = load_encoder_weights(checkpoint, vlm_config_from_checkpoint(checkpoint),
                                   device=device)
        if hf_backbone is not None:
            enc.load_hf_backbone(hf_backbone)
        return enc
    if hf_backbone is not None:
        cfg = config_from_hf(hf_backbone, vlm_preset(model))
        torch.manual_seed(seed)
        with torch.device("meta"):
            enc = VlmEncoder(cfg, Tokenizer.from_dir(hf_backbone))
        enc.load_hf_backbone(hf_backbone)
        return enc.to(device).eval()
    return build_encoder(vlm_preset(model), seed=seed, device=device)
