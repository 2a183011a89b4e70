"""Offline fit of a checkpoint on recorded episodes: every N-th observation goes through the
serving path (VLM encoder, then the expert's flow sampling) and the chunk is compared with
what the demonstrator commanded there, in joint units and in gripper centimetres (forward
kinematics), next to the "hold still" baseline, per task and phase (start / reach / rest),
and on a dual-arm robot per arm too.
Seconds per episode, where a closed-loop `tether eval` episode takes about 35 s.
`tether eval-offline --checkpoint checkpoints/tiny --episodes 'runs/demos/*.mcap' --max-episodes 2`.
Prints a table; the last line is one JSON object."""

from __future__ import annotations


def add_arguments(p) -> None:
    p.add_argument("--checkpoint", required=True, metavar="DIR", help="policy checkpoint")
    p.add_argument("--episodes", required=True, action="append", metavar="GLOB",
                   help="MCAP recordings (glob, quote it; repeatable)")
    p.add_argument("--every", type=int, default=30, metavar="STEPS",
                   help="policy steps between evaluated observations (default 30, 1 s at 30 Hz)")
    p.add_argument("--max-episodes", type=int, default=0, metavar="N",
                   help="first N episodes of each recording file (default 0: all)")
    p.add_argument("--draws", type=int, default=3, help="noise seeds per observation")
    p.add_argument("--flow-steps", type=int, default=0, metavar="N",
                   help="Euler steps of the flow sampler (default 0: the checkpoint's)")
    p.add_argument("--executed-steps", type=int, default=10, metavar="N",
                   help="the chunk head that runs before the next chunk (default 10, the "
                        "eval's execution horizon): its gripper error is a column of its own")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    import json
    import logging
    from pathlib import Path

    from tether_training.dataset import DatasetError
    from tether_training.offline import OfflineConfig, format_table, offline_fit, summarise

    bar = None
    try:
        cfg = OfflineConfig(checkpoint=Path(args.checkpoint), episodes=tuple(args.episodes),
                            every=args.every, max_episodes=args.max_episodes, draws=args.draws,
                            num_steps=args.flow_steps, executed_steps=args.executed_steps)
        if not args.no_progress:
            from tqdm import tqdm

            bar = tqdm(desc="observations", unit="obs")

        def progress(done: int, total: int) -> None:
            if bar is not None:
                bar.total = total
                bar.update(done - bar.n)

        results = offline_fit(cfg, progress)
    except (ValueError, DatasetError, FileNotFoundError) as e:
        logging.getLogger("tether.training.offline").error("%s", e)
        return 2
    finally:
        if bar is not None:
            bar.close()
    rows = summarise(results)
    print(format_table(rows))
    print(json.dumps({"checkpoint": args.checkpoint, "results": rows}))
    return 0
