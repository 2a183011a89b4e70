"""`tether train-target`: fine-tune only the VLM's target module (`tether_vlm.target`: the
attention pool and the named head) of a checkpoint, on its frozen trunk's visual tokens.

Why (session 40, docs/training-history.md): the shipped ALOHA checkpoint served the named
cube's position to 0.5-1.3 cm, but not its yaw. The quarter-turn features (cos 4 yaw, sin 4 yaw)
came out with a norm of 0.02-0.57, where every training target has norm 1, and pointed nowhere
in particular: 16 deg median error on held-out recordings, where a guess scores 22.5. The
expert's target input was trained on the recorded yaw, so served a near-zero one it hardly
turned the wrist: its first closes were as far off the cube's faces as the hand was at home,
and most of its failures were cubes turned 20-45 deg. A probe on the cached visual tokens read
the yaw to 9-13 deg: the trunk sees it; the pool and head, trained jointly for 3000 steps at
session 29, never learned to read it out.

What it changes: only the pool and the named head, so the served target and the target token
(the embedding of that prediction, which the expert also reads) change, and nothing else the
expert reads. The expert, its stats and the trunk are the init checkpoint's, copied.

Data: each sample before the first grasp (`target_valid`) of the recordings, with its visual
tokens from `--feature-cache` (written by a `tether train --freeze-vlm` run on the same VLM,
augmentation included; samples it lacks are encoded here, without augmentation). The targets
are normalised with the checkpoint's own `target_norms`, the units its encoder serves in. The
last `held_out` episodes are scored, not trained on: the median position and yaw errors every
`eval_every` steps go to the log, `target.json` and `target.png`.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from tether_training.served_target import yaw_error_deg

log = logging.getLogger("tether.training")

ENCODE_BATCH = 16   # samples per VLM forward for those the cache lacks


class TargetHeadError(ValueError):
    """A bad `TargetHeadConfig`, or a checkpoint or dataset it cannot train on."""


@dataclass(frozen=True)
class TargetHeadConfig:
    episodes: tuple[str, ...]
    init: str                      # a checkpoint directory with a target token
    out: str
    feature_cache: str = ""        # `tether train --feature-cache` file for the same VLM
    scene_views: tuple[str, ...] = ()  # `tether scene-views` files: more scenes, at home
    steps: int = 1500
    batch: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.01
    yaw_weight: float = 2.0        # the yaw features' share of the loss against x, y's 1
    held_out: int = 16             # the last N episodes are scored, not trained on
    eval_every: int = 250
    seed: int = 0
    stride: int = 6                # as the run that wrote the cache (other samples: encoded)
    successful_only: bool = False
    # The augmentation the cache's rows were drawn with (its fingerprint covers them):
    # `tether train`'s defaults and flags of the same names.
    jitter: float = 0.2
    prompt_dropout: float = 0.15
    paraphrase_keep: float = 0.25
    word_noise: float = 0.0
    threads: int = 2
    progress: bool = True

    def __post_init__(self) -> None:
        if not self.episodes:
            raise TargetHeadError("episodes: at least one recording pattern")
        if self.steps < 1 or self.batch < 1 or self.eval_every < 1:
            raise TargetHeadError(f"steps {self.steps}, batch {self.batch} and eval_every "
                                  f"{self.eval_every}: each must be >= 1")
        if not (self.lr > 0 and self.weight_decay >= 0 and self.yaw_weight >= 0):
            raise TargetHeadError(f"lr {self.lr} must be > 0, weight_decay "
                                  f"{self.weight_decay} and yaw_weight {self.yaw_weight} >= 0")
        if self.held_out < 0:
            raise TargetHeadError(f"held_out {self.held_out}: must be >= 0 (0: none scored)")
        init = Path(self.init)
        if not (init / "config.json").is_file():
            raise TargetHeadError(f"init {self.init!r}: not a checkpoint directory (no "
                                  f"config.json)")
        if Path(self.out).resolve() == init.resolve():
            raise TargetHeadError(f"out {self.out!r} is the init checkpoint: write a copy")


class TargetHeadTrainer:
    """The init policy, the pre-grasp samples' visual tokens and normalised targets, and the
    optimiser of the target module; `step()` is one update, `score()` the held-out errors."""

    def __init__(self, cfg: TargetHeadConfig) -> None:
        import torch

        from tether_training.train import TrainConfig, Trainer, seed_everything

        self.cfg = cfg
        torch.set_num_threads(cfg.threads)
        seed_everything(cfg.seed)
        ccfg = json.loads((Path(cfg.init) / "config.json").read_text())
        if not ccfg.get("vlm", {}).get("target_token"):
            raise TargetHeadError(f"init {cfg.init!r}: its VLM has no target token to train "
                                  f"(a checkpoint trained with --target-token)")
        # The trainer of a frozen stage loads the checkpoint, the recordings and the cache
        # exactly as `tether train --freeze-vlm` does; its own optimiser is not used.
        self.tr = Trainer(TrainConfig(
            episodes=cfg.episodes, out=cfg.out, init=cfg.init, freeze_vlm=True,
            feature_cache=cfg.feature_cache, stride=cfg.stride, seed=cfg.seed,
            successful_only=cfg.successful_only, action_mode=ccfg.get("action_mode", "joint"),
            jitter=cfg.jitter, prompt_dropout=cfg.prompt_dropout,
            paraphrase_keep=cfg.paraphrase_keep, word_noise=cfg.word_noise,
            threads=cfg.threads, progress=False))
        self.vlm, ds = self.tr.vlm, self.tr.ds
        self.module = self.vlm.target
        rows, episodes = [], []
        for i, (ei, k) in enumerate(ds.index):
            e = ds.episodes[ei]
            if e.target is not None and e.target_valid is not None and e.target_valid[k]:
                rows.append(i)
                episodes.append(ei)
        if not rows:
            raise TargetHeadError("no sample before a first grasp with a recorded target: the "
                                  "recordings need object poses (sim recordings have them)")
        platforms = [ds.episodes[ds.index[i][0]].platform for i in rows]
        targets = [self._normalised(p, ds.episodes[ds.index[i][0]].target)
                   for p, i in zip(platforms, rows)]
        visual = self._visual(rows)
        last = sorted(set(episodes))[-cfg.held_out:] if cfg.held_out else []
        held = np.isin(episodes, last)
        if held.all():
            raise TargetHeadError(f"held_out {cfg.held_out}: that is every episode "
                                  f"({len(set(episodes))}); train on more recordings")
        self.scene_rows = 0
        if cfg.scene_views:
            v_vis, v_targets, v_platforms = self._scene_views()
            visual = torch.cat([visual, v_vis])
            targets += v_targets
            platforms += v_platforms
            held = np.concatenate([held, np.zeros(len(v_targets), bool)])
            self.scene_rows = len(v_targets)
        self.targets = np.stack(targets)
        # per row, the metres of one normalised unit of x and y (scores in cm)
        self.scales = np.stack([np.asarray(self.vlm.cfg.target_units(p)[2:], np.float64)
                                for p in platforms])
        self.visual = visual
        self.train_rows, self.test_rows = np.nonzero(~held)[0], np.nonzero(held)[0]
        self.episodes = (len(set(episodes)) - len(last), len(last))
        self.module.requires_grad_(True)
        self.params = list(self.module.pool.parameters()) + list(self.module.named.parameters())
        self.opt = torch.optim.AdamW(self.params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.gen = torch.Generator().manual_seed(cfg.seed + 11)
        self.weight = torch.tensor([1.0, 1.0, cfg.yaw_weight, cfg.yaw_weight])
        self.losses: list[float] = []
        self.log: list[dict] = []

    def _normalised(self, platform: str, target) -> np.ndarray:
        units = self.vlm.cfg.target_units(platform)
        if units is None:
            raise TargetHeadError(f"the checkpoint's VLM has no target units for platform "
                                  f"{platform!r} (config.json vlm.target_norms)")
        t = np.asarray(target, np.float32).copy()
        t[:2] = (t[:2] - np.asarray(units[:2], np.float32)) / np.asarray(units[2:], np.float32)
        return t

    def _visual(self, rows: list[int]):
        """[N, T, D] float16 visual tokens of `rows`: the cache's, the rest encoded now."""
        import torch

        feats = self.tr.features
        missing = [i for i in rows if not feats.has(i)]
        if missing:
            log.info("target head: encoding %d samples the feature cache lacks (of %d)",
                     len(missing), len(rows))
            for j in range(0, len(missing), ENCODE_BATCH):
                feats.features(self.tr.make_batch(missing[j:j + ENCODE_BATCH], train=False))
            if self.cfg.feature_cache:
                feats.save(self.cfg.feature_cache, *self.tr.features_key)
        return torch.stack([feats.visual(i) for i in rows])

    def _scene_views(self):
        """Every row of the scene-view files, encoded now (colour jitter and paraphrases as
        in training, speed 0 as the smoother sends): visual tokens [N, T, D] float16 and
        normalised targets."""
        import torch
        from tqdm import tqdm

        from tether_training.forward import vlm_features
        from tether_training.scene_views import SceneViewsError, SceneViewSource

        try:
            src = SceneViewSource(self.cfg.scene_views, self.vlm.cfg.image_size, self.cfg.seed,
                                  0.0)
        except (SceneViewsError, OSError, ValueError) as e:
            raise TargetHeadError(f"scene views: {e}") from None
        recorded = {e.platform for e in self.tr.ds.episodes}
        vis, targets, platforms = [], [], []
        for f, (path, v) in enumerate(zip(src.paths, src.views)):
            if v.platform not in recorded:
                raise TargetHeadError(f"scene views {path}: platform {v.platform!r}, but the "
                                      f"recordings are {sorted(recorded)}")
            rows = list(range(len(v.rows)))
            log.info("target head: encoding %d scene views of %s", len(rows), path)
            for j in tqdm(range(0, len(rows), ENCODE_BATCH), desc="scene views", unit="batch",
                          disable=not self.cfg.progress, dynamic_ncols=True):
                b = src.make(f, rows[j:j + ENCODE_BATCH], self.tr.aug.prompt,
                             self.tr.aug.images)
                with torch.no_grad():
                    vis.append(vlm_features(self.vlm, b.images, b.prompts).visual.half())
                targets += [self._normalised(v.platform, t) for t in b.target.numpy()]
                platforms += [v.platform] * len(b.prompts)
        return torch.cat(vis), targets, platforms

    def predict(self, rows: np.ndarray):
        return self.module.named(self.module.pool(self.visual[rows].float()))

    def step(self) -> float:
        import torch

        self.module.train()
        pick = torch.randint(0, len(self.train_rows), (self.cfg.batch,), generator=self.gen)
        rows = self.train_rows[pick.numpy()]
        err = (self.predict(rows) - torch.as_tensor(self.targets[rows])) ** 2
        loss = (err * self.weight).sum(1).mean() / float(self.weight.sum())
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        v = float(loss.detach())
        if not math.isfinite(v):
            raise TargetHeadError(f"loss is {v} at step {len(self.losses)}")
        self.losses.append(v)
        return v

    def score(self) -> dict:
        """Median errors on the held-out and on the training samples (position in cm from the
        normalised units back to metres; yaw in degrees; the yaw features' norm)."""
        import torch

        self.module.eval()
        out = {"step": len(self.losses)}
        for name, rows in (("held_out", self.test_rows), ("train", self.train_rows)):
            if not len(rows):
                continue
            with torch.no_grad():
                p = np.concatenate([self.predict(rows[j:j + 512]).numpy()
                                    for j in range(0, len(rows), 512)])
            t = self.targets[rows]
            out[f"{name}_position_cm"] = round(100 * float(np.median(
                np.linalg.norm((p[:, :2] - t[:, :2]) * self.scales[rows], axis=1))), 2)
            out[f"{name}_yaw_deg"] = round(float(np.median(yaw_error_deg(p[:, 2:], t[:, 2:]))), 1)
            out[f"{name}_yaw_norm"] = round(float(np.median(np.linalg.norm(p[:, 2:], axis=1))), 2)
        return out

    def save(self) -> Path:
        """A copy of the init checkpoint with the new target weights, target.json, target.png."""
        from safetensors.torch import load_file, save_file

        from tether_expert.checkpoint import copy_checkpoint_files

        out, init = Path(self.cfg.out), Path(self.cfg.init)
        copy_checkpoint_files(init, out)
        weights = load_file(str(init / "vlm.safetensors"))
        for k, v in self.module.state_dict().items():
            if f"target.{k}" not in weights:
                raise TargetHeadError(f"{init / 'vlm.safetensors'} has no target.{k}")
            weights[f"target.{k}"] = v.detach().contiguous().clone()
        save_file(weights, str(out / "vlm.safetensors"))
        (out / "target.json").write_text(json.dumps(self.summary(), indent=1))
        write_target_plot(self.log, out / "target.png")
        return out

    def summary(self) -> dict:
        return {"config": {**asdict(self.cfg), "episodes": list(self.cfg.episodes)},
                "samples": {"train": len(self.train_rows), "held_out": len(self.test_rows),
                            "scene_views": self.scene_rows},
                "episodes": {"train": self.episodes[0], "held_out": self.episodes[1]},
                "steps_done": len(self.losses), "scores": self.log, "losses": self.losses}


def write_target_plot(scores: list[dict], path: Path) -> None:
    """Held-out (and training) position and yaw errors over the steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [s["step"] for s in scores]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for name, style in (("held_out", "-o"), ("train", "--")):
        if f"{name}_yaw_deg" in scores[0]:
            a.plot(steps, [s[f"{name}_position_cm"] for s in scores], style, label=name)
            b.plot(steps, [s[f"{name}_yaw_deg"] for s in scores], style, label=name)
    b.axhline(22.5, color="grey", lw=0.8, ls=":", label="a guess (22.5)")
    a.set(xlabel="step", ylabel="cm (median)", title="named object position error")
    b.set(xlabel="step", ylabel="deg (median)", title="named object yaw error (quarter turns)")
    a.legend()
    b.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def train_target_head(cfg: TargetHeadConfig) -> TargetHeadTrainer:
    """Run it; the checkpoint (+ target.json, target.png) in cfg.out."""
    from tqdm import tqdm

    th = TargetHeadTrainer(cfg)
    log.info("target head of %s: %d samples (%d before the first grasp from %d episodes, %d "
             "scene views), %d samples of the last %d episodes held out; %d steps, batch %d, "
             "lr %.1e", cfg.init, len(th.train_rows), len(th.train_rows) - th.scene_rows,
             th.episodes[0], th.scene_rows, len(th.test_rows), th.episodes[1], cfg.steps,
             cfg.batch, cfg.lr)
    th.log.append(th.score())
    _log_score(th.log[-1])
    bar = tqdm(range(cfg.steps), desc="target", unit="step", disable=not cfg.progress,
               dynamic_ncols=True)
    t0 = time.monotonic()
    for i in bar:
        v = th.step()
        bar.set_postfix(loss=f"{v:.4f}")
        if (i + 1) % cfg.eval_every == 0 or i + 1 == cfg.steps:
            th.log.append(th.score())
            _log_score(th.log[-1])
    bar.close()
    log.info("target head: %d steps in %.0f s", cfg.steps, time.monotonic() - t0)
    th.save()
    return th


def _log_score(s: dict) -> None:
    held = (f"held-out position {s['held_out_position_cm']} cm, yaw {s['held_out_yaw_deg']} "
            f"deg (norm {s['held_out_yaw_norm']}); " if "held_out_yaw_deg" in s else "")
    log.info("step %d: %strain position %s cm, yaw %s deg (medians)", s["step"], held,
             s.get("train_position_cm"), s.get("train_yaw_deg"))
