"""Binding benchmark: does the tiny VLM learn WHICH cube the instruction names, on scenes it
has never seen, with the images first (Qwen-VL's chat order) or the text first?

    ./tether bench binding [--views runs/views/ur5e-12k.npz] [--scenes 12000] [--steps 600]
                           [--batch 16] [--eval-every 100] [--layouts images_first,text_first]
                           [--seed 0] [--threads 2] [--quick] [--out runs/bench-binding]

Each layout trains a fresh tiny VLM (the same seed, so the same initial weights) and the
localisation heads (`tether_training.heads`, pointing on) on scene views only: no actions, no
expert, the training run's paraphrases and colour jitter. Every --eval-every steps it scores
the held-out scenes (the last 10 % of the file) on:
- `named_point_acc`: the named cube's pointing scores peak at the token that shows the named
  cube (the binding; 1/3 if the model only finds cubes and picks one at random);
- `named_point_on_a_cube`: they peak at some cube's token (localisation without binding);
- `named_cm`: the named head's median (x, y) error, next to always answering the mean;
- `cubes_cm`: the every-cube head's median error (the vision tower alone).

With the images first, the named cube is pointed at with a query from the mean language token
(the text follows the images); with the text first, the visual tokens can read the
instruction, and a learned query over them points (`heads.named_scores`). The scene-view file
is rendered first (`tether scene-views`, about 3 min for 12,000 scenes) when it is missing.
Prints a table, writes results.json and binding.png under --out and, as the last line, one
JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
LAYOUTS = ("images_first", "text_first")
DEFAULT_VIEWS = ROOT / "runs" / "views" / "ur5e-12k.npz"

log = logging.getLogger("tether.bench.binding")


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="tether bench binding", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--views", type=Path, default=DEFAULT_VIEWS,
                   help="scene-views file (rendered with --scenes when missing; default "
                        "runs/views/ur5e-12k.npz)")
    p.add_argument("--scenes", type=int, default=12000,
                   help="scenes to render when --views is missing (default 12000)")
    p.add_argument("--steps", type=int, default=600, help="training steps per layout (600)")
    p.add_argument("--batch", type=int, default=16, help="scene-view rows per step (16)")
    p.add_argument("--lr", type=float, default=7e-4, help="peak learning rate (7e-4)")
    p.add_argument("--warmup-steps", type=int, default=100, help="linear warm-up (100)")
    p.add_argument("--eval-every", type=int, default=100, help="held-out scoring period (100)")
    p.add_argument("--val-rows", type=int, default=240, help="held-out rows scored (240)")
    p.add_argument("--image-size", type=int, default=224, help="VLM image size (224)")
    p.add_argument("--layouts", default=",".join(LAYOUTS),
                   help=f"comma-separated, from {', '.join(LAYOUTS)} (default: both)")
    p.add_argument("--seed", type=int, default=0, help="weights, data order and augmentation")
    p.add_argument("--threads", type=int, default=2, help="torch threads (2)")
    p.add_argument("--quick", action="store_true",
                   help="a smoke run: 6 steps, scoring every 3, 32 held-out rows")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "bench-binding",
                   help="results.json and binding.png go here")
    a = p.parse_args(argv)
    if a.quick:
        a.steps, a.eval_every, a.val_rows = 6, 3, 32
    a.layouts = tuple(x.strip() for x in a.layouts.split(",") if x.strip())
    bad = [x for x in a.layouts if x not in LAYOUTS]
    if bad or not a.layouts:
        p.error(f"--layouts {bad or a.layouts}: choose from {', '.join(LAYOUTS)}")
    if min(a.steps, a.batch, a.eval_every, a.val_rows, a.threads) < 1 or a.lr <= 0:
        p.error("--steps, --batch, --eval-every, --val-rows, --threads must be >= 1, --lr > 0")
    if a.image_size <= 0 or a.image_size % 32:
        p.error(f"--image-size {a.image_size}: a positive multiple of 32")
    return a


def ensure_views(path: Path, scenes: int, seed: int = 100000) -> Path:
    """The scene-views file, rendered by the CLI in its own process when missing (an EGL
    renderer in this process before torch's lazy triton import has crashed that import)."""
    if path.exists():
        return path
    log.info("rendering %d scene views to %s (about %.0f s)", scenes, path, scenes * 0.015)
    r = subprocess.run([sys.executable, "-m", "tether_cli", "scene-views", "--scenes",
                        str(scenes), "--seed", str(seed), "--out", str(path), "--no-progress"])
    if r.returncode != 0:
        raise SystemExit(f"tether bench binding: rendering {path} failed (rc {r.returncode})")
    return path


def run_layout(layout: str, views: Path, args, progress: bool) -> list[dict]:
    """Train one layout from scratch; the held-out summary every --eval-every steps. Every
    layout gets its own source with the same seed, so the same rows in the same order."""
    import torch

    from tether_training.forward import vlm_features
    from tether_training.heads import Localisation, LocalisationErrors, aux_heads, \
        localisation_norms
    from tether_training.scene_views import SceneViewSource
    from tether_training.schedule import lr_factor
    from tether_training.train import Augmenter, TrainConfig, seed_everything
    from tether_vlm.config import vlm_preset
    from tether_vlm.model import build_encoder

    seed_everything(args.seed)
    cfg = dataclasses.replace(vlm_preset("tiny"), image_size=args.image_size,
                              text_first=layout == "text_first")
    enc = build_encoder(cfg, seed=args.seed).train()
    source = SceneViewSource([views], args.image_size, args.seed, 0.1)
    v = source.views[0]
    rows = list(source.train_rows[0])
    scenes = [v.rows[r][0] for r in rows]
    norms = localisation_norms(np.stack([v.rows[r][2] for r in rows]), v.cubes[scenes],
                               v.cubes_mask[scenes])
    heads = aux_heads(cfg.hidden, cfg.tokens_per_view, [v.platform], args.seed + 5, point=True,
                      text_first=cfg.text_first)
    loc = Localisation(heads, {v.platform: norms}, cfg.tokens_per_view, point=True)
    params = [p for m in (enc, heads) for p in m.parameters()]
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=0.01)
    sched_cfg = TrainConfig(episodes=("scene-views",), out=str(args.out), steps=args.steps,
                            lr=args.lr, warmup_steps=args.warmup_steps)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, sched_cfg))
    aug = Augmenter(sched_cfg, args.seed)

    def score(step: int) -> dict:
        errs = LocalisationErrors()
        enc.eval()
        with torch.no_grad():
            for _, vb in source.validation(16, args.val_rows, lambda p: aug.prompt(p, False)):
                loc.errors(vb, vlm_features(enc, vb.images, vb.prompts), errs)
        enc.train()
        got = errs.summary(step)
        if got is None:
            raise SystemExit(f"tether bench binding: {views} has no held-out rows to score")
        return {"layout": layout, **got}

    curve = [score(0)]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=args.steps, desc=layout, unit="step", file=sys.stderr)
    t0 = time.perf_counter()
    for step in range(1, args.steps + 1):
        sb = source.next(args.batch, aug.prompt, aug.images)
        loss, parts = loc.loss(sb, vlm_features(enc, sb.images, sb.prompts))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sched.step()
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{float(loss):.3f}", point=f"{parts.get('named_point', 0):.3f}")
        if step % args.eval_every == 0 or step == args.steps:
            curve.append({**score(step), "train_s": round(time.perf_counter() - t0, 1)})
            log.info("%s step %d: %s", layout, step, curve[-1])
    if bar is not None:
        bar.close()
    return curve


def table(curves: dict[str, list[dict]]) -> str:
    head = ("| layout | step | named_point_acc | on a cube | named cm | mean guess cm | "
            "every cube cm |\n| --- | --- | --- | --- | --- | --- | --- |")
    lines = [head]
    for layout, curve in curves.items():
        for r in curve:
            lines.append(f"| {layout} | {r['step']} | {r.get('named_point_acc', '-')} | "
                         f"{r.get('named_point_on_a_cube', '-')} | {r['named_cm_median']} | "
                         f"{r['mean_guess_cm']} | {r['cubes_cm_median']} |")
    return "\n".join(lines)


def summary(curves: dict[str, list[dict]], args) -> dict:
    final = {k: c[-1] for k, c in curves.items()}
    out = {"bench": "binding", "views": str(args.views), "steps": args.steps,
           "batch": args.batch, "seed": args.seed, "chance_named_point_acc": round(1 / 3, 3),
           "results": [{"layout": k, "final": f, "curve": curves[k]} for k, f in final.items()]}
    if set(final) == set(LAYOUTS):
        a, b = (final[k].get("named_point_acc") for k in LAYOUTS)
        if a and b is not None:
            out["named_point_acc_ratio_text_first_over_images_first"] = round(b / a, 3)
    return out


def plot(curves: dict[str, list[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 3.8), dpi=100)
    for layout, curve in curves.items():
        steps = [r["step"] for r in curve]
        ax.plot(steps, [r.get("named_point_acc", np.nan) for r in curve], marker="o", ms=3,
                label=layout)
        bx.plot(steps, [r["named_cm_median"] for r in curve], marker="o", ms=3, label=layout)
    ax.axhline(1 / 3, color="grey", ls="--", lw=1, label="chance among the cubes")
    ax.set_ylim(0, 1.02)
    ax.set_ylabel("points at the named cube (held out)")
    first = next(iter(curves.values()))
    bx.axhline(first[0]["mean_guess_cm"], color="grey", ls="--", lw=1, label="always the mean")
    bx.set_ylim(bottom=0)
    bx.set_ylabel("named head, median error (cm)")
    for x in (ax, bx):
        x.set_xlabel("step")
        x.grid(alpha=0.3)
        x.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname).1s %(name)s: "
                        "%(message)s", datefmt="%H:%M:%S")
    import torch

    from tether_training.scene_views import SceneViews, SceneViewsError

    torch.set_num_threads(args.threads)
    views = ensure_views(args.views, args.scenes)
    try:
        SceneViews.load(views)   # a bad file is refused before any training
    except SceneViewsError as e:
        print(f"tether bench binding: {e}", file=sys.stderr)
        return 2
    curves = {layout: run_layout(layout, views, args, not args.no_progress)
              for layout in args.layouts}
    args.out.mkdir(parents=True, exist_ok=True)
    result = summary(curves, args)
    (args.out / "results.json").write_text(json.dumps(result, indent=1))
    plot(curves, args.out / "binding.png")
    print(table(curves))
    print(f"plot: {args.out / 'binding.png'}")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
