"""Fine-tune only the VLM's target module (attention pool and named head) of a checkpoint on
its frozen trunk, so that the served target says the named object's yaw as well as where it
is: `tether train-target --init checkpoints/aloha --episodes 'runs/demos-s37-plain/*.mcap'
--feature-cache runs/features/vlm.safetensors --out runs/pol-yaw`. Writes a copy of the
checkpoint with the new target weights (expert, stats and trunk unchanged), target.json and
target.png (held-out position and yaw errors over the steps); see docs/training.md."""

from __future__ import annotations


def add_arguments(p) -> None:
    p.add_argument("--init", required=True, metavar="CHECKPOINT",
                   help="checkpoint directory whose VLM has a target token (--target-token)")
    p.add_argument("--episodes", required=True, action="append", metavar="GLOB",
                   help="MCAP recordings with object poses (glob, quote it; repeatable)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="checkpoint directory to write (not the init one)")
    p.add_argument("--feature-cache", default="", metavar="FILE",
                   help="frozen-VLM features written by `tether train --freeze-vlm "
                        "--feature-cache FILE` on the same checkpoint's VLM; samples it lacks "
                        "are encoded (slow: about 0.05 s each here) and written back")
    p.add_argument("--scene-views", action="append", default=[], metavar="FILE",
                   help="rendered scene views (`tether scene-views`, same platform): every "
                        "row is encoded once (about 0.05 s each here) and trained on too, "
                        "thousands of scenes where the recordings have a few hundred "
                        "(repeatable)")
    p.add_argument("--steps", type=int, default=1500, help="optimiser steps (default 1500)")
    p.add_argument("--batch", type=int, default=64, help="samples per step (default 64)")
    p.add_argument("--lr", type=float, default=1e-3, help="AdamW learning rate (default 1e-3)")
    p.add_argument("--yaw-weight", type=float, default=2.0, metavar="W",
                   help="weight of the yaw features' error against the position's 1 "
                        "(default 2)")
    p.add_argument("--held-out", type=int, default=16, metavar="N",
                   help="the last N episodes are scored, not trained on (default 16; 0: none)")
    p.add_argument("--eval-every", type=int, default=250, metavar="N",
                   help="steps between held-out scores (default 250)")
    p.add_argument("--seed", type=int, default=0, help="seed of the batch draws")
    p.add_argument("--stride", type=int, default=6,
                   help="observation every N policy steps, as the run that wrote the cache "
                        "(default 6)")
    p.add_argument("--successful-only", action="store_true",
                   help="skip recorded episodes whose success predicate ended false")
    p.add_argument("--word-noise", type=float, default=0.0, metavar="P",
                   help="the --word-noise of the run that wrote the cache (its fingerprint "
                        "covers the augmentation; default 0)")
    p.add_argument("--paraphrase-keep", type=float, default=0.25, metavar="P",
                   help="the --paraphrase-keep of the run that wrote the cache (default 0.25)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (the held-out scores are logged either way)")


def run(args) -> int:
    import json
    import logging
    import sys

    from tether_training.dataset import DatasetError
    from tether_training.target_head import TargetHeadConfig, TargetHeadError, train_target_head
    from tether_training.train import TrainError

    try:
        cfg = TargetHeadConfig(
            episodes=tuple(args.episodes), init=args.init, out=args.out,
            feature_cache=args.feature_cache, scene_views=tuple(args.scene_views),
            steps=args.steps, batch=args.batch, lr=args.lr,
            yaw_weight=args.yaw_weight, held_out=args.held_out, eval_every=args.eval_every,
            seed=args.seed, stride=args.stride, successful_only=args.successful_only,
            word_noise=args.word_noise, paraphrase_keep=args.paraphrase_keep,
            progress=not args.no_progress)
        th = train_target_head(cfg)
    except (TargetHeadError, TrainError, DatasetError) as e:
        logging.getLogger("tether.training").error("%s", e)
        return 2
    first, last = th.log[0], th.log[-1]
    if "held_out_yaw_deg" in last:
        print(f"checkpoint {args.out}: held-out named object {first['held_out_position_cm']} -> "
              f"{last['held_out_position_cm']} cm, yaw {first['held_out_yaw_deg']} -> "
              f"{last['held_out_yaw_deg']} deg (medians over {len(th.test_rows)} samples of "
              f"{th.episodes[1]} episodes; a guess: 22.5 deg)")
    else:
        print(f"checkpoint {args.out}: training samples' yaw {first['train_yaw_deg']} -> "
              f"{last['train_yaw_deg']} deg (median; nothing held out)")
    s = th.summary()
    s.pop("losses")
    s.pop("config")
    s["scores"] = [first, last]
    print(json.dumps({"out": args.out, **s}), file=sys.stdout)
    return 0
