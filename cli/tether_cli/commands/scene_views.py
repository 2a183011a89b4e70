"""Render the first views of many seeded sim scenes, with every cube's position, for the
auxiliary localisation losses (`tether train --scene-views FILE`):
`tether scene-views --embodiment ur5e --scenes 3000 --out runs/views/ur5e.npz`.
No demonstration is recorded: each scene is reset with its seed, the arm stays at home and
every described camera is rendered once (about 20-40 ms a scene here)."""

from __future__ import annotations


def add_arguments(p) -> None:
    # tether_training.scene_views.DEFAULT_SEED (not imported: `tether --help` stays instant)
    DEFAULT_SEED = 100_000
    p.add_argument("--embodiment", default="ur5e", choices=["ur5e", "aloha"],
                   help="sim scene (default ur5e)")
    p.add_argument("--task", default="", help="sim task (default: the scene's default task)")
    p.add_argument("--scenes", type=int, default=2000, help="scenes to render (default 2000)")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED,
                   help=f"seed of the first scene, then +1 (default {DEFAULT_SEED}: disjoint "
                        f"from demonstrations 0-279 and evaluation 1000+)")
    p.add_argument("--hand-near", type=float, default=0.0, metavar="F",
                   help="in this fraction of the scenes pose the open hand over a random cube "
                        "(0-12 cm above it, up to 1.5-5 cm off), where it covers the cube as "
                        "just before a grasp (on two arms, the arm nearest that cube; default 0: "
                        "arm at home)")
    p.add_argument("--hand-near-yaw", type=float, default=0.3, metavar="RAD",
                   help="the posed hand's yaw is the cube's grasp yaw within +- this (default "
                        "0.3; 0.785, a quarter turn's half, shows the cube at every angle to "
                        "the hand)")
    p.add_argument("--out", required=True, metavar="FILE", help=".npz file to write")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    import json
    import logging
    import time

    from tether_training.scene_views import SceneViewsConfig, SceneViewsError, render_scene_views

    log = logging.getLogger("tether.training.scene_views")
    t0 = time.perf_counter()
    try:
        cfg = SceneViewsConfig(embodiment=args.embodiment, task=args.task, scenes=args.scenes,
                               seed=args.seed, hand_near=args.hand_near,
                               hand_near_yaw=args.hand_near_yaw)
        views = render_scene_views(cfg, progress=not args.no_progress)
    except (SceneViewsError, ValueError) as e:
        log.error("%s", e)
        return 2
    path = views.save(args.out)
    size_mb = path.stat().st_size / 1e6
    print(f"{path}: {len(views)} scenes x {len(views.cameras)} cameras "
          f"({', '.join(views.cameras)}), {len(views.rows)} instructions, {size_mb:.1f} MB, "
          f"{time.perf_counter() - t0:.0f} s")
    print(json.dumps({"out": str(path), "platform": views.platform, "scenes": len(views),
                      "cameras": list(views.cameras), "rows": len(views.rows),
                      "seed": args.seed, "megabytes": round(size_mb, 2)}))
    return 0
