"""`tether train-yaw-reader`: give a checkpoint's VLM a yaw reader (`tether_vlm.yaw_reader`),
trained on rendered scene views.

Why (docs/training.md, "The yaw reader"): the target head serves the named cube's position to
about a centimetre, but its yaw is a guess (17 deg median on scene views, where a guess scores
22.5): the trunk's tokens are 32 px wide and the cube about 8 px. A small convolutional net on
the pixels around the cube reads it.

Data: `tether scene-views` files (thousands of seeded scenes, at home and with the open hand
over the cube at any yaw, `--hand-near-yaw 0.785`). Each row's crop is centred where serving
would centre it: the named object's (x, y) at the height objects rest at, projected with the
scene's own camera calibration (`Camera.pixel`, the code the encoder serves with), plus a
random offset of `jitter_px` (standard deviation, clipped at twice that) for the head's own
position error. The target is the object's (cos 4 yaw, sin 4 yaw); the loss is their squared
error, with brightness and colour offsets drawn per crop. The last `val_fraction` of the
scenes are scored, not trained on: median and 90th-percentile yaw errors with the crop centred
and jittered, every `eval_every` steps, to the log, `yaw_reader.json` and `yaw_reader.png`.

Output: a copy of the init checkpoint with the reader's weights (`yaw_reader.*`) added to
`vlm.safetensors` and `vlm.yaw_reader` set in `config.json`. Nothing else changes; the served
target's yaw and the target token do.

`refine_position` (session 48): the reader also learns the object's offset from the crop's
centre (the jitter's own draw, in px), and serving moves the head's (x, y) to where the crop
puts the object. The held-out score then has the position error too: of the jittered crop's
centre (the head's error the jitter stands for) and of the reader's correction of it.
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

SCENES = ("aloha", "ur5e")   # tether_sim scenes, searched for the views' platform


class YawReaderTrainError(ValueError):
    """A bad `YawReaderTrainConfig`, or a checkpoint or scene-views file it cannot use."""


@dataclass(frozen=True)
class YawReaderTrainConfig:
    init: str                       # a checkpoint with a target token and target_norms
    scene_views: tuple[str, ...]    # `tether scene-views` files, one platform
    out: str
    steps: int = 1500
    batch: int = 128
    lr: float = 1e-3
    crop: int = 24                  # px
    channels: int = 32
    jitter_px: float = 2.5          # sd of the crop centre's offset (clipped at 2 sd)
    val_fraction: float = 0.1
    eval_every: int = 250
    seed: int = 0
    refine_position: bool = False   # also read, and serve, the object's position in the crop
    progress: bool = True

    def __post_init__(self) -> None:
        if not self.scene_views:
            raise YawReaderTrainError("scene_views: at least one `tether scene-views` file")
        if Path(self.out).resolve() == Path(self.init).resolve():
            raise YawReaderTrainError(f"out {self.out!r} is the init checkpoint: write a copy")
        if self.steps < 1 or self.batch < 1 or self.eval_every < 1:
            raise YawReaderTrainError("steps, batch and eval_every: at least 1")
        if not 0.0 < self.val_fraction < 1.0:
            raise YawReaderTrainError(f"val_fraction {self.val_fraction}: in (0, 1)")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise YawReaderTrainError(f"lr {self.lr}: a positive number")
        if not (self.jitter_px >= 0 and math.isfinite(self.jitter_px)):
            raise YawReaderTrainError(f"jitter_px {self.jitter_px}: >= 0")
        if self.crop < 8 or self.crop % 4 or self.channels < 1:
            raise YawReaderTrainError(f"crop {self.crop}, channels {self.channels}: the crop a "
                                      f"multiple of 4 px, at least 8; at least 1 channel")


def scene_camera(platform: str):
    """(tether_vlm Camera of the scene's first camera, rest height of its named object (m),
    the sim scene name) for a platform, from the sim scene that describes it."""
    import mujoco

    from tether_sim.embodiment import describe_scene
    from tether_sim.gateway import build_scene
    from tether_training.dataset import named_object
    from tether_vlm.yaw_reader import Camera

    for name in SCENES:
        scene = build_scene(name)
        if scene.platform != platform:
            continue
        desc = describe_scene(scene, width=224, height=224, camera_rate_hz=30.0,
                              control_rate_hz=500.0)
        cam = Camera.from_proto(desc.cameras[0])
        if cam.t_base_cam is None:
            raise YawReaderTrainError(f"{name}: its first camera {cam.name!r} is not fixed in "
                                      f"the base; a yaw reader projects into a fixed one")
        task = scene.tasks[scene.default_task]
        m, d = scene.model, mujoco.MjData(scene.model)
        scene.set_joints(d, scene.home)
        task.reset(m, d, np.random.default_rng(0))
        mujoco.mj_forward(m, d)
        objects = task.objects(m, d)
        o = named_object(task.instruction(), objects)
        if o is None:
            raise YawReaderTrainError(f"{name}: its task's instruction names no object")
        return cam, float(o.pose.translation.z), name
    raise YawReaderTrainError(f"platform {platform!r}: no sim scene ({', '.join(SCENES)}) "
                              f"describes it")


class YawReaderTrainer:
    """Cheap to construct from loaded arrays (`build` loads them); `step` / `score` / `save`."""

    def __init__(self, cfg: YawReaderTrainConfig, images: np.ndarray, xy: np.ndarray,
                 yaw: np.ndarray, scenes: np.ndarray, camera, rest_height: float) -> None:
        import torch

        from tether_vlm.yaw_reader import YawReader, YawReaderConfig

        self.cfg = cfg
        self.reader_cfg = YawReaderConfig(camera=camera.name, crop=cfg.crop,
                                          rest_height=rest_height, channels=cfg.channels,
                                          refine_position=cfg.refine_position)
        self.camera, self.xy = camera, np.asarray(xy, np.float64)
        self.images, self.yaw = images, yaw.astype(np.float32)
        self.uv = np.stack([camera.pixel(np.array([x, y, rest_height])) for x, y in xy])
        n_scenes = int(scenes.max()) + 1
        first_val = n_scenes - max(1, int(round(n_scenes * cfg.val_fraction)))
        self.train_rows = np.nonzero(scenes < first_val)[0]
        self.val_rows = np.nonzero(scenes >= first_val)[0]
        if not len(self.train_rows):
            raise YawReaderTrainError(f"{n_scenes} scenes: none left to train on after "
                                      f"holding out {cfg.val_fraction:.0%}")
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.module = YawReader(self.reader_cfg)
        self.opt = torch.optim.AdamW(self.module.parameters(), lr=cfg.lr, weight_decay=1e-4)
        self.sched = torch.optim.lr_scheduler.OneCycleLR(self.opt, cfg.lr,
                                                         total_steps=cfg.steps)
        self.losses: list[float] = []
        self.log: list[dict] = []

    def crops(self, rows: np.ndarray, jitter: bool,
              rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(crops [B, S, S, 3], their centres' normalised (u, v) [B, 2], the object's offset
        from each crop's centre in the reader's raw units [B, 2])."""
        from tether_vlm.yaw_reader import OFFSET_UNITS_PX, crop_at, crop_centre_px

        h, w = self.images.shape[1:3]
        out = np.empty((len(rows), self.cfg.crop, self.cfg.crop, 3), np.uint8)
        centres = np.empty((len(rows), 2))
        offsets = np.empty((len(rows), 2), np.float32)
        for k, r in enumerate(rows):
            uv = self.uv[r]
            if jitter and self.cfg.jitter_px > 0:
                off = np.clip(rng.normal(0, self.cfg.jitter_px, 2), -2 * self.cfg.jitter_px,
                              2 * self.cfg.jitter_px)
                uv = uv + off / (w, h)
            out[k], centres[k] = crop_at(self.images[r], uv, self.cfg.crop), uv
            offsets[k] = (self.uv[r] * (w, h) - crop_centre_px((h, w), uv)) / OFFSET_UNITS_PX
        return out, centres, offsets

    def step(self) -> float:
        import torch

        self.module.train()
        rows = self.rng.choice(self.train_rows, self.cfg.batch)
        crops, _, offsets = self.crops(rows, True, self.rng)
        x = torch.from_numpy(crops).float()
        # colour jitter: brightness and per-channel offsets
        x = x * (1 + 0.2 * (torch.rand(len(rows), 1, 1, 1) - 0.5)) + \
            25.0 * (torch.rand(len(rows), 1, 1, 3) - 0.5)
        want = self.yaw[rows]
        if self.cfg.refine_position:
            want = np.concatenate([want, offsets], 1)
        loss = ((self.module(x.clamp(0, 255)) - torch.from_numpy(want)) ** 2).mean()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        # a session-42 run at lr 2e-3 without it collapsed to one answer after its peak
        torch.nn.utils.clip_grad_norm_(self.module.parameters(), 1.0)
        self.opt.step()
        self.sched.step()
        v = float(loss.detach())
        if not math.isfinite(v):
            raise YawReaderTrainError(f"loss is {v} at step {len(self.losses)}")
        self.losses.append(v)
        return v

    def errors(self, rows: np.ndarray, jitter: bool) -> dict[str, np.ndarray]:
        """Of the reader on `rows`, crops centred or jittered with a fixed draw (the same one
        at every score): "yaw" errors (deg, quarter-turn); with refine_position also the
        position errors (cm) of the crops' centres ("placed") and of the reader's, as served
        ("read")."""
        import torch

        from tether_vlm.yaw_reader import read_at, unit_features

        self.module.eval()
        rng = np.random.default_rng(12345)
        yaw, placed, read = [], [], []
        for j in range(0, len(rows), 512):
            part = rows[j:j + 512]
            crops, centres, _ = self.crops(part, jitter, rng)
            with torch.no_grad():
                raw = self.module(torch.from_numpy(crops)).numpy()
            yaw.append(unit_features(raw[:, :2]))
            if self.cfg.refine_position:
                z = self.reader_cfg.rest_height
                for r, uv in zip(part, centres):   # as served: both passes
                    placed.append(self.camera.ground_point(uv, z) - self.xy[r])
                    seen, _ = read_at(self.module, self.images[r], self.camera, uv,
                                      self.reader_cfg)
                    read.append(seen - self.xy[r])
        out = {"yaw": yaw_error_deg(np.concatenate(yaw), self.yaw[rows])}
        if placed:
            out["placed"] = 100 * np.linalg.norm(np.array(placed), axis=1)
            out["read"] = 100 * np.linalg.norm(np.array(read), axis=1)
        return out

    def score(self) -> dict:
        out = {"step": len(self.losses)}
        for name, jitter in (("centred", False), ("jittered", True)):
            e = self.errors(self.val_rows, jitter)
            out[f"val_{name}_deg"] = round(float(np.median(e["yaw"])), 2)
            out[f"val_{name}_p90_deg"] = round(float(np.percentile(e["yaw"], 90)), 2)
            if jitter and "read" in e:
                for k in ("placed", "read"):
                    out[f"val_{k}_cm"] = round(float(np.median(e[k])), 2)
                    out[f"val_{k}_p90_cm"] = round(float(np.percentile(e[k], 90)), 2)
        return out

    def save(self) -> Path:
        """A copy of the init checkpoint with the reader's weights and config added."""
        from safetensors.torch import load_file, save_file

        from tether_expert.checkpoint import copy_checkpoint_files
        from tether_vlm.configs import to_dict

        out, init = Path(self.cfg.out), Path(self.cfg.init)
        copy_checkpoint_files(init, out)
        weights = {k: v for k, v in load_file(str(init / "vlm.safetensors")).items()
                   if not k.startswith("yaw_reader.")}
        for k, v in self.module.state_dict().items():
            weights[f"yaw_reader.{k}"] = v.detach().contiguous().clone()
        save_file(weights, str(out / "vlm.safetensors"))
        config = json.loads((init / "config.json").read_text())
        config["vlm"]["yaw_reader"] = to_dict(self.reader_cfg)
        (out / "config.json").write_text(json.dumps(config, indent=1) + "\n")
        (out / "yaw_reader.json").write_text(json.dumps(self.summary(), indent=1))
        write_yaw_reader_plot(self.log, out / "yaw_reader.png")
        return out

    def summary(self) -> dict:
        from tether_vlm.configs import to_dict

        return {"config": {**asdict(self.cfg), "scene_views": list(self.cfg.scene_views)},
                "reader": to_dict(self.reader_cfg),
                "rows": {"train": len(self.train_rows), "val": len(self.val_rows)},
                "steps_done": len(self.losses), "scores": self.log,
                "losses": [round(v, 5) for v in self.losses]}


def write_yaw_reader_plot(scores: list[dict], path: Path) -> None:
    """Held-out yaw error (median and 90th percentile, centred and jittered crops) over the
    steps, against a guess's 22.5 deg; beside it, for a refining reader, the position error
    of the jittered crops' centres and of the reader's answer."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [s["step"] for s in scores]
    refining = bool(scores) and "val_read_cm" in scores[-1]
    fig, axes = plt.subplots(1, 2 if refining else 1, figsize=(11 if refining else 6, 4),
                             squeeze=False)
    ax = axes[0, 0]
    for name, style in (("centred", "-o"), ("jittered", "-s")):
        ax.plot(steps, [s[f"val_{name}_deg"] for s in scores], style, label=f"{name} median")
        ax.plot(steps, [s[f"val_{name}_p90_deg"] for s in scores], style, alpha=0.4,
                label=f"{name} 90th pct")
    ax.axhline(22.5, color="grey", lw=0.8, ls=":", label="a guess (22.5)")
    ax.set(xlabel="step", ylabel="deg", title="held-out scene views: yaw error")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    if refining:
        ax = axes[0, 1]
        for k, label, style in (("placed", "jittered crop's centre", "--"),
                                ("read", "reader (served)", "-^")):
            ax.plot(steps, [s[f"val_{k}_cm"] for s in scores], style, label=f"{label} median")
            ax.plot(steps, [s[f"val_{k}_p90_cm"] for s in scores], style, alpha=0.4,
                    label=f"{label} 90th pct")
        ax.set(xlabel="step", ylabel="cm", title="held-out scene views: position error")
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def load_views(cfg: YawReaderTrainConfig, size: int):
    """(platform, images [N, size, size, 3] of the first camera, decoded at the size the
    encoder is served at, xy [N, 2], yaw features [N, 2], scene index [N]) of every named
    row of the scene-views files (scenes numbered across the files, so validation takes
    whole scenes of the last file)."""
    from tether_training.scene_views import SceneViews, SceneViewsError

    platform, images, xy, yaw, scenes = None, [], [], [], []
    base = 0
    for path in cfg.scene_views:
        try:
            v = SceneViews.load(path)
        except SceneViewsError as e:
            raise YawReaderTrainError(str(e)) from None
        if platform is not None and v.platform != platform:
            raise YawReaderTrainError(f"{path}: platform {v.platform!r}, the others are "
                                      f"{platform!r} (one platform per reader)")
        platform = v.platform
        decoded: dict[int, np.ndarray] = {}
        for scene, _, target, _ in v.rows:
            if scene not in decoded:
                decoded[scene] = v.images(scene, size)[0]
            images.append(decoded[scene])
            xy.append(target[:2])
            yaw.append(target[2:])
            scenes.append(base + scene)
        base += len(v)
    return platform, np.stack(images), np.array(xy), np.array(yaw), np.array(scenes)


def train_yaw_reader(cfg: YawReaderTrainConfig) -> YawReaderTrainer:
    from tqdm import tqdm

    from tether_vlm.model import vlm_config_from_checkpoint

    try:
        vcfg = vlm_config_from_checkpoint(Path(cfg.init))
    except (FileNotFoundError, ValueError) as e:
        raise YawReaderTrainError(f"init {cfg.init}: {e}") from None
    t0 = time.perf_counter()
    platform, images, xy, yaw, scenes = load_views(cfg, vcfg.image_size)
    if vcfg.target_units(platform) is None:
        raise YawReaderTrainError(f"init {cfg.init}: its VLM serves no target for {platform!r} "
                                  f"(target_norms), so there is nowhere to read the yaw")
    camera, rest, scene_name = scene_camera(platform)
    log.info("yaw reader: %d rows of %s (%s camera %r, objects rest at z=%.3f m), loaded in "
             "%.0f s", len(images), platform, scene_name, camera.name, rest,
             time.perf_counter() - t0)
    tr = YawReaderTrainer(cfg, images, xy, yaw, scenes, camera, rest)
    tr.log.append(tr.score())
    _log_score(tr.log[-1])
    bar = tqdm(range(cfg.steps), desc="yaw reader", unit="step", disable=not cfg.progress,
               dynamic_ncols=True)
    for i in bar:
        loss = tr.step()
        if (i + 1) % cfg.eval_every == 0 or i + 1 == cfg.steps:
            tr.log.append(tr.score())
            _log_score(tr.log[-1])
        bar.set_postfix(loss=f"{loss:.4f}", val=tr.log[-1]["val_centred_deg"])
    tr.save()
    return tr


def _log_score(s: dict) -> None:
    log.info("yaw reader step %d: held-out yaw %.2f deg median (90th pct %.2f), jittered "
             "crops %.2f (%.2f)", s["step"], s["val_centred_deg"], s["val_centred_p90_deg"],
             s["val_jittered_deg"], s["val_jittered_p90_deg"])
    if "val_read_cm" in s:
        log.info("yaw reader step %d: held-out position %.2f cm median (90th pct %.2f) where "
                 "the jittered crops were placed %.2f (%.2f)", s["step"], s["val_read_cm"],
                 s["val_read_p90_cm"], s["val_placed_cm"], s["val_placed_p90_cm"])
