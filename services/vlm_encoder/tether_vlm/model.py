"""The VLM half of the policy: a Qwen3.5 backbone plus the in-context history tokens.

Input: current views, the structured prompt, optional execution history (MODEL.md sections
1, 4, 5). Output: last-layer hidden states split into visual tokens of the current views (with
camera index and patch coordinates) and language tokens (prompt text + history tokens, and with
`target_token` one more: where the VLM locates the named object, `tether_vlm.target`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from tether_vlm.config import VlmConfig
from tether_vlm.images import patch_coords, to_patches
from tether_vlm.prompt import Prompt, prompt_text
from tether_vlm.sequence import request_sequence
from tether_vlm.target import TargetToken
from tether_vlm.tokenizer import Tokenizer
from tether_vlm.yaw_reader import Camera, YawReader, YawReaderError, find_camera, read_at

log = logging.getLogger("tether.vlm")

CANONICAL_DIM = 80


class HeldTargetError(ValueError):
    """A request's held target that this encoder cannot serve (no target token, no units for
    the platform) or that is not 4 finite values."""


@dataclass(frozen=True)
class History:
    """One executed context chunk h = (o_h, s_h, a_h), state/actions in normalised units."""

    images: tuple[np.ndarray, ...]  # uint8 HxWx3 frames seen at the chunk's start
    state: np.ndarray               # float32 [80]
    actions: np.ndarray             # float32 [K, 80] (any K >= 1; resampled to context_steps)


@dataclass(frozen=True)
class VlmOutput:
    visual_tokens: np.ndarray        # float32 [N_vis, D]
    visual_camera_index: np.ndarray  # int32 [N_vis]
    visual_patch_coords: np.ndarray  # float32 [N_vis, 2]
    language_tokens: np.ndarray      # float32 [N_lang, D] (the target token last, if any)
    # float32 [4]: the target token's (x, y) in metres in the robot base frame and its
    # (cos 4 yaw, sin 4 yaw), where the config has the platform's units (target_norms)
    target: np.ndarray | None = None


def qwen_config(cfg: VlmConfig, tok: Tokenizer):
    """transformers Qwen3_5Config for our sizes; special ids come from the tokenizer."""
    from transformers import Qwen3_5Config

    n = cfg.full_attention_interval
    layer_types = ["full_attention" if (i + 1) % n == 0 else "linear_attention"
                   for i in range(cfg.layers)]
    s = tok.special
    return Qwen3_5Config(
        text_config=dict(
            vocab_size=max(cfg.vocab_size, tok.vocab_size), hidden_size=cfg.hidden,
            intermediate_size=cfg.intermediate, num_hidden_layers=cfg.layers,
            num_attention_heads=cfg.heads, num_key_value_heads=cfg.kv_heads,
            head_dim=cfg.head_dim, linear_num_key_heads=cfg.linear_key_heads,
            linear_num_value_heads=cfg.linear_value_heads,
            linear_key_head_dim=cfg.linear_head_dim, linear_value_head_dim=cfg.linear_head_dim,
            layer_types=layer_types, max_position_embeddings=32768, pad_token_id=s.pad,
            rope_parameters=dict(rope_type="default", rope_theta=cfg.rope_theta,
                                 partial_rotary_factor=0.25,
                                 mrope_section=list(cfg.mrope_section), mrope_interleaved=True)),
        vision_config=dict(
            depth=cfg.vision_depth, hidden_size=cfg.vision_hidden,
            intermediate_size=cfg.vision_intermediate, num_heads=cfg.vision_heads,
            out_hidden_size=cfg.hidden, num_position_embeddings=cfg.vision_position_embeddings,
            patch_size=cfg.patch_size, spatial_merge_size=cfg.spatial_merge,
            temporal_patch_size=2),
        image_token_id=s.image_pad, video_token_id=s.video_pad,
        vision_start_token_id=s.vision_start, vision_end_token_id=s.vision_end)


class HistoryTokens(nn.Module):
    """t_h^s = MLP_s(s_h) + e_h ;  t_h^{a,0..K'-1} = reshape(MLP_a(flatten(a_h))) + e_h + e_slot."""

    def __init__(self, cfg: VlmConfig) -> None:
        super().__init__()
        d, k, kp = cfg.hidden, cfg.context_steps, cfg.context_action_tokens
        self.k, self.kp, self.d = k, kp, d
        self.state_mlp = nn.Sequential(nn.Linear(CANONICAL_DIM, d), nn.SiLU(), nn.Linear(d, d))
        self.action_mlp = nn.Sequential(nn.Linear(k * CANONICAL_DIM, d), nn.SiLU(),
                                        nn.Linear(d, kp * d))
        self.chunk_emb = nn.Embedding(max(cfg.context_chunks, 1), d)
        self.slot_emb = nn.Embedding(kp, d)

    def forward(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """states [C, 80], actions [C, K, 80] -> tokens [C * (1 + K'), D], chunk-major."""
        c = states.shape[0]
        e_h = self.chunk_emb(torch.arange(c, device=states.device))[:, None]        # [C,1,D]
        ts = self.state_mlp(states)[:, None] + e_h                                   # [C,1,D]
        ta = self.action_mlp(actions.reshape(c, -1)).reshape(c, self.kp, self.d)
        ta = ta + e_h + self.slot_emb.weight[None]
        return torch.cat([ts, ta], 1).reshape(c * (1 + self.kp), self.d)


def linear_patch_embed(embed: nn.Module) -> None:
    """Run the vision patch embedding as the matmul it is. Its Conv3d has kernel == stride ==
    one pixel row (2 x 16 x 16 x 3), so each output is a dot product with the flattened kernel;
    on CPU, mkldnn's Conv3d took ~55 ms forward and ~100 ms backward per training batch, the
    matmul a fraction of that. Same weights (`proj.weight`, `proj.bias`), same checkpoints."""
    conv = embed.proj

    def forward(hidden_states: torch.Tensor) -> torch.Tensor:
        w = conv.weight
        x = hidden_states.to(w.dtype).reshape(-1, w[0].numel())
        return nn.functional.linear(x, w.reshape(w.shape[0], -1), conv.bias)

    embed.forward = forward


class VlmEncoder(nn.Module):
    """Qwen3.5 backbone (transformers) + history MLPs. `encode` is the whole request path."""

    def __init__(self, cfg: VlmConfig, tokenizer: Tokenizer | None = None) -> None:
        super().__init__()
        from transformers import Qwen3_5Model

        self.cfg = cfg
        self.tokenizer = tokenizer or Tokenizer.byte_level()
        self.backbone = Qwen3_5Model(qwen_config(cfg, self.tokenizer))
        linear_patch_embed(self.backbone.visual.patch_embed)
        self.history = HistoryTokens(cfg) if cfg.context_chunks > 0 else None
        self.target = TargetToken(cfg.hidden) if cfg.target_token else None
        self.yaw_reader = YawReader(cfg.yaw_reader) if cfg.yaw_reader is not None else None
        self._coords = patch_coords(cfg.image_size, cfg.patch_size, cfg.spatial_merge)

    # -- weights --------------------------------------------------------------------------
    def load_hf_backbone(self, directory: Path) -> None:
        """Load Qwen3.5 weights from a local HF checkpoint dir (*.safetensors, sharded or not).
        `model.visual.*` / `model.language_model.*` map onto the backbone; lm_head is unused.
        Works on a meta-built encoder too (weights are assigned, nothing is initialised twice)."""
        from safetensors import safe_open

        files = sorted(Path(directory).glob("*.safetensors"))
        if not files:
            raise FileNotFoundError(f"{directory}: no *.safetensors files")
        state: dict[str, torch.Tensor] = {}
        for f in files:
            with safe_open(str(f), framework="pt") as h:
                for k in h.keys():
                    name = k.removeprefix("model.")
                    if name.startswith(("visual.", "language_model.")):
                        state[name] = h.get_tensor(k)
        missing, unexpected = self.backbone.load_state_dict(state, strict=False, assign=True)
        if unexpected or missing:
            raise ValueError(f"{directory}: {len(missing)} missing / {len(unexpected)} unexpected "
                             f"backbone tensors (first: {(missing or unexpected)[:3]})")
        materialize(self, "cpu")
        log.info("loaded %d backbone tensors from %s", len(state), directory)

    # -- request path ---------------------------------------------------------------------
    def _pad_history(self, history: list[History]) -> list[History]:
        """Keep the most recent context_chunks entries; at episode start the missing ones are
        zero placeholders (black frame, zero state and actions) so the sequence layout is the
        one the model was trained with."""
        c = self.cfg.context_chunks
        hist = list(history)[-c:]
        if len(hist) < c:
            s = self.cfg.image_size
            blank = History(images=(np.zeros((s, s, 3), np.uint8),),
                            state=np.zeros(CANONICAL_DIM, np.float32),
                            actions=np.zeros((self.cfg.context_steps, CANONICAL_DIM), np.float32))
            hist = [blank] * (c - len(hist)) + hist
        return hist

    def _fit_actions(self, a: np.ndarray) -> np.ndarray:
        """Executed chunks may be shorter or longer than K: keep the last K, pad with the last
        executed action (never zeros: zero is a real value in normalised space)."""
        a = np.asarray(a, np.float32).reshape(-1, CANONICAL_DIM)
        k = self.cfg.context_steps
        if len(a) == 0:
            return np.zeros((k, CANONICAL_DIM), np.float32)
        a = a[-k:]
        if len(a) < k:
            a = np.concatenate([a, np.repeat(a[-1:], k - len(a), 0)], 0)
        return a

    def read_target(self, images: list[np.ndarray], cameras: list[Camera] | None,
                    xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x, y) (m) and unit (cos 4 yaw, sin 4 yaw) of the object at base-frame `xy`, read
        by the yaw reader from the crop around it in its camera's view; the (x, y) is `xy`
        unless the reader refines it. YawReaderError when the request did not say where that
        camera is."""
        r = self.cfg.yaw_reader
        if not cameras:
            raise YawReaderError(f"the checkpoint's yaw reader needs camera {r.camera!r}'s "
                                 f"calibration, and the request has none "
                                 f"(VlmEncodeRequest.cameras)")
        i = find_camera(cameras, r.camera)
        if i >= len(images):
            raise YawReaderError(f"camera {r.camera!r} is cameras[{i}], and the request has "
                                 f"{len(images)} images")
        uv = cameras[i].pixel(np.array([xy[0], xy[1], r.rest_height]))
        seen, yaw = read_at(self.yaw_reader, images[i], cameras[i], uv, r)
        return np.asarray(xy if seen is None else seen, np.float32), yaw

    def _held(self, held: np.ndarray, prompt: Prompt) -> tuple[np.ndarray, torch.Tensor]:
        """A held target [4] in served units and its token [1, D]: the head's output space is
        the served one with (x, y) normalised by the platform's target_norms."""
        units = self.cfg.target_units(prompt.embodiment) if self.target is not None else None
        if units is None:
            why = ("has no target token" if self.target is None else
                   f"has no target units for platform {prompt.embodiment!r}")
            raise HeldTargetError(f"held_target: this encoder {why}, so it cannot serve one")
        target = np.asarray(held, np.float32).reshape(-1)
        if target.shape != (4,) or not np.isfinite(target).all():
            raise HeldTargetError(f"held_target: expected 4 finite values (x, y, cos 4 yaw, "
                                  f"sin 4 yaw), got {np.asarray(held).tolist()}")
        return target, self._token_of(target, units)

    def _token_of(self, target: np.ndarray, units) -> torch.Tensor:
        """The target token [1, D] of a target [4] in served units: the head's output space is
        the served one with (x, y) normalised by the platform's target_norms."""
        norm = target.copy()
        norm[:2] = (target[:2] - np.array(units[:2], np.float32)) / np.array(units[2:],
                                                                             np.float32)
        w = next(self.target.parameters())
        return self.target.token(torch.from_numpy(norm[None]).to(w))

    @torch.inference_mode()
    def encode(self, images: list[np.ndarray], prompt: Prompt,
               history: list[History] | None = None,
               cameras: list[Camera] | None = None,
               held_target: np.ndarray | None = None) -> VlmOutput:
        """`cameras`: the current views' calibration, in their order (needed by a yaw
        reader only). `held_target` [4] (x, y m; cos, sin 4 yaw): served, and embedded as the
        target token, in place of the head's estimate (VlmEncodeRequest.held_target);
        HeldTargetError when this encoder cannot serve it (`_held`)."""
        cfg = self.cfg
        if not images:
            raise ValueError("at least one camera view is needed")
        hist = self._pad_history(history or []) if self.history is not None else []
        hist_images = [im for h in hist for im in h.images]
        all_images = hist_images + list(images)
        n_tok = cfg.tokens_per_view
        device = next(self.parameters()).device
        text = prompt_text(prompt, history_images=len(hist_images), current_images=len(images))
        n_hist_tok = len(hist) * (1 + cfg.context_action_tokens)
        seq = request_sequence(cfg, self.tokenizer, len(all_images), text, n_hist_tok)
        ids, types, hist_start = seq.ids, seq.types, seq.history_start

        input_ids = torch.tensor([ids], device=device)
        mm_types = torch.tensor([types], device=device)
        pixels, grid = to_patches(all_images, cfg.image_size, cfg.patch_size, cfg.spatial_merge)
        emb = self.backbone.get_input_embeddings()(input_ids)
        if n_hist_tok:
            states = torch.from_numpy(np.stack([np.asarray(h.state, np.float32) for h in hist]))
            acts = torch.from_numpy(np.stack([self._fit_actions(h.actions) for h in hist]))
            emb = emb.clone()
            emb[0, hist_start:hist_start + n_hist_tok] = self.history(
                states.to(device), acts.to(device)).to(emb.dtype)
        out = self.backbone(input_ids=input_ids, inputs_embeds=emb, mm_token_type_ids=mm_types,
                            pixel_values=pixels.to(device, emb.dtype),
                            image_grid_thw=grid.to(device))
        h = out.last_hidden_state[0].float()

        is_img = mm_types[0] == 1
        img_pos = torch.nonzero(is_img).squeeze(1)
        cur = img_pos[len(hist_images) * n_tok:]          # current views only
        lang = h[~is_img]
        vis = h[cur]
        target = None
        if held_target is not None:
            target, tok = self._held(held_target, prompt)
            lang = torch.cat([lang, tok], 0)
        elif self.target is not None:
            pred, tok = self.target(vis[None])
            units = cfg.target_units(prompt.embodiment)
            if units is not None:
                target = pred[0].float().cpu().numpy().astype(np.float32)
                target[:2] = target[:2] * np.array(units[2:], np.float32) + \
                    np.array(units[:2], np.float32)
                if self.yaw_reader is not None:
                    target[:2], target[2:] = self.read_target(images, cameras, target[:2])
                    tok = self._token_of(target, units)
            lang = torch.cat([lang, tok], 0)
        n_views = len(images)
        return VlmOutput(
            visual_tokens=vis.cpu().numpy(),
            visual_camera_index=np.repeat(np.arange(n_views, dtype=np.int32), n_tok),
            visual_patch_coords=np.tile(self._coords, (n_views, 1)),
            language_tokens=lang.cpu().numpy(), target=target)


def build_encoder(cfg: VlmConfig, *, seed: int = 0, tokenizer_dir: Path | None = None,
                  device: str | torch.device = "cpu") -> VlmEncoder:
    """Deterministic random init from `seed` (the same seed gives the same weights)."""
    tok = Tokenizer.from_dir(tokenizer_dir) if tokenizer_dir else None
    torch.manual_seed(seed)
    with torch.device(device):
        enc = VlmEncoder(cfg, tok)
    return enc.eval()


def vlm_config_from_checkpoint(directory: Path) -> VlmConfig:
    """The `vlm` section of a tether policy checkpoint's config.json."""
    import json

    from tether_vlm.configs import from_dict

    path = Path(directory) / "config.json"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file (is {directory} a tether checkpoint?)")
    data = json.loads(path.read_text())
    if "vlm" not in data:
        raise ValueError(f"{path}: no 'vlm' section")
    return from_dict(VlmConfig, data["vlm"], where=f"{path}:vlm")


def load_encoder_weights(directory: Path, cfg: VlmConfig, *, device: str = "cpu") -> VlmEncoder:
    """VlmEncoder from `directory`/vlm.safetensors (strict), without a throw-away random init:
    built on the meta device, weights assigned, then the few computed buffers rebuilt."""
    from safetensors.torch import load_file

    d = Path(directory)
    tok = Tokenizer.from_dir(d / "tokenizer") if (d / "tokenizer").is_dir() else None
    with torch.device("meta"):
        enc = VlmEncoder(cfg, tok)
    enc.load_state_dict(load_file(str(d / "vlm.safetensors"), device=device), strict=True,
                        assign=True)
    materialize(enc, device)
    return enc.eval()


def materialize(module: nn.Module, device: str) -> None:
    """Replace what is still on the meta device after assigning loaded weights: computed
    buffers (rotary inv_freq, rebuilt from the owning module's config) and modules the file
    does not cover (history MLPs when only a backbone was loaded: freshly initialised)."""
    for _, mod in module.named_modules():
        metas = [b for b, t in mod.named_buffers(recurse=False) if t.is_meta]
        if metas:
            with torch.device(device):
                fresh = type(mod)(mod.config)
            for b in metas:
                setattr(mod, b, getattr(fresh, b))
        if any(p.is_meta for p in mod.parameters(recurse=False)):
            mod.to_empty(device=device, recurse=False)
            if hasattr(mod, "reset_parameters"):
                mod.reset_parameters()
            else:
                for p in mod.parameters(recurse=False):
                    nn.init.normal_(p, std=0.02)


def config_from_hf(directory: Path, base: VlmConfig) -> VlmConfig:
    """Our VlmConfig with the sizes of a local HF Qwen3.5 checkpoint (its config.json wins)."""
    import dataclasses
    import json

    c = json.loads((Path(directory) / "config.json").read_text())
    if c.get("model_type") != "qwen3_5":
        raise ValueError(f"{directory}/config.json: model_type {c.get('model_type')!r}, "
                         "expected 'qwen3_5'")
    t, v = c["text_config"], c["vision_config"]
    types = t.get("layer_types") or []
    interval = (types.index("full_attention") + 1) if "full_attention" in types else \
        t.get("full_attention_interval", 4)
    rope = t.get("rope_parameters") or {}
    return dataclasses.replace(
        base, hidden=t["hidden_size"], layers=t["num_hidden_layers"],
        heads=t["num_attention_heads"], kv_heads=t["num_key_value_heads"],
        head_dim=t.get("head_dim", t["hidden_size"] // t["num_attention_heads"]),
        intermediate=t["intermediate_size"], vocab_size=t["vocab_size"],
        full_attention_interval=interval, linear_key_heads=t["linear_num_key_heads"],
        linear_value_heads=t["linear_num_value_heads"],
        linear_head_dim=t["linear_key_head_dim"],
        mrope_section=tuple(rope.get("mrope_section", base.mrope_section)),
        rope_theta=float(rope.get("rope_theta", base.rope_theta)),
        vision_depth=v["depth"], vision_hidden=v["hidden_size"],
        vision_intermediate=v["intermediate_size"], vision_heads=v["num_heads"],
        vision_position_embeddings=v["num_position_embeddings"], patch_size=v["patch_size"],
        spatial_merge=v["spatial_merge_size"])
