"""VLM encoder configuration and named presets (`tiny`, `full`, and their context variants)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from tether_vlm.configs import ConfigError, preset
from tether_vlm.yaw_reader import YawReaderConfig


@dataclass(frozen=True)
class VlmConfig:
    """Sizes of the Qwen3.5 backbone plus tether's image and history settings.

    `hidden` is D_vlm, the width of every feature the encoder returns.
    """

    name: str
    # Text (language model) tower.
    hidden: int
    layers: int
    heads: int
    kv_heads: int
    head_dim: int
    intermediate: int
    vocab_size: int
    # Qwen3.5 alternates Gated-DeltaNet ("linear_attention") and "full_attention" layers.
    full_attention_interval: int
    linear_key_heads: int
    linear_value_heads: int
    linear_head_dim: int
    mrope_section: tuple[int, ...]
    # Vision tower.
    vision_depth: int
    vision_hidden: int
    vision_intermediate: int
    vision_heads: int
    vision_position_embeddings: int
    patch_size: int = 16
    spatial_merge: int = 2
    # Every view is resized to image_size x image_size: a fixed token count per view keeps
    # the expert's cross-attention shapes (and latency) constant.
    image_size: int = 160
    # In-context adaptation (MODEL.md section 5). 0 = the context-free variant.
    context_chunks: int = 0
    context_steps: int = 16          # K: executed actions per context chunk
    context_action_tokens: int = 4   # K': tokens the action MLP emits per chunk
    rope_theta: float = 10_000_000.0
    # The prompt before the images, so that visual tokens can read the instruction
    # (tether_vlm.sequence). False is Qwen-VL's chat order, and every checkpoint before it.
    text_first: bool = False
    # One more language token: where the pooled visual tokens say the named object is
    # (tether_vlm.target). Needs text_first, since only then can visual tokens read the
    # instruction. False in every checkpoint before it.
    target_token: bool = False
    # Per platform, the units of the target token's (x, y): rows (platform, x offset, y offset,
    # x scale, y scale), metres, as training normalised them (tether_training.heads). With
    # them the encoder also returns the target in metres (VlmFeatures.target), for an expert
    # that reads it (ExpertConfig.target_input). Empty in every checkpoint before it.
    target_norms: tuple[tuple, ...] = ()
    # The named object's yaw read from the pixels around where the target head locates it
    # (tether_vlm.yaw_reader), in place of the head's own yaw. None in every checkpoint
    # before it; `tether train-yaw-reader` adds it.
    yaw_reader: YawReaderConfig | None = None

    def __post_init__(self) -> None:
        if self.target_token and not self.text_first:
            raise ConfigError("target_token needs text_first: with the images first, no visual "
                              "token can read which object the instruction names")
        for i, row in enumerate(self.target_norms):
            ok = (isinstance(row, tuple) and len(row) == 5 and isinstance(row[0], str) and
                  all(isinstance(v, (int, float)) and math.isfinite(v) for v in row[1:]) and
                  row[3] > 0 and row[4] > 0)
            if not ok:
                raise ConfigError(f"target_norms[{i}] = {row!r}: expected [platform, x offset, "
                                  "y offset, x scale > 0, y scale > 0] (finite numbers)")
        if self.target_norms and not self.target_token:
            raise ConfigError("target_norms without target_token: there is no target to scale")
        if self.yaw_reader is not None and not self.target_norms:
            raise ConfigError("yaw_reader needs target_norms: it places its crop at the "
                              "target's (x, y) in metres")
        if self.image_size % (self.patch_size * self.spatial_merge):
            raise ConfigError(f"image_size {self.image_size} must be a multiple of "
                              f"patch_size*spatial_merge = {self.patch_size * self.spatial_merge}")
        if self.context_chunks < 0 or self.context_steps < 1 or self.context_action_tokens < 1:
            raise ConfigError("context_chunks >= 0, context_steps >= 1, context_action_tokens >= 1")
        if 2 * sum(self.mrope_section) != int(self.head_dim * 0.25):
            raise ConfigError(f"mrope_section {self.mrope_section} must sum to head_dim*0.25/2 = "
                              f"{int(self.head_dim * 0.25) // 2}")

    def target_units(self, platform: str) -> tuple[float, float, float, float] | None:
        """(x offset, y offset, x scale, y scale) of `platform`'s target, or None."""
        for row in self.target_norms:
            if row[0] == platform:
                return tuple(float(v) for v in row[1:])
        return None

    @property
    def tokens_per_view(self) -> int:
        g = self.image_size // (self.patch_size * self.spatial_merge)
        return g * g


_TINY = VlmConfig(
    name="tiny", hidden=128, layers=2, heads=4, kv_heads=2, head_dim=32, intermediate=256,
    vocab_size=278, full_attention_interval=2, linear_key_heads=2, linear_value_heads=4,
    linear_head_dim=32, mrope_section=(2, 1, 1), vision_depth=2, vision_hidden=128,
    vision_intermediate=256, vision_heads=4, vision_position_embeddings=256, image_size=160)

# Qwen3.5-4B text/vision sizes (D_vlm = 2560). A checkpoint's own config.json wins over these.
_FULL = VlmConfig(
    name="full", hidden=2560, layers=32, heads=16, kv_heads=4, head_dim=256, intermediate=9216,
    vocab_size=248320, full_attention_interval=4, linear_key_heads=16, linear_value_heads=32,
    linear_head_dim=128, mrope_section=(11, 11, 10), vision_depth=24, vision_hidden=1024,
    vision_intermediate=4096, vision_heads=16, vision_position_embeddings=2304, image_size=448)

VLM_PRESETS: dict[str, VlmConfig] = {
    "tiny": _TINY,
    "tiny-context": VlmConfig(**{**_TINY.__dict__, "name": "tiny-context", "context_chunks": 2}),
    "full": _FULL,
    "full-context": VlmConfig(**{**_FULL.__dict__, "name": "full-context", "context_chunks": 4}),
}


def vlm_preset(name: str) -> VlmConfig:
    return preset(VLM_PRESETS, name, "VLM")
