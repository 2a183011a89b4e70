"""Record scripted demonstrations to MCAP through the real stack (MuJoCo gateway, Rust smoother,
recorder, scripted demonstrator as loopback processes):
`tether demos --task pick_cube --episodes 20 --out runs/demos`."""

from __future__ import annotations


def add_arguments(p) -> None:
    p.add_argument("--task", required=True, action="append",
                   help="sim task (pick_cube, pick_red_cube, ..., transfer_cube); repeatable")
    p.add_argument("--episodes", type=int, required=True, help="episodes per task")
    p.add_argument("--out", required=True, metavar="DIR", help="directory for the MCAP files")
    p.add_argument("--pattern", default="pick", choices=["pick", "sinusoid"],
                   help="scripted source: the pick demonstrator, or the sinusoid (smoke data)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode (then +1)")
    p.add_argument("--episode-timeout", type=float, default=None, metavar="S",
                   help="give an episode up after S seconds (sinusoid: its length; default "
                        "20 s for UR5e and the sinusoid, 30 s for ALOHA, 10 s more with "
                        "--miss-fraction)")
    p.add_argument("--no-cameras", action="store_true", help="no frames (not trainable)")
    p.add_argument("--miss-fraction", type=float, default=0.0, metavar="F",
                   help="pick: aim the first grasp of this fraction of episodes off the cube "
                        "(UR5e 3.2-4.5 cm, ALOHA's right arm 4.5-5.5 cm), then reopen and retry "
                        "(teaches the recovery; default 0)")
    p.add_argument("--settle", type=float, default=0.0, metavar="S",
                   help="pick: hold still at the grasp point S seconds (0..3) before each close, "
                        "so the close follows arrival (default 0: plans as before)")
    p.add_argument("--correct-fraction", type=float, default=0.0, metavar="F",
                   help="pick: end the approach of this fraction of episodes beside the "
                        "grasp point (UR5e: 2-9 cm short of it and up to 4 cm to a side; ALOHA's "
                        "right arm: 1.5-4.5 cm in any direction, not with a deliberate miss or "
                        "a hand-off re-centring), then correct above it before descending "
                        "(teaches arriving before descending; default 0)")
    p.add_argument("--recentre-fraction", type=float, default=0.0, metavar="F",
                   help="pick (UR5e): end the descent of this fraction of episodes (not those "
                        "with a deliberate miss) 1.5-3 cm beside the grasp point and 0.5-2 cm "
                        "above it, then move over low before the close (teaches re-centring; "
                        "default 0)")
    p.add_argument("--handoff-recentre-fraction", type=float, default=0.0, metavar="F",
                   help="pick (ALOHA): in this fraction of episodes (not those with a "
                        "deliberate miss) the right arm lowers the cube 1.5-4 cm beside the "
                        "hand-off point, then moves it over, low, "
                        "before the release (teaches arriving before releasing; default 0)")
    p.add_argument("--handoff-stall-fraction", type=float, default=0.0, metavar="F",
                   help="pick (ALOHA): in this fraction of episodes (not those with a "
                        "deliberate miss, a corrected approach or a hand-off re-centring) the "
                        "right arm goes home alone after the release and both arms hold there "
                        "0.2-1.5 s before the left arm starts (teaches the left arm to go "
                        "from there; default 0)")


def run(args) -> int:
    import json
    import logging
    from pathlib import Path

    from tether_training.demos import DemoConfig, record_demos

    log = logging.getLogger("tether.training.demos")
    summary = []
    for task in args.task:
        try:
            cfg = DemoConfig(task=task, episodes=args.episodes, out=Path(args.out),
                             pattern=args.pattern, seed=args.seed,
                             episode_s=args.episode_timeout, cameras=not args.no_cameras,
                             miss_fraction=args.miss_fraction, settle_s=args.settle,
                             correct_fraction=args.correct_fraction,
                             recentre_fraction=args.recentre_fraction,
                             handoff_recentre_fraction=args.handoff_recentre_fraction,
                             handoff_stall_fraction=args.handoff_stall_fraction)
            path, eps = record_demos(cfg)
        except (ValueError, FileNotFoundError, RuntimeError) as e:
            log.error("%s: %s", task, e)
            return 1
        ok = sum(e.success for e in eps)
        print(f"{task}: {len(eps)} episodes, {ok} successful -> {path}")
        summary.append({"task": task, "file": str(path), "episodes": len(eps), "successes": ok})
    print(json.dumps({"demos": summary}))
    return 0
