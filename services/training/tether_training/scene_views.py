"""Rendered first views of seeded scenes, for the auxiliary localisation losses only.

A demonstration costs 14-20 s of real time, so the shipped data has about 140 UR5e scenes, and
the from-scratch vision tower learns where the named cube is from those alone: on new scenes
the policy closes its gripper in one patch of the table whichever cube is named
(docs/training.md, "Results"). Where the cubes are does not need a demonstration, though: the
sim can reset a seeded scene, put the arm at home (where every episode starts, and where the
direction of the whole reach is decided) and render every described camera in about 20 ms. This
module does that for thousands of seeds and stores, per scene, the JPEG views (encoded like the
gateway's frames), every cube's (x, y) and the named object's target, in one .npz (no pickled
objects). `tether train --scene-views FILE` then adds a batch of them to every step, for the
localisation heads only (`train.py`): no actions, so the expert is not involved.

Each scene is used with one instruction per cube colour present, so one image teaches the
language side to pick out each colour (the instruction's colour word is swapped; the rest is the
task's own wording, which the paraphraser varies during training).

Seeds: demonstrations use 0..279 and evaluation starts at 1000, so scene views default to
seeds from 100,000 on: none of them is an evaluated scene.

`hand_near` (a fraction of the scenes): an arm is posed by IK with its open hand over a random
cube instead of at home (on two arms, the arm whose hand starts nearest that cube, as the one
that picks it), 0-12 cm above the grasp point and up to 1.5-5 cm
off it horizontally (more the higher it is), as a policy's hand is just before it closes. The
views at home never show the arm covering a cube, and in closed loop the served target's
error grew from 1.6 cm (median, hand far away) to a 90th percentile of 4-6 cm with the hand
within 6 cm of the cube, and the hand pushed the cube instead of grasping it. (Session 20's
one run with such views did worse: docs/training-history-14-28.md.) The hand's yaw is the
cube's grasp yaw within +-`hand_near_yaw` (0.3 rad). The demonstrator turns the wrist to the
grasp yaw on the way, so in every recorded frame near a cube the wrist's own turn says the
cube's yaw; views with `hand_near_yaw` pi/4 show the cube at every angle to the hand, so that
its yaw has to be read from the cube (session 40: the closed-loop policy approaches with the
wrist unturned, and the target head trained on recordings misread the yaw there).
"""

from __future__ import annotations

import json
import logging
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger("tether.training.scene_views")

DEFAULT_SEED = 100_000
FORMAT = "tether-scene-views-v1"


class SceneViewsError(ValueError):
    """A scene-views file or request that cannot work."""


@dataclass(frozen=True)
class SceneViewsConfig:
    embodiment: str = "ur5e"
    task: str = ""               # "" = the scene's default task
    scenes: int = 2000
    seed: int = DEFAULT_SEED
    image_size: int = 224        # the gateway's camera size (tether_sim.scene.IMAGE_SIZE)
    jpeg_quality: int = 90       # the gateway's default (GatewayConfig.jpeg_quality)
    hand_near: float = 0.0       # fraction of scenes with the open hand posed over a cube
    hand_near_yaw: float = 0.3   # rad: the posed hand's yaw is the grasp yaw +- this

    def __post_init__(self) -> None:
        if not 0.0 <= self.hand_near <= 1.0:
            raise SceneViewsError(f"hand_near {self.hand_near}: a fraction in [0, 1]")
        if not 0.0 <= self.hand_near_yaw <= np.pi / 2:
            raise SceneViewsError(f"hand_near_yaw {self.hand_near_yaw}: radians in [0, pi/2] "
                                  f"(a cube is symmetric under quarter turns)")
        if self.scenes < 1:
            raise SceneViewsError(f"scenes {self.scenes}: at least 1")
        if not 1 <= self.jpeg_quality <= 100:
            raise SceneViewsError(f"jpeg_quality {self.jpeg_quality}: in [1, 100]")
        if self.seed < 0:
            raise SceneViewsError(f"seed {self.seed}: must be >= 0")


@dataclass
class SceneViews:
    """Scenes x cameras JPEG views plus per-scene cube positions; `named` rows pair a scene
    with an instruction (one per cube colour present)."""

    platform: str
    cameras: tuple[str, ...]
    view_direction: str          # of the first camera (what the smoother sends)
    fps: int
    seeds: np.ndarray            # int [N]
    jpeg: list[list[bytes]]      # [N][C]
    cubes: np.ndarray            # float32 [N, 6] (x, y) per CUBE_COLOURS colour
    cubes_mask: np.ndarray       # bool [N, 6]
    rows: list[tuple[int, str, np.ndarray, int]]   # (scene, instruction, target [4], cube idx)
    cube_uv: np.ndarray          # float32 [N, 3, 2] first camera (dataset.cube_pixels)
    cube_uv_mask: np.ndarray     # bool [N, 3]: in view (False: unknown or outside)

    def __len__(self) -> int:
        return len(self.seeds)

    def split(self, val_fraction: float) -> tuple[list[int], list[int]]:
        """Row indices (train, validation): the last scenes are validation, whole scenes."""
        n_val = int(round(len(self) * val_fraction))
        first_val = len(self) - n_val
        train = [i for i, r in enumerate(self.rows) if r[0] < first_val]
        val = [i for i, r in enumerate(self.rows) if r[0] >= first_val]
        return train, val

    def images(self, scene: int, size: int) -> np.ndarray:
        from tether_training.dataset import decode_frame

        return np.stack([decode_frame(b, size) for b in self.jpeg[scene]])

    # -- storage: flat arrays only, so loading never unpickles -----------------------------
    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        flat = [b for row in self.jpeg for b in row]
        offsets = np.cumsum([0] + [len(b) for b in flat]).astype(np.int64)
        meta = {"format": FORMAT, "platform": self.platform, "cameras": list(self.cameras),
                "view_direction": self.view_direction, "fps": self.fps,
                "rows": [[s, ins, int(c)] for s, ins, _, c in self.rows]}
        np.savez(path, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8),
                 jpeg=np.frombuffer(b"".join(flat), np.uint8), offsets=offsets,
                 seeds=self.seeds, cubes=self.cubes, cubes_mask=self.cubes_mask,
                 cube_uv=self.cube_uv, cube_uv_mask=self.cube_uv_mask,
                 targets=np.stack([r[2] for r in self.rows]).astype(np.float32))
        return path

    @classmethod
    def load(cls, path: str | Path) -> "SceneViews":
        path = Path(path)
        if not path.exists():
            raise SceneViewsError(f"{path}: no such scene-views file (make one with "
                                  f"`tether scene-views --out {path}`)")
        try:
            z = np.load(path, allow_pickle=False)
        except (OSError, ValueError, zipfile.BadZipFile) as e:
            raise SceneViewsError(f"{path}: not a scene-views file (not an .npz: {e})") from None
        with z:
            try:
                meta = json.loads(bytes(z["meta"]).decode())
                data, off = z["jpeg"].tobytes(), z["offsets"]
                seeds, cubes, mask, targets, uv, uv_mask = (z[k] for k in (
                    "seeds", "cubes", "cubes_mask", "targets", "cube_uv", "cube_uv_mask"))
            except KeyError as e:
                raise SceneViewsError(f"{path}: not a scene-views file (missing {e})") from None
        if meta.get("format") != FORMAT:
            raise SceneViewsError(f"{path}: format {meta.get('format')!r}, expected {FORMAT!r}")
        n_cam = len(meta["cameras"])
        flat = [data[off[i]:off[i + 1]] for i in range(len(off) - 1)]
        if len(flat) != len(seeds) * n_cam or len(targets) != len(meta["rows"]):
            raise SceneViewsError(f"{path}: {len(flat)} views for {len(seeds)} scenes x "
                                  f"{n_cam} cameras, {len(targets)} targets for "
                                  f"{len(meta['rows'])} rows: the file is inconsistent")
        jpeg = [flat[i * n_cam:(i + 1) * n_cam] for i in range(len(seeds))]
        rows = [(int(s), str(ins), targets[i], int(c)) for i, (s, ins, c) in
                enumerate(meta["rows"])]
        return cls(platform=meta["platform"], cameras=tuple(meta["cameras"]),
                   view_direction=meta["view_direction"], fps=int(meta["fps"]),
                   seeds=seeds, jpeg=jpeg, cubes=cubes, cubes_mask=mask, rows=rows,
                   cube_uv=uv, cube_uv_mask=uv_mask)


def _colour_variants(instruction: str, objects) -> list[tuple[str, object]]:
    """(instruction, object) for every cube the scene has: the instruction's colour word
    swapped for each cube's colour. A scene with one cube (ALOHA's transfer of the red cube)
    gives one row; an instruction that names no cube gives none."""
    from tether_training.dataset import CUBE_COLOURS, named_object

    named = named_object(instruction, objects)
    if named is None:
        return []
    current = named.name.split("_")[0]
    words = instruction.split(" ")
    out = []
    for o in objects:
        colour = o.name.split("_")[0]
        if o.name.endswith("cube") and colour in CUBE_COLOURS:
            out.append((" ".join(colour if w == current else w for w in words), o))
    return out


# m: hand_near poses, above the grasp point (the cube's centre) and the horizontal offset's
# radius at the lowest and the highest of them
NEAR_HEIGHT = (0.0, 0.12)
NEAR_RADIUS = (0.015, 0.05)


def near_radius(up: float) -> float:
    """The largest horizontal offset of a hand_near pose `up` metres above the grasp point:
    from NEAR_RADIUS[0] at the lowest height to NEAR_RADIUS[1] at the highest."""
    frac = (up - NEAR_HEIGHT[0]) / (NEAR_HEIGHT[1] - NEAR_HEIGHT[0])
    return NEAR_RADIUS[0] + frac * (NEAR_RADIUS[1] - NEAR_RADIUS[0])


class HandNear:
    """Poses an arm's open hand over a cube by IK (`SceneViewsConfig.hand_near`): the arm whose
    hand is nearest the cube at home. `arm` is the arm of the last pose."""

    def __init__(self, desc, home: np.ndarray, yaw_spread: float = 0.3) -> None:
        from tether_sim.ik import Kinematics

        self.kin = Kinematics(desc)
        self.home = np.asarray(home, np.float64)
        self.yaw_spread = float(yaw_spread)
        # per arm: the tool point at home and the grasp orientation at yaw 0
        self.rest = {a.arm_index: self.kin.fk(a.arm_index, self.home) for a in desc.arms}
        self.arm = desc.arms[0].arm_index
        self.failed = 0

    def pose(self, objects, rng: np.random.Generator) -> np.ndarray | None:
        """Native joints with the open hand over a random cube, or None where IK fails."""
        from tether_sim.demonstrator import grasp_yaw, quat_yaw, rot_z
        from tether_sim.ik import IkError

        cubes = [o for o in objects if o.name.endswith("cube")]
        if not cubes:
            return None
        o = cubes[int(rng.integers(len(cubes)))]
        t, r = o.pose.translation, o.pose.rotation
        up = rng.uniform(*NEAR_HEIGHT)
        ang, rad = rng.uniform(0, 2 * np.pi), near_radius(up) * np.sqrt(rng.uniform())
        pos = np.array([t.x + rad * np.cos(ang), t.y + rad * np.sin(ang), t.z + up])
        yaw = grasp_yaw(quat_yaw(r.w, r.x, r.y, r.z)) + rng.uniform(-self.yaw_spread,
                                                                     self.yaw_spread)
        self.arm = min(self.rest, key=lambda a: float(np.linalg.norm(
            self.rest[a][0][:2] - pos[:2])))
        try:
            return self.kin.ik(self.arm, pos, rot_z(yaw) @ self.rest[self.arm][1], self.home,
                               iters=1000)
        except IkError:
            self.failed += 1
            return None


def render_scene_views(cfg: SceneViewsConfig, progress: bool = True) -> SceneViews:
    """Reset seeds cfg.seed .. cfg.seed + scenes - 1 exactly as the gateway does (arm at home,
    the task's seeded reset), render every described camera like its render thread, and
    encode the views like the gateway node. With `cfg.hand_near`, that fraction of the scenes
    has the arm posed over a cube (`HandNear`) before the render."""
    import mujoco
    from tqdm import tqdm

    from tether_expert.codec.codec import pose_to_matrix
    from tether_gateway import encode_jpeg
    from tether_sim.embodiment import describe_scene
    from tether_sim.gateway import build_scene, disable_fancy_flags, hidden_sites_option
    from tether_training.dataset import cube_index, cube_pixels, cube_targets, object_target

    scene = build_scene(cfg.embodiment)
    task_name = cfg.task or scene.default_task
    if task_name not in scene.tasks:
        raise SceneViewsError(f"task {task_name!r}: {cfg.embodiment} has "
                              f"{', '.join(sorted(scene.tasks))}")
    task = scene.tasks[task_name]
    desc = describe_scene(scene, width=cfg.image_size, height=cfg.image_size,
                          camera_rate_hz=30.0, control_rate_hz=500.0)
    if not desc.cameras:
        raise SceneViewsError(f"{cfg.embodiment}: the scene describes no camera")
    first = desc.cameras[0]
    # Where each cube shows in the first camera, for the pointing losses: known for a camera
    # fixed in the base (UR5e "front", ALOHA "top"); a link-mounted one would need FK.
    t_base_cam = (pose_to_matrix(first.mount.fixed_in_base, context=first.name)
                  if first.mount.WhichOneof("mount") == "fixed_in_base" else None)
    m, d = scene.model, mujoco.MjData(scene.model)
    renderer = mujoco.Renderer(m, cfg.image_size, cfg.image_size)
    disable_fancy_flags(renderer.scene)
    opt = hidden_sites_option()
    names = [c.name for c in scene.cameras]
    near = HandNear(desc, scene.home, cfg.hand_near_yaw) if cfg.hand_near > 0 else None
    posed = 0
    seeds, jpeg, cubes, masks, rows, uvs, uv_masks = [], [], [], [], [], [], []
    t0 = time.perf_counter()
    try:
        for i in tqdm(range(cfg.scenes), desc=f"scene views {cfg.embodiment}", unit="scene",
                      disable=not progress, dynamic_ncols=True):
            seed = cfg.seed + i
            mujoco.mj_resetData(m, d)
            scene.set_joints(d, scene.home)
            task.reset(m, d, np.random.default_rng(seed))
            mujoco.mj_forward(m, d)
            pick = np.random.default_rng([seed, 7])    # apart from the task's reset stream
            if near is not None and pick.uniform() < cfg.hand_near:
                q = near.pose(task.objects(m, d), pick)
                if q is not None:      # teleported, not stepped: the cubes stay where they are
                    scene.set_joints(d, q)
                    mujoco.mj_forward(m, d)
                    posed += 1
            views = []
            for name in names:
                renderer.update_scene(d, camera=name, scene_option=opt)
                views.append(encode_jpeg(renderer.render(), cfg.jpeg_quality))
            objects = task.objects(m, d)
            xy, mask = cube_targets(objects)
            uv, uv_ok = (cube_pixels(objects, t_base_cam, first.intrinsics)
                         if t_base_cam is not None else
                         (np.zeros((3, 2), np.float32), np.zeros(3, bool)))
            uvs.append(uv)
            uv_masks.append(uv_ok)
            scene_index = len(seeds)
            for ins, o in _colour_variants(task.instruction(), objects):
                rows.append((scene_index, ins, object_target(o), cube_index(o.name)))
            seeds.append(seed)
            jpeg.append(views)
            cubes.append(xy)
            masks.append(mask)
    finally:
        renderer.close()
    if not rows:
        raise SceneViewsError(f"{cfg.embodiment} {task_name}: its instruction names no cube, "
                              f"so there is nothing to localise")
    log.info("rendered %d scenes x %d cameras in %.1f s (%d with the hand over a cube%s)",
             len(seeds), len(names), time.perf_counter() - t0, posed,
             f", IK failed for {near.failed}" if near is not None and near.failed else "")
    return SceneViews(platform=desc.platform, cameras=tuple(names),
                      view_direction=desc.cameras[0].view_direction,
                      fps=int(round(desc.policy_rate_hz)), seeds=np.asarray(seeds, np.int64),
                      jpeg=jpeg, cubes=np.stack(cubes), cubes_mask=np.stack(masks), rows=rows,
                      cube_uv=np.stack(uvs), cube_uv_mask=np.stack(uv_masks))


@dataclass
class AuxBatch:
    """What `Trainer.aux_loss` reads of a batch, for scene views (which have no actions)."""

    images: np.ndarray            # uint8 [B, N_cam, S, S, 3]
    prompts: list
    target: object                # torch [B, 4] raw
    target_valid: object          # torch bool [B]
    cubes: object                 # torch [B, 6] raw
    cubes_mask: object            # torch bool [B, 6]
    cube_uv: object               # torch [B, 3, 2] first-camera image coords
    cube_uv_mask: object          # torch bool [B, 3]
    named_cube: object            # torch long [B]
    platform: str


class SceneViewSource:
    """Scene-view files split into training and validation rows (whole scenes, the last
    `val_fraction` of each file), drawn as seeded random batches, one file per step in turn."""

    def __init__(self, paths, image_size: int, seed: int, val_fraction: float) -> None:
        self.views = [SceneViews.load(p) for p in paths]
        self.paths = [str(p) for p in paths]
        self.image_size = image_size
        self.rng = np.random.default_rng([seed, 11])
        self.train_rows, self.val_rows = zip(*(v.split(val_fraction) for v in self.views))
        for p, rows in zip(self.paths, self.train_rows):
            if not rows:
                raise SceneViewsError(f"{p}: no training scenes left after the validation split")
        self._queues: list[list[int]] = [[] for _ in self.views]
        self._turn = 0

    def make(self, f: int, rows: list[int], prompt_fn, image_fn=None) -> AuxBatch:
        import torch

        from tether_training.dataset import PromptFields

        v = self.views[f]
        picked = [v.rows[r] for r in rows]
        images = np.stack([v.images(s, self.image_size) for s, _, _, _ in picked])
        if image_fn is not None:
            images = image_fn(images)
        prompts = [prompt_fn(PromptFields(v.platform, ins, 0, v.fps, v.view_direction))
                   for _, ins, _, _ in picked]
        scenes = [s for s, _, _, _ in picked]
        n = len(picked)
        return AuxBatch(
            images=images, prompts=prompts,
            target=torch.as_tensor(np.stack([t for _, _, t, _ in picked]), dtype=torch.float32),
            target_valid=torch.ones(n, dtype=torch.bool),
            cubes=torch.as_tensor(v.cubes[scenes], dtype=torch.float32),
            cubes_mask=torch.as_tensor(v.cubes_mask[scenes], dtype=torch.bool),
            cube_uv=torch.as_tensor(v.cube_uv[scenes], dtype=torch.float32),
            cube_uv_mask=torch.as_tensor(v.cube_uv_mask[scenes], dtype=torch.bool),
            named_cube=torch.as_tensor([c for _, _, _, c in picked], dtype=torch.long),
            platform=v.platform)

    def next(self, n: int, prompt_fn, image_fn) -> AuxBatch:
        f = self._turn % len(self.views)
        self._turn += 1
        q = self._queues[f]
        rows = []
        while len(rows) < n:
            if not q:
                q.extend(int(i) for i in self.rng.permutation(self.train_rows[f]))
            rows.append(q.pop())
        return self.make(f, rows, prompt_fn, image_fn)

    def has_held_out_wordings(self, f: int) -> bool:
        """Whether file f's instructions parse into held-out wordings (UR5e's pick task does,
        ALOHA's transfer task does not)."""
        from tether_training.paraphrase import held_out_wordings

        v = self.views[f]
        return any(held_out_wordings(v.rows[r][1]) for r in list(self.val_rows[f])[:16])

    def validation(self, n: int, max_rows: int, prompt_fn, files=None):
        """(file index, AuxBatch) over up to `max_rows` validation rows of each file (of
        `files` only, when given)."""
        for f, rows in enumerate(self.val_rows):
            if files is not None and f not in files:
                continue
            rows = list(rows)[:max_rows]
            for i in range(0, len(rows), n):
                yield f, self.make(f, rows[i:i + n], prompt_fn)


def write_validation_plot(log_rows: list[dict], path: Path) -> None:
    """Median localisation error on the held-out scene views against the training step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    for key, label in (("named_cm_median", "named object (instruction head)"),
                       ("named_cm_median_held_out", "named object, held-out wordings"),
                       ("cubes_cm_median", "every cube (visual head)")):
        pts = [(r["step"], r[key]) for r in log_rows if r.get(key) is not None]
        if pts:
            ax.plot(*zip(*pts), marker="o", ms=3, label=label)
    if log_rows and log_rows[0].get("mean_guess_cm") is not None:
        ax.axhline(log_rows[0]["mean_guess_cm"], color="grey", ls="--", lw=1,
                   label="always the mean position")
    ax.set_xlabel("step")
    ax.set_ylabel("median error on held-out scenes (cm)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
