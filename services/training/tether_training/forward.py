"""The policy's forward pass with gradients, batched: VLM features -> ExpertContext.

`VlmEncoder.encode` is the serving path (inference mode, one sample, numpy out). Training needs
the same token layout with autograd and a batch, so `vlm_features` builds exactly the sequence
`encode` builds (a test compares the two) and right-pads the batch: both Qwen3.5 layer kinds
(causal attention and the causal Gated-DeltaNet recurrence) make a position depend only on
earlier ones, so right padding changes nothing at the real tokens, and the padded language
positions are masked out of the expert's cross-attention (`language_valid`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from tether_expert.model.dit import ExpertContext
from tether_expert.model.packing import CANONICAL_DIM, GRIPPER_DIMS, pack, unpack
from tether_expert.normalize import NormStats, relative_dims
from tether_vlm.images import to_patches
from tether_vlm.prompt import Prompt, prompt_text
from tether_vlm.sequence import request_sequence


@dataclass
class Features:
    visual: torch.Tensor          # [B, N_vis, D]
    visual_camera: torch.Tensor   # [B, N_vis] long
    visual_coords: torch.Tensor   # [B, N_vis, 2]
    language: torch.Tensor        # [B, L, D]
    language_valid: torch.Tensor  # [B, L] bool
    target: torch.Tensor | None = None  # [B, 4] the target token's prediction (normalised)


def _sequence(enc, n_images: int, prompt: Prompt) -> tuple[list[int], list[int], int]:
    """Token ids, mm types and the history-token start of one request: the serving encoder's
    layout (`tether_vlm.sequence`), with one frame per history chunk."""
    cfg = enc.cfg
    n_hist = cfg.context_chunks if enc.history is not None else 0
    text = prompt_text(prompt, history_images=n_hist, current_images=n_images)
    seq = request_sequence(cfg, enc.tokenizer, n_hist + n_images, text,
                           n_hist * (1 + cfg.context_action_tokens))
    return seq.ids, seq.types, seq.history_start


def vlm_features(enc, images: torch.Tensor | np.ndarray, prompts: list[Prompt],
                 history: tuple | None = None) -> Features:
    """images uint8 [B, N_cam, S, S, 3] (already at the VLM's size) -> batched features.

    history (context variants): (frames uint8 [B, C, S, S, 3], states [B, C, 80], actions
    [B, C, K, 80]) in normalised units, zeros for absent chunks (the encoder's placeholders)."""
    cfg, sp = enc.cfg, enc.tokenizer.special
    imgs = np.asarray(images)
    b, n_cam = imgs.shape[:2]
    n_hist = cfg.context_chunks if enc.history is not None else 0
    if n_hist and history is None:
        raise ValueError(f"encoder {cfg.name!r} needs history samples ({n_hist} chunks)")
    seqs = [_sequence(enc, n_cam, p) for p in prompts]
    length = max(len(s[0]) for s in seqs)
    ids = torch.full((b, length), sp.pad, dtype=torch.long)
    types = torch.zeros((b, length), dtype=torch.long)
    real = torch.zeros((b, length), dtype=torch.bool)
    for i, (si, st, _) in enumerate(seqs):
        ids[i, :len(si)] = torch.tensor(si)
        types[i, :len(st)] = torch.tensor(st)
        real[i, :len(si)] = True
    dev = next(enc.parameters()).device
    per_sample = [list(history[0][i]) + list(imgs[i]) if n_hist else list(imgs[i])
                  for i in range(b)]
    pixels, grid = to_patches([im for row in per_sample for im in row], cfg.image_size,
                              cfg.patch_size, cfg.spatial_merge)
    emb = enc.backbone.get_input_embeddings()(ids.to(dev))
    if n_hist:
        n_ht = n_hist * (1 + cfg.context_action_tokens)
        states = torch.as_tensor(history[1], dtype=emb.dtype, device=dev)
        acts = torch.as_tensor(history[2], dtype=emb.dtype, device=dev)
        rows = []
        for i, (_, _, hs) in enumerate(seqs):
            tok = enc.history(states[i], acts[i])
            rows.append(torch.cat([emb[i, :hs], tok, emb[i, hs + n_ht:]], 0))
        emb = torch.stack(rows)
    out = enc.backbone(input_ids=ids.to(dev), inputs_embeds=emb, mm_token_type_ids=types.to(dev),
                       pixel_values=pixels.to(dev, emb.dtype), image_grid_thw=grid.to(dev))
    h = out.last_hidden_state.float()                                   # [B, T, D]
    is_img = types.to(dev) == 1
    n_vis = n_cam * cfg.tokens_per_view
    visual = h[is_img].reshape(b, (n_hist + n_cam) * cfg.tokens_per_view, -1)[:, -n_vis:]
    # Language tokens: every real non-image position, left-aligned, padded.
    lang_pos = (~is_img) & real.to(dev)
    n_lang = lang_pos.sum(1)
    width = int(n_lang.max())
    order = torch.argsort((~lang_pos).to(torch.int8), dim=1, stable=True)[:, :width]
    language = torch.gather(h, 1, order[..., None].expand(-1, -1, h.shape[-1]))
    valid = torch.arange(width, device=dev)[None] < n_lang[:, None]
    language = language * valid[..., None]
    target = None
    if enc.target is not None:
        # after each row's last real language token, as `encode` appends it
        target, tok = enc.target(visual)
        language = torch.cat([language, torch.zeros_like(language[:, :1])], 1)
        rows = torch.arange(b, device=dev)
        language = language.index_put((rows, n_lang), tok)
        valid = torch.cat([valid, torch.zeros_like(valid[:, :1])], 1).index_put(
            (rows, n_lang), torch.ones(b, dtype=torch.bool, device=dev))
    coords = torch.as_tensor(np.tile(enc._coords, (n_cam, 1)), device=dev)
    cam = torch.arange(n_cam, device=dev).repeat_interleave(cfg.tokens_per_view)
    return Features(visual, cam[None].expand(b, -1), coords[None].expand(b, -1, -1), language,
                    valid, target)


@dataclass
class Batch:
    """Collated samples of one group (same platform, cameras and arm blocks)."""

    images: np.ndarray            # uint8 [B, N_cam, S, S, 3]
    prompts: list[Prompt]
    state: torch.Tensor           # [B, N_ee, 40] normalised, packed
    state_mask: torch.Tensor      # [B, N_ee, 40]
    token_mask: torch.Tensor      # [B, N_ee, 40] action dims
    actions: torch.Tensor         # [B, H, N_ee, 40] normalised, packed
    step_valid: torch.Tensor      # [B, H] bool
    ee_types: torch.Tensor        # [B, N_ee]
    calibrated: torch.Tensor      # [B]
    camera_poses: torch.Tensor    # [B, N_cam, 4, 4]
    reference_poses: torch.Tensor  # [B, N_ee, 4, 4]
    history: tuple | None = None  # (frames, states, actions) normalised; see vlm_features
    target: torch.Tensor | None = None        # [B, 4] auxiliary target (dataset doc), raw
    target_valid: torch.Tensor | None = None  # [B] bool
    cubes: torch.Tensor | None = None         # [B, 6] every cube's (x, y), raw
    cubes_mask: torch.Tensor | None = None    # [B, 6] bool
    cube_uv: torch.Tensor | None = None       # [B, 3, 2] first-camera image coords (dataset)
    cube_uv_mask: torch.Tensor | None = None  # [B, 3] bool
    named_cube: torch.Tensor | None = None    # [B] long, CUBE_COLOURS index or -1
    platform: str = ""            # the recorded platform of every sample of the batch
    # what the expert reads as the VLM's target (ExpertConfig.target_input; Trainer)
    target_in: torch.Tensor | None = None          # [B, 4] metres + yaw features
    target_in_present: torch.Tensor | None = None  # [B] bool
    sample_index: tuple[int, ...] = ()  # dataset indices (Trainer.make_batch; feature_cache)


def collate(samples, stats: dict[str, NormStats], token_dim: int, prompts: list[Prompt],
            images: np.ndarray | None = None, relative_joints: bool = False,
            state_noise: float = 0.0, rng: np.random.Generator | None = None) -> Batch:
    """Normalise (per-platform quantiles, gripper unclipped) and pack into expert tokens.
    `relative_joints`: the joint-slot targets are action - state, normalised (ExpertConfig).
    `state_noise` > 0 (training only, needs `rng`): Gaussian noise of that std, in normalised
    units, on every populated non-gripper state dim. The targets stay where the demonstration
    went (relative targets are taken from the noisy state), so the net learns to steer back
    to the demonstrated path from states near it, not to copy an offset."""
    if state_noise > 0 and rng is None:
        raise ValueError("state_noise needs an rng (seeded, for reproducible training)")
    s0 = samples[0]
    blocks = list(s0.blocks)
    not_grip = np.ones(CANONICAL_DIM, bool)
    not_grip[list(GRIPPER_DIMS)] = False
    st, ac = [], []
    for s in samples:
        n = stats[s.prompt.embodiment]
        st.append(np.where(s.state_mask, n.normalize(np.where(s.state_mask, s.state, 0.0)), 0.0))
        if state_noise > 0:
            st[-1] = st[-1] + np.where(s.state_mask & not_grip,
                                       rng.normal(0.0, state_noise, CANONICAL_DIM), 0.0)
        ac.append(np.where(s.action_mask,
                           n.normalize_action(np.where(s.action_mask, s.actions, 0.0)), 0.0))
        if relative_joints:
            ac[-1] = ac[-1] - np.where(relative_dims(s.action_mask, s.state_mask), st[-1], 0.0)

    def t(x, dtype=torch.float32):
        return torch.as_tensor(np.ascontiguousarray(np.stack(x)), dtype=dtype)

    history = None
    if s0.history_present is not None:
        hs, ha = [], []
        for s in samples:
            n = stats[s.prompt.embodiment]
            pres = s.history_present[:, None]
            # The history MLPs read normalised vectors (the service normalises what it sends);
            # absent chunks are the encoder's zero placeholders, in normalised space.
            hs.append(np.where(pres & s.state_mask, n.normalize(np.where(s.state_mask,
                                                                         s.history_states, 0.0)), 0.0))
            ha.append(np.where(pres[:, :, None] & s.action_mask,
                               n.normalize_action(np.where(s.action_mask, s.history_actions,
                                                           0.0)), 0.0))
        history = (np.stack([s.history_images for s in samples]), t(hs), t(ha))

    return Batch(
        images=np.stack([s.images for s in samples]) if images is None else images,
        prompts=prompts,
        state=pack(t(st), blocks, token_dim),
        state_mask=pack(t([s.state_mask.astype(np.float32) for s in samples]), blocks, token_dim),
        token_mask=pack(t([s.action_mask.astype(np.float32) for s in samples]), blocks,
                        token_dim),
        actions=pack(t(ac), blocks, token_dim),
        step_valid=t([s.step_valid for s in samples], torch.bool),
        ee_types=t([np.asarray(s.ee_types, np.int64) for s in samples], torch.long),
        calibrated=t([int(s.calibrated) for s in samples], torch.long),
        camera_poses=t([s.camera_poses for s in samples]),
        reference_poses=t([s.reference_poses for s in samples]), history=history,
        target=t([s.target if s.target is not None else np.zeros(4, np.float32)
                  for s in samples]),
        target_valid=t([s.target is not None and s.target_valid for s in samples], torch.bool),
        cubes=t([s.cubes if s.cubes is not None else np.zeros(6, np.float32) for s in samples]),
        cubes_mask=t([s.cubes_mask if s.cubes_mask is not None else np.zeros(6, bool)
                      for s in samples], torch.bool),
        cube_uv=t([s.cube_uv if s.cube_uv is not None else np.zeros((3, 2), np.float32)
                   for s in samples]),
        cube_uv_mask=t([s.cube_uv_mask if s.cube_uv_mask is not None else np.zeros(3, bool)
                        for s in samples], torch.bool),
        named_cube=t([s.named_cube for s in samples], torch.long),
        platform=s0.prompt.embodiment)


def reaches_target(s, stats: dict[str, NormStats], *, receiver: str = "") -> bool:
    """Whether some arm of sample `s` is anchored at its (recorded) target under
    anchor_target: an open gripper, other than the `receiver` side's
    (`tether_expert.anchor.anchor_roles`)."""
    from tether_expert.anchor import REACH, anchor_roles

    n = stats[s.prompt.embodiment]
    state_n = n.normalize(np.where(s.state_mask, s.state, 0.0))
    return REACH in anchor_roles(state_n, s.target, s.blocks, s.ee_types, receiver=receiver)


def anchor_actions(batch: Batch, samples, stats: dict[str, NormStats], *, reach: bool = True,
                   carry: bool = False, height: bool = False, receiver: str = "",
                   yaw: bool = False) -> torch.Tensor:
    """The batch's modelled actions under ExpertConfig.anchor_target (`reach`),
    anchor_carry (`carry`), anchor_height (`height`), anchor_receiver (`receiver`) and
    anchor_yaw (`yaw`): each sample's chunk minus its anchor shift, its reaching (and with
    `carry` carrying) arms' rotation turned back by their turn (`tether_expert.anchor`), both
    computed from the clean state and the target the expert reads (`batch.target_in`, noise
    and dropout included), exactly as sampling adds them back from the served state and
    target."""
    from tether_expert.anchor import anchor_offset, turn_chunk, yaw_turns

    if reach and batch.target_in is None:
        raise ValueError("anchor_actions needs the batch's target input (target_in)")
    blocks = list(samples[0].blocks)
    shifts = []
    for i, s in enumerate(samples):
        n = stats[s.prompt.embodiment]
        state_n = np.where(s.state_mask, n.normalize(np.where(s.state_mask, s.state, 0.0)), 0.0)
        target = batch.target_in[i].numpy() if (
            batch.target_in is not None and bool(batch.target_in_present[i])) else None
        shift = anchor_offset(s.state, state_n, target, s.reference_poses, s.calibrated,
                              s.blocks, *n.action_range(), reach=reach, carry=carry,
                              height=height, ee_types=s.ee_types, receiver=receiver)
        shift = np.broadcast_to(np.where(s.action_mask, shift, 0.0),
                                (batch.actions.shape[1], len(shift)))
        turns = yaw_turns(s.state, state_n, target, s.blocks, s.ee_types, carry=carry,
                          receiver=receiver) if yaw else []
        if any(turns):
            # the turn is a composition, so on the unnormalised chunk (rotation slots only)
            y_n = unpack(batch.actions[i], blocks).double().numpy()
            y = n.unnormalize_action(y_n)
            turned = turn_chunk(y, turns, s.reference_poses, s.calibrated, s.blocks, -1.0)
            delta = n.normalize_action(y, clip=False) - n.normalize_action(turned, clip=False)
            shift = shift + np.where(s.action_mask, delta, 0.0)
        shifts.append(shift)
    packed = pack(torch.as_tensor(np.stack(shifts), dtype=batch.actions.dtype), blocks,
                  batch.actions.shape[-1])
    return batch.actions - packed


def expert_context(batch: Batch, feats: Features) -> ExpertContext:
    return ExpertContext(
        state=batch.state, token_mask=batch.token_mask, state_mask=batch.state_mask,
        ee_types=batch.ee_types, calibrated=batch.calibrated, visual=feats.visual,
        visual_coords=feats.visual_coords, visual_camera=feats.visual_camera,
        camera_poses=batch.camera_poses, reference_poses=batch.reference_poses,
        language=feats.language, language_valid=feats.language_valid,
        target=batch.target_in, target_present=batch.target_in_present)
