"""`tether train`: the tiny policy end to end (VLM encoder + action expert) on recorded episodes.

Recipe (MODEL.md sections 4 and 6): masked flow-matching loss, t ~ Beta(1, 1.5), K_repeat noise
draws per VLM forward; prompt-field dropout 0.15 (embodiment, speed, fps); colour jitter
(brightness, contrast, saturation; no hue shift, because the instructions name colours);
instruction paraphrases from training parts only; AdamW, linear warm-up then cosine decay.

One addition to the report's recipe, for a from-scratch VLM on a small dataset: auxiliary
localisation losses (`aux_weight`; the heads are in `heads.py`), on samples before the first
grasp and on scene views. One head predicts where the named object rests (x, y and its
quarter-turn yaw; `dataset.py`); one reads the first camera's visual tokens and predicts every
cube's (x, y). Without them the tiny policy learned the motion but reached for the average cube
position (median 10 cm off). With `aux_point`, heads also point at tokens: per cube colour, a
score on every first-camera visual token, trained (softmax over the tokens) to peak at the
token that shows the cube; and the same for the named cube. With the images first (Qwen-VL's
order) the named head reads the mean language token and points with a query from it; with
`text_first` the visual tokens can read the instruction, and the named head reads an attention
pool over them whose own scores are what points (docs/training.md). The heads are not part of
the checkpoint, except with `target_token`: then the pool and the named head are the VLM's own
(`tether_vlm.target`), and the expert reads their prediction as one more language token.

Everything random is drawn from generators seeded by `seed`, and the data order is a seeded
permutation, so a run is reproducible on the same machine and thread count.
"""

from __future__ import annotations

import json
import logging
import math
import random
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np

from tether_training.grow import with_target_input, with_target_token
from tether_training.paraphrase import held_out_wordings
from tether_training.plots import write_loss_plot
from tether_training.schedule import BUDGET_CHECK_STEPS, DecayClock, budget_warning, lr_factor
from tether_training.stats import compute_stats, finetune_stats, is_identity, target_norms

log = logging.getLogger("tether.training")

# After the first grasp the recorded target is where the object rested, which the image no
# longer shows; served, the token then says something else. Broad noise there teaches the
# expert to stop relying on it once it holds the object.
POST_GRASP_NOISE_M = 0.08


class TrainError(ValueError):
    """A training configuration or input that cannot work."""


@dataclass(frozen=True)
class TrainConfig:
    episodes: tuple[str, ...]
    out: str
    steps: int = 1000
    seed: int = 0
    init: str = "tiny"             # a policy preset or a checkpoint directory
    batch: int = 8
    lr: float = 3e-4
    min_lr_ratio: float = 0.1      # cosine decays to lr * this
    warmup_steps: int = 50
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    k_repeat: int = 8
    prompt_dropout: float = 0.15   # each of embodiment, speed, fps
    jitter: float = 0.2            # brightness/contrast/saturation factor in [1-j, 1+j]
    paraphrase_keep: float = 0.25  # probability of keeping the recorded instruction
    word_noise: float = 0.0        # probability of one made-up-word edit (paraphrase.WordNoise)
    successful_only: bool = False  # train only on episodes that ended successful
    drop_retry_rise: bool = False  # DatasetConfig.drop_retry_rise: no retry reopen-and-rise
    stride: int = 3                # observation every `stride` policy steps
    checkpoint_every: int = 0      # 0: only at the end
    max_minutes: float = 0.0       # > 0: stop (and save) after this much wall time
    anneal_by_clock: bool = False  # the cosine also follows max_minutes' clock (schedule.py)
    threads: int = 2
    progress: bool = True
    aux_weight: float = 0.5        # auxiliary localisation loss (module doc); 0 = off
    aux_point: bool = False        # also the token-pointing heads (module doc); opt-in
    image_size: int = 0            # > 0: the VLM's image size for a preset (0 = the preset's)
    relative_joints: bool = False  # a preset's expert models joints relative to the state
    state_input: bool = True       # False: a preset's expert gets no proprioception
    state_noise: float = 0.0       # std of training noise on the state input (forward.collate)
    action_mode: str = "joint"     # "ee": also the camera-frame ee deltas (MODEL.md section 3)
    text_first: bool = False       # a preset's VLM reads the prompt before the images
    target_token: bool = False     # the VLM appends where it locates the named object
    # The expert reads that location (ExpertConfig.target_input). In training it reads the
    # recorded one plus noise of std target_noise metres per axis (post-grasp: the rest pose,
    # which the image no longer shows, with POST_GRASP_NOISE_M), and none in a fraction
    # target_dropout of the samples, so it also acts without one.
    target_input: bool = False
    anchor_target: bool = False    # ExpertConfig.anchor_target (tether_expert.anchor)
    anchor_carry: bool = False     # ExpertConfig.anchor_carry
    anchor_height: bool = False    # ExpertConfig.anchor_height
    anchor_receiver: str = ""      # ExpertConfig.anchor_receiver
    anchor_yaw: bool = False       # ExpertConfig.anchor_yaw
    # start without the init checkpoint's yaw reader (VlmConfig.yaw_reader): it reads one
    # platform's camera, so a run on another platform's recordings cannot keep it
    drop_yaw_reader: bool = False
    target_noise: float = 0.015
    target_dropout: float = 0.15
    scene_views: tuple[str, ...] = ()  # scene_views.py files: localisation-only samples
    scene_batch: int = 8           # scene-view rows per step (0: validation only)
    scene_val: float = 0.1         # fraction of each file's scenes held out for validation
    scene_val_every: int = 250     # localisation error on the held-out scenes every N steps
    # Train only the action expert on the `init` checkpoint's VLM, whose features per sample
    # are computed once (feature_cache.py): no localisation heads, no scene views.
    freeze_vlm: bool = False
    feature_cache: str = ""        # freeze_vlm: a file of those features, read and rewritten
    # held-out recordings: their flow-matching loss every val_every steps (validation.py)
    val_episodes: tuple[str, ...] = ()
    val_every: int = 250
    val_samples: int = 256

    def __post_init__(self) -> None:
        if not self.episodes:
            raise TrainError("episodes: at least one recording pattern")
        if self.max_minutes < 0:
            raise TrainError(f"max_minutes {self.max_minutes}: must be >= 0 (0 = no limit)")
        if self.anneal_by_clock and not self.max_minutes:
            raise TrainError("anneal_by_clock needs max_minutes > 0: the clock it anneals by")
        if self.steps < 1 or self.batch < 1 or self.k_repeat < 1:
            raise TrainError("steps, batch and k_repeat must be >= 1")
        if not (0 <= self.prompt_dropout <= 1 and 0 <= self.jitter < 1 and self.lr > 0
                and 0 <= self.paraphrase_keep <= 1):
            raise TrainError("prompt_dropout and paraphrase_keep in [0, 1], jitter in [0, 1), "
                             "lr > 0 required")
        if self.image_size < 0 or self.image_size % 32:
            raise TrainError(f"image_size {self.image_size}: a multiple of 32 (patch 16 x "
                             f"merge 2), or 0 for the preset's")
        if self.aux_weight < 0:
            raise TrainError(f"aux_weight {self.aux_weight}: must be >= 0 (0 = off)")
        if self.scene_batch < 0 or not 0 <= self.scene_val < 1 or self.scene_val_every < 1:
            raise TrainError(f"scene_batch {self.scene_batch} must be >= 0, scene_val "
                             f"{self.scene_val} in [0, 1) and scene_val_every >= 1")
        if self.scene_views and not self.aux_weight:
            raise TrainError("scene_views train the localisation heads: they need aux_weight > 0")
        if self.freeze_vlm and (self.scene_views or self.aux_point
                                or not Path(self.init).is_dir()):
            raise TrainError("freeze_vlm trains only the action expert on a trained VLM: init "
                             "must be a checkpoint directory, and scene_views and aux_point "
                             "(which train the VLM's heads) must be off")
        if self.val_every < 1 or self.val_samples < 1:
            raise TrainError(f"val_every {self.val_every} and val_samples {self.val_samples}: "
                             f"must be >= 1")
        if self.feature_cache and not self.freeze_vlm:
            raise TrainError("feature_cache keeps a frozen VLM's features: it needs freeze_vlm")
        if self.target_token and not self.aux_weight and not self.freeze_vlm:
            raise TrainError("target_token's prediction is trained by the localisation loss: "
                             "it needs aux_weight > 0")
        if self.target_input and not self.target_token:
            raise TrainError("target_input reads the target token's location: it needs "
                             "target_token (--target-token)")
        if self.anchor_target and not (self.target_input and self.action_mode == "ee"):
            raise TrainError("anchor_target models the ee translation from the target input: "
                             "it needs target_input (--target-input) and action_mode ee")
        if self.anchor_carry and self.action_mode != "ee":
            raise TrainError("anchor_carry models the ee translation: it needs action_mode ee")
        if self.anchor_height and not (self.anchor_target or self.anchor_carry):
            raise TrainError("anchor_height anchors the height of anchored arms: it needs "
                             "anchor_target (--anchor-target) or anchor_carry (--anchor-carry)")
        if self.anchor_receiver not in ("", "left", "right"):
            raise TrainError(f"anchor_receiver {self.anchor_receiver!r}: expected 'left' or "
                             f"'right' (or '' for none)")
        if self.anchor_receiver and not self.anchor_target:
            raise TrainError("anchor_receiver keeps one arm out of anchor_target's anchoring: "
                             "it needs anchor_target (--anchor-target)")
        if self.anchor_yaw and not self.anchor_target:
            raise TrainError("anchor_yaw turns a reaching arm by the target's yaw: it needs "
                             "anchor_target (--anchor-target)")
        if not (0 <= self.target_noise < 1 and 0 <= self.target_dropout <= 1):
            raise TrainError(f"target_noise {self.target_noise} (metres) in [0, 1), "
                             f"target_dropout {self.target_dropout} in [0, 1]")
        if not 0 <= self.word_noise <= 1:
            raise TrainError(f"word_noise {self.word_noise}: a probability in [0, 1]")
        if self.action_mode not in ("joint", "ee"):
            raise TrainError(f"action_mode {self.action_mode!r}: expected joint or ee")
        if not 0 <= self.state_noise < 1:
            raise TrainError(f"state_noise {self.state_noise}: a std in normalised units, "
                             f"in [0, 1) (0 = off)")

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            import difflib

            hints = [f"{k!r} (did you mean {m[0]!r}?)" if (m := difflib.get_close_matches(
                k, known, 1)) else repr(k) for k in unknown]
            raise TrainError(f"unknown training keys: {', '.join(hints)}")
        return cls(**d)


def seed_everything(seed: int) -> None:
    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def colour_jitter(images: np.ndarray, rng: np.random.Generator, amount: float) -> np.ndarray:
    """uint8 [B, N_cam, H, W, 3]; one brightness, contrast and saturation factor per view.
    The factors come from `rng`; the arithmetic runs in torch (numpy took 0.1-0.3 s a batch)."""
    import torch

    if amount <= 0:
        return images
    shape = images.shape[:2] + (1, 1, 1)
    b, c, s = (torch.from_numpy(rng.uniform(1 - amount, 1 + amount, shape).astype(np.float32))
               for _ in range(3))
    # brightness b, contrast c about the view's mean m, saturation s about the pixel's grey g,
    # folded into one affine map per view: x -> b*c*s*x + b*c*(1-s)*g(x) + (1-c)*b*m(x)
    x = torch.from_numpy(np.ascontiguousarray(images)).to(torch.float32)
    grey = x.mean(dim=4, keepdim=True)
    mean = grey.mean(dim=(2, 3, 4), keepdim=True)
    x.mul_(b * c * s).add_(grey.mul_(b * c * (1 - s))).add_(mean * (b * (1 - c)))
    return x.round_().clamp_(0, 255).to(torch.uint8).numpy()


class BatchPlan:
    """Deterministic batches: a seeded permutation per epoch, samples bucketed by group (a
    batch holds one platform/camera set), batch order shuffled too."""

    def __init__(self, groups: list, batch: int, seed: int) -> None:
        self.groups, self.batch = groups, batch
        self.rng = np.random.default_rng(seed)
        self._queue: list[list[int]] = []

    def _epoch(self) -> list[list[int]]:
        perm = self.rng.permutation(len(self.groups))
        buckets: dict = {}
        for i in perm:
            buckets.setdefault(self.groups[i], []).append(int(i))
        out = [idx[j:j + self.batch] for idx in buckets.values()
               for j in range(0, len(idx), self.batch)]
        order = self.rng.permutation(len(out))
        return [out[i] for i in order]

    def next(self) -> list[int]:
        if not self._queue:
            self._queue = self._epoch()
        return self._queue.pop(0)


def held_out_prompt(aug: "Augmenter", seed: int = 0):
    """A validation prompt_fn: the row's instruction in a held-out wording, drawn from a fixed
    seed (so every validation asks the same ones), or the recorded one when it has none."""
    rng = random.Random(seed)

    def fn(p):
        ws = held_out_wordings(p.instruction)
        return aug.prompt(replace(p, instruction=rng.choice(ws)) if ws else p, train=False)
    return fn


class Augmenter:
    """Per-sample prompt (paraphrase + field dropout) and image (colour jitter) augmentation."""

    def __init__(self, cfg: TrainConfig, seed: int) -> None:
        from tether_training.paraphrase import Paraphraser, WordNoise

        self.cfg = cfg
        self.rng = np.random.default_rng([seed, 1])
        self.para = Paraphraser(seed + 7, cfg.paraphrase_keep)
        # Its own generator: a run without word noise draws the same paraphrases as before.
        self.noise = WordNoise(seed + 13, cfg.word_noise)

    def prompt(self, p, train: bool = True):
        from tether_vlm.prompt import Prompt

        if not train:
            return Prompt(p.embodiment, p.instruction, p.speed, p.fps, p.camera_view_direction)
        drop = self.rng.random(3) < self.cfg.prompt_dropout
        return Prompt(embodiment="" if drop[0] else p.embodiment,
                      instruction=self.noise(self.para(p.instruction)),
                      speed=0 if drop[1] else p.speed, fps=0 if drop[2] else p.fps,
                      camera_view_direction=p.camera_view_direction)

    def images(self, images: np.ndarray) -> np.ndarray:
        return colour_jitter(images, self.rng, self.cfg.jitter)


def initial_policy(init: str, seed: int, image_size: int = 0, relative_joints: bool = False,
                   state_input: bool = True, text_first: bool = False,
                   target_token: bool = False, action_mode: str = "joint",
                   target_input: bool = False, anchor_target: bool = False,
                   anchor_carry: bool = False, anchor_height: bool = False,
                   anchor_receiver: str = "", anchor_yaw: bool = False,
                   drop_yaw_reader: bool = False):
    """A preset name builds an untrained policy from `seed` (at `image_size` when > 0, with
    relative joint targets if asked); a directory loads a checkpoint (whose image size, target
    parameterisation and action mode its weights fix). `target_token` on a text-first
    checkpoint without one adds a fresh one (`with_target_token`), and `target_input` on an
    expert without it a fresh input MLP (`with_target_input`); `anchor_target`,
    `anchor_carry`, `anchor_height`, `anchor_receiver` and `anchor_yaw` have no weights, so
    they can be turned on for a loaded checkpoint. `drop_yaw_reader` removes a loaded
    checkpoint's yaw reader, weights and config."""
    from tether_expert.checkpoint import POLICY_PRESETS, build_policy, load_checkpoint, policy_preset

    if init in POLICY_PRESETS:
        pc = policy_preset(init)
        if image_size:
            pc = replace(pc, vlm=replace(pc.vlm, image_size=image_size))
        if text_first or target_token:
            if target_token and not text_first:
                raise TrainError("--target-token needs --text-first (the pool reads visual "
                                 "tokens, which only then can read the instruction)")
            pc = replace(pc, vlm=replace(pc.vlm, text_first=True, target_token=target_token))
        expert = pc.expert
        if relative_joints or not state_input or target_input or anchor_carry:
            expert = replace(expert, relative_joints=relative_joints, state_input=state_input,
                             target_input=target_input, anchor_target=anchor_target,
                             anchor_carry=anchor_carry, anchor_height=anchor_height,
                             anchor_receiver=anchor_receiver, anchor_yaw=anchor_yaw)
        return build_policy(replace(pc, action_mode=action_mode, expert=expert), seed=seed)
    path = Path(init)
    if not (path / "config.json").exists():
        raise TrainError(f"--init {init!r}: neither a policy preset ({', '.join(POLICY_PRESETS)}) "
                         f"nor a checkpoint directory")
    pol = load_checkpoint(path, expert=True, vlm=True)
    if drop_yaw_reader and pol.cfg.vlm.yaw_reader is not None:
        vcfg = replace(pol.cfg.vlm, yaw_reader=None)
        pol.vlm.yaw_reader, pol.vlm.cfg = None, vcfg   # None: out of the state dict too
        pol.cfg = replace(pol.cfg, vlm=vcfg)
    if image_size and image_size != pol.cfg.vlm.image_size:
        raise TrainError(f"--image-size {image_size}: checkpoint {init} was trained at "
                         f"{pol.cfg.vlm.image_size} (its vision weights fix it)")
    if relative_joints and not pol.cfg.expert.relative_joints:
        raise TrainError(f"--relative-joints: checkpoint {init} models absolute joints "
                         f"(its weights fix that); start from a preset")
    if text_first and not pol.cfg.vlm.text_first:
        raise TrainError(f"--text-first: checkpoint {init} was trained with the images first "
                         f"(its weights fix the layout); start from a preset")
    if target_token and not pol.cfg.vlm.target_token:
        if not pol.cfg.vlm.text_first:
            raise TrainError(f"--target-token: checkpoint {init} was trained with the images "
                             f"first, so no visual token can read the instruction; start from "
                             f"a text-first checkpoint or a preset with --text-first")
        with_target_token(pol, seed)
    if action_mode != pol.cfg.action_mode:
        if pol.cfg.action_mode != "joint":
            # Its joint slots were trained next to the ee deltas; nothing gains from forgetting
            # those, and its action normalisation is the ee mode's.
            raise TrainError(f"--action-mode {action_mode}: checkpoint {init} was trained in "
                             f"{pol.cfg.action_mode!r} mode; start from a preset, or pass "
                             f"--action-mode {pol.cfg.action_mode}")
        # joint -> ee fine-tuning: every weight keeps what it learned (joints, grippers, the
        # state's ee pose); the actions' ee slots start untrained and get their own quantiles
        # (`finetune_stats`).
        pol.cfg = replace(pol.cfg, action_mode=action_mode)
    if not state_input and pol.cfg.expert.state_input:
        raise TrainError(f"--no-state-input: checkpoint {init} reads the state (its weights "
                         f"fix that); start from a preset")
    if target_input and not pol.cfg.expert.target_input:
        with_target_input(pol, seed)
    e = pol.cfg.expert
    ecfg = replace(e, anchor_target=anchor_target or e.anchor_target,
                   anchor_carry=anchor_carry or e.anchor_carry,
                   anchor_height=anchor_height or e.anchor_height,
                   anchor_receiver=anchor_receiver or e.anchor_receiver,
                   anchor_yaw=anchor_yaw or e.anchor_yaw)
    if ecfg != e:   # turned on here: no weights to add, only the frame the chunk is modelled in
        pol.expert.cfg, pol.cfg = ecfg, replace(pol.cfg, expert=ecfg)
    return pol


class Trainer:
    """Holds the policy, data, optimiser and every generator; `step()` is one update."""

    def __init__(self, cfg: TrainConfig) -> None:
        import torch

        from tether_training.dataset import DatasetConfig, EpisodeDataset
        from tether_training.heads import Localisation, aux_heads, vlm_target_norms

        self.cfg = cfg
        torch.set_num_threads(cfg.threads)
        seed_everything(cfg.seed)
        self.policy = initial_policy(cfg.init, cfg.seed, cfg.image_size, cfg.relative_joints,
                                     cfg.state_input, cfg.text_first, cfg.target_token,
                                     cfg.action_mode, cfg.target_input, cfg.anchor_target,
                                     cfg.anchor_carry, cfg.anchor_height, cfg.anchor_receiver,
                                     cfg.anchor_yaw, cfg.drop_yaw_reader)
        pc = self.policy.cfg
        self.ds = EpisodeDataset(list(cfg.episodes), DatasetConfig(
            chunk_len=pc.chunk_len, image_size=pc.vlm.image_size, stride=cfg.stride,
            context_chunks=pc.vlm.context_chunks, context_steps=pc.vlm.context_steps,
            successful_only=cfg.successful_only, drop_retry_rise=cfg.drop_retry_rise,
            action_mode=cfg.action_mode))
        reader = pc.vlm.yaw_reader
        lacking = sorted({e.platform for e in self.ds.episodes
                          if reader is not None and reader.camera not in e.cameras})
        if lacking:
            raise TrainError(f"--init {cfg.init}: its yaw reader reads camera {reader.camera!r}, "
                             f"which the {', '.join(lacking)} recordings do not have, so the "
                             f"served encoder would refuse them; pass --drop-yaw-reader")
        platforms = self.ds.platforms
        stats = compute_stats(self.ds, platforms)
        for name, s in self.policy.stats.items():
            if name in stats and not is_identity(s):
                stats[name] = finetune_stats(s, stats[name])
        self.policy.stats = stats
        self.policy.cfg = replace(pc, embodiments=tuple(sorted(stats)), seed=cfg.seed)
        self.vlm, self.expert = self.policy.vlm, self.policy.expert
        self.target_norm = target_norms(self.ds)
        if self.vlm.target is not None and not cfg.freeze_vlm:
            # the units the token's (x, y) are trained in: the encoder says them in metres
            vcfg = replace(self.vlm.cfg, target_norms=vlm_target_norms(self.target_norm))
            self.vlm.cfg = vcfg
            self.policy.cfg = replace(self.policy.cfg, vlm=vcfg)
        self.aux = aux_heads(self.vlm.cfg.hidden, self.vlm.cfg.tokens_per_view,
                             self.ds.platforms, cfg.seed + 5, cfg.aux_point,
                             self.vlm.cfg.text_first) \
            if cfg.aux_weight and not cfg.freeze_vlm else None
        self.features = None
        if cfg.freeze_vlm:
            from tether_training.feature_cache import FeatureCache, fingerprint, sample_keys

            self.features = FeatureCache(self.vlm)
            if cfg.feature_cache:
                self.features_key = (fingerprint(self.vlm, self.ds, cfg), sample_keys(self.ds))
                self.features.load(cfg.feature_cache, *self.features_key)
        if self.aux is not None and self.vlm.target is not None:
            # one pool and one named head: the encoder's, which the expert reads
            self.aux["named"] = self.vlm.target.named
            self.aux["named_pool"] = self.vlm.target.pool
        self.loc = Localisation(self.aux, self.target_norm, self.vlm.cfg.tokens_per_view,
                                cfg.aux_point) if self.aux is not None else None
        trained = (self.expert,) if cfg.freeze_vlm else (self.vlm, self.expert, self.aux)
        params = list({id(p): p for m in trained if m is not None
                       for p in m.parameters()}.values())   # the shared heads once
        if cfg.freeze_vlm:
            self.vlm.requires_grad_(False)
        for p in params:
            p.requires_grad_(True)
        decay = [p for p in params if p.ndim >= 2]
        no_decay = [p for p in params if p.ndim < 2]
        self.opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                                      {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr)
        self.clock = DecayClock(cfg)
        self.sched = torch.optim.lr_scheduler.LambdaLR(
            self.opt, lambda s: lr_factor(s, cfg, self.clock.progress(s)))
        self.plan = BatchPlan([self.ds.group(i) for i in range(len(self.ds))], cfg.batch,
                              cfg.seed)
        self.aug = Augmenter(cfg, cfg.seed)
        self.gen = torch.Generator().manual_seed(cfg.seed + 3)
        self.state_rng = np.random.default_rng(cfg.seed + 7)
        self.target_rng = np.random.default_rng(cfg.seed + 9)
        self.losses: list[float] = []
        self.aux_losses: list[float] = []
        self.step_s: list[float] = []
        self._aux_last = float("nan")
        self.aux_parts: dict[str, float] = {}
        self.scenes = self._scene_views(pc.vlm.image_size) if cfg.scene_views else None
        self.scene_losses: list[float] = []
        self.scene_val_log: list[dict] = []
        self.val_log: list[dict] = []
        self.validation = None
        if cfg.val_episodes:
            from tether_training.validation import EpisodeValidation

            self.validation = EpisodeValidation(self, cfg.val_episodes, cfg.val_samples)

    def _scene_views(self, image_size: int):
        """The scene-view files, checked against the recordings: a platform the recordings
        have with object poses (its targets' normalisation) and the same cameras."""
        from tether_training.scene_views import SceneViewsError, SceneViewSource

        try:
            src = SceneViewSource(self.cfg.scene_views, image_size, self.cfg.seed,
                                  self.cfg.scene_val)
        except SceneViewsError as e:
            raise TrainError(str(e)) from None
        for path, v in zip(src.paths, src.views):
            eps = [e for e in self.ds.episodes if e.platform == v.platform]
            if not any(e.target is not None for e in eps):
                raise TrainError(f"{path}: no {v.platform} recording with object poses, so its "
                                 f"targets have no normalisation; add such recordings")
            cams = sorted({e.cameras for e in eps})
            if cams != [v.cameras]:
                raise TrainError(f"{path}: cameras {list(v.cameras)}, but the {v.platform} "
                                 f"recordings have {[list(c) for c in cams]}")
        log.info("scene views: %s", ", ".join(
            f"{p} ({len(v)} scenes, {len(t)} training rows, {len(va)} validation rows)"
            for p, v, t, va in zip(src.paths, src.views, src.train_rows, src.val_rows)))
        return src

    def make_batch(self, idx: list[int], train: bool = True, ds=None):
        """Samples `idx` of `ds` (default: the training set) as a batch; `train` augments."""
        from tether_training.forward import anchor_actions, collate

        samples = [(self.ds if ds is None else ds)[i] for i in idx]
        prompts = [self.aug.prompt(s.prompt, train) for s in samples]
        images = np.stack([s.images for s in samples])
        b = collate(samples, self.policy.stats, self.expert.cfg.token_dim, prompts, images,
                    relative_joints=self.expert.cfg.relative_joints,
                    state_noise=self.cfg.state_noise if train else 0.0, rng=self.state_rng)
        b.sample_index = tuple(idx)
        if self.expert.cfg.target_input:
            b.target_in, b.target_in_present = self.target_inputs(samples, train)
        ecfg = self.expert.cfg
        if ecfg.anchor_target or ecfg.anchor_carry:
            b.actions = anchor_actions(b, samples, self.policy.stats, reach=ecfg.anchor_target,
                                       carry=ecfg.anchor_carry, height=ecfg.anchor_height,
                                       receiver=ecfg.anchor_receiver, yaw=ecfg.anchor_yaw)
        if train:
            b.images = self.aug.images(b.images)
            if b.history is not None:
                b.history = (self.aug.images(b.history[0]),) + b.history[1:]
        return b

    def target_inputs(self, samples, train: bool):
        """What the expert reads as the VLM's target ([B, 4] metres and yaw features, [B]
        present): the recorded one, in training with noise and dropout (TrainConfig)."""
        import torch

        from tether_training.forward import reaches_target

        b = len(samples)
        target = np.zeros((b, 4), np.float32)
        present = np.zeros(b, bool)
        for i, s in enumerate(samples):
            if s.target is None:
                continue
            target[i] = s.target
            present[i] = True
            if train:
                # Anchored, a reaching arm's chunk is modelled from the target (after a miss
                # the object rests near where it did), so it gets the pre-grasp noise.
                ecfg = self.expert.cfg
                std = self.cfg.target_noise if s.target_valid or (
                    ecfg.anchor_target and reaches_target(s, self.policy.stats,
                                                          receiver=ecfg.anchor_receiver)
                ) else POST_GRASP_NOISE_M
                target[i, :2] += self.target_rng.normal(0.0, std, 2)
                present[i] = self.target_rng.random() >= self.cfg.target_dropout
        return torch.as_tensor(target), torch.as_tensor(present)

    def flow_loss(self, batch, feats, *, generator=None, t=None, noise=None):
        """The masked flow-matching loss of `batch` on VLM features `feats`."""
        from tether_expert.loss import flow_matching_loss, loss_mask
        from tether_training.forward import expert_context

        mask = loss_mask(batch.token_mask, batch.step_valid)
        return flow_matching_loss(self.expert, expert_context(batch, feats), batch.actions,
                                  mask, k_repeat=self.cfg.k_repeat, generator=generator, t=t,
                                  noise=noise)

    def loss(self, batch, *, generator=None, t=None, noise=None):
        from tether_training.forward import vlm_features

        feats = (self.features.features(batch) if self.features is not None
                 else vlm_features(self.vlm, batch.images, batch.prompts, batch.history))
        flow = self.flow_loss(batch, feats, generator=generator, t=t, noise=noise)
        aux = self.aux_loss(batch, feats)
        self._aux_last = float(aux.detach()) if aux is not None else float("nan")
        return flow if aux is None else flow + self.cfg.aux_weight * aux

    def aux_loss(self, batch, feats):
        """The localisation heads' loss of a batch (`heads.Localisation.loss`); None when the
        heads are off or no sample of the batch has a target."""
        if self.loc is None:
            self.aux_parts = {}
            return None
        loss, self.aux_parts = self.loc.loss(batch, feats)
        return loss

    def scene_loss(self):
        """The localisation losses on one batch of scene views (no expert: they have no
        actions). The demonstration batch's loss parts stay the ones reported."""
        from tether_training.forward import vlm_features

        parts = self.aux_parts
        sb = self.scenes.next(self.cfg.scene_batch, self.aug.prompt, self.aug.images)
        loss = self.aux_loss(sb, vlm_features(self.vlm, sb.images, sb.prompts))
        self.aux_parts = parts
        self.scene_losses.append(float(loss.detach()))
        return loss

    def scene_validation(self, max_rows: int = 240) -> dict | None:
        """Median error (cm) of both localisation heads on up to `max_rows` held-out scene-view
        rows per file, and of always answering the mean position; then the named head again
        with each row's instruction in a held-out wording (`*_held_out` keys: what `tether
        eval --wordings held_out` asks). None without scene views."""
        import torch

        from tether_training.forward import vlm_features
        from tether_training.heads import LocalisationErrors

        if self.scenes is None or self.aux is None:
            return None

        def errors(prompt_fn, files=None) -> dict | None:
            errs = LocalisationErrors()
            for _, sb in self.scenes.validation(16, max_rows, prompt_fn, files):
                self.loc.errors(sb, vlm_features(self.vlm, sb.images, sb.prompts), errs)
            return errs.summary(len(self.losses))

        self.vlm.eval()
        try:
            with torch.no_grad():
                out = errors(lambda p: self.aug.prompt(p, train=False))
                # Files without held-out wordings (ALOHA's) would only repeat the first pass.
                files = [f for f in range(len(self.scenes.views))
                         if self.scenes.has_held_out_wordings(f)]
                held = errors(held_out_prompt(self.aug), files) if out and files else None
        finally:
            self.vlm.train()
        if held is not None:
            out.update({f"{k}_held_out": held[k] for k in
                        ("rows", "named_cm_median", "named_point_acc") if k in held})
        return out

    def fixed_loss(self, batch, seed: int = 12345) -> float:
        """The loss of `batch` with fixed noise and times (comparable across steps)."""
        import torch

        with torch.no_grad():
            g = torch.Generator().manual_seed(seed)
            return float(self.loss(batch, generator=g))

    def step(self) -> float:
        import torch

        t0 = time.perf_counter()
        self.vlm.train(not self.cfg.freeze_vlm)
        self.expert.train()
        batch = self.make_batch(self.plan.next())
        loss = self.loss(batch, generator=self.gen)
        if self.scenes is not None and self.cfg.scene_batch:
            loss = loss + self.cfg.aux_weight * self.scene_loss()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_([p for g in self.opt.param_groups for p in g["params"]],
                                       self.cfg.grad_clip)
        self.opt.step()
        self.sched.step()
        v = float(loss.detach())
        if not math.isfinite(v):
            raise TrainError(f"loss is {v} at step {len(self.losses)}")
        self.losses.append(v)
        self.aux_losses.append(self._aux_last)
        self.step_s.append(time.perf_counter() - t0)
        return v

    def save(self, directory: Path | None = None) -> Path:
        from tether_expert.checkpoint import save_checkpoint

        d = Path(directory or self.cfg.out)
        self.vlm.eval()
        self.expert.eval()
        save_checkpoint(d, self.policy)
        (d / "train.json").write_text(json.dumps(self.summary(), indent=1))
        write_loss_plot(self.losses, d / "loss.png", self.aux_losses, self.cfg.aux_weight,
                        self.val_log)
        if self.scene_val_log:
            from tether_training.scene_views import write_validation_plot

            write_validation_plot(self.scene_val_log, d / "localisation.png")
        return d

    def summary(self) -> dict:
        st = np.asarray(self.step_s[1:] or self.step_s)  # the first step pays one-off costs
        return {"config": {**asdict(self.cfg), "episodes": list(self.cfg.episodes)},
                "samples": len(self.ds), "episodes": len(self.ds.episodes),
                "platforms": self.ds.platforms, "steps_done": len(self.losses),
                "loss_first": self.losses[0] if self.losses else None,
                "loss_last": self.losses[-1] if self.losses else None,
                "step_s_median": float(np.median(st)) if len(st) else None,
                "aux_loss_last": _last_finite(self.aux_losses),
                "scene_loss_last": self.scene_losses[-1] if self.scene_losses else None,
                "scene_validation": self.scene_val_log,
                "episode_validation": self.val_log,
                "frozen_vlm_samples_encoded": (self.features.computed
                                               if self.features is not None else None),
                "frozen_vlm_samples_loaded": (self.features.loaded
                                              if self.features is not None else None),
                "losses": self.losses,
                "aux_losses": [None if math.isnan(a) else a for a in self.aux_losses]}


def _last_finite(xs: list[float]) -> float | None:
    return next((x for x in reversed(xs) if math.isfinite(x)), None)


PROGRESS_LOG_S = 60.0   # s between progress lines when the bar is off
def train(cfg: TrainConfig) -> Trainer:
    """Run the whole training; checkpoint (+ loss.png, train.json) in cfg.out."""
    from tqdm import tqdm

    tr = Trainer(cfg)
    log.info("training %s on %d samples (%d episodes, %s) for %d steps, batch %d, seed %d",
             tr.policy.cfg.model_id, len(tr.ds), len(tr.ds.episodes), tr.ds.platforms, cfg.steps,
             cfg.batch, cfg.seed)
    bar = tqdm(range(cfg.steps), desc="train", unit="step", disable=not cfg.progress,
               dynamic_ncols=True)
    t_start = last_log = time.monotonic()
    tr.clock.start(t_start)
    t_check = None
    for i in bar:
        if cfg.max_minutes and time.monotonic() - t_start > 60 * cfg.max_minutes:
            # Without anneal_by_clock the schedule assumed cfg.steps: the learning rate has
            # not decayed all the way.
            (log.info if cfg.anneal_by_clock else log.warning)(
                "stopping after %d of %d steps: --max-minutes %.0f reached (learning rate "
                "%.2e)", i, cfg.steps, cfg.max_minutes, tr.sched.get_last_lr()[0])
            break
        v = tr.step()
        bar.set_postfix(loss=f"{v:.4f}", aux=f"{tr._aux_last:.3f}",
                        lr=f"{tr.sched.get_last_lr()[0]:.2e}",
                        **({"scene": f"{tr.scene_losses[-1]:.3f}"} if tr.scene_losses else {}))
        if i + 1 == BUDGET_CHECK_STEPS[0]:
            t_check = time.monotonic()
        elif i + 1 == BUDGET_CHECK_STEPS[1] and t_check is not None:
            now = time.monotonic()
            msg = budget_warning(cfg, i + 1, now - t_start,
                                 (now - t_check) / (BUDGET_CHECK_STEPS[1] - BUDGET_CHECK_STEPS[0]))
            if msg and tr.features is not None:
                # measured on the first pass, which encodes every sample it draws
                msg += "; with freeze_vlm the steps after the first pass over the data are faster"
            if msg:
                (log.info if cfg.anneal_by_clock else log.warning)("%s", msg)
        if not cfg.progress and (time.monotonic() - last_log >= PROGRESS_LOG_S
                                 or i + 1 == cfg.steps):
            # Without the bar (logs to a file) a line a minute says how far it is.
            last_log = time.monotonic()
            per = (last_log - t_start) / (i + 1)
            # no auxiliary loss: heads off, or no sample of the batch has a target (all after
            # its grasp), which the log used to print as "aux nan"
            aux = "-" if math.isnan(tr._aux_last) else f"{tr._aux_last:.3f}"
            log.info("step %d/%d: loss %.4f, aux %s, lr %.2e, %.2f s/step, %.0f min left",
                     i + 1, cfg.steps, v, aux, tr.sched.get_last_lr()[0], per,
                     per * (cfg.steps - i - 1) / 60)
        if tr.scenes is not None and ((i + 1) % cfg.scene_val_every == 0 or i == 0):
            _log_scene_validation(tr)
        if tr.validation is not None and ((i + 1) % cfg.val_every == 0 or i == 0):
            _log_episode_validation(tr)
        if cfg.checkpoint_every and (i + 1) % cfg.checkpoint_every == 0 and i + 1 < cfg.steps:
            tr.save(Path(cfg.out) / f"step-{i + 1:06d}")
    bar.close()
    if tr.scenes is not None and (not tr.scene_val_log or
                                  tr.scene_val_log[-1]["step"] != len(tr.losses)):
        _log_scene_validation(tr)
    if tr.validation is not None and tr.val_log[-1]["step"] != len(tr.losses):
        _log_episode_validation(tr)
    tr.save()
    if cfg.feature_cache and tr.features.computed:
        tr.features.save(cfg.feature_cache, *tr.features_key)
    return tr


def _log_scene_validation(tr: Trainer) -> None:
    r = tr.scene_validation()
    if r is not None:
        tr.scene_val_log.append(r)
        point = (f"; points at the named cube {r['named_point_acc']:.0%}, at some cube "
                 f"{r['named_point_on_a_cube']:.0%}" if "named_point_acc" in r else "")
        log.info("step %d: held-out scene views (%d rows): named object %.1f cm, every cube "
                 "%s cm (median; always the mean: %.1f cm)%s", r["step"], r["rows"],
                 r["named_cm_median"], r["cubes_cm_median"], r["mean_guess_cm"], point)
        if "named_cm_median_held_out" in r:
            log.info("step %d: the same scenes (%d rows) in held-out wordings: named object "
                     "%.1f cm%s", r["step"], r["rows_held_out"], r["named_cm_median_held_out"],
                     f", points at it {r['named_point_acc_held_out']:.0%}"
                     if "named_point_acc_held_out" in r else "")


def _log_episode_validation(tr: Trainer) -> None:
    r = tr.validation(tr)
    tr.val_log.append(r)
    log.info("step %d: flow-matching loss %.4f on held-out recordings (%d samples), %.4f on "
             "training samples", r["step"], r["val_loss"], r["samples"], r["train_loss"])
