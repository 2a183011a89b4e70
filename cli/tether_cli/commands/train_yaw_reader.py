"""Give a checkpoint's VLM a yaw reader: a small convolutional net that reads the named object's
yaw from the pixels around where the target head locates it, in place of the head's own yaw
(which the 32-px visual tokens cannot carry for an 8-px cube). Trained on rendered scene views:
`tether scene-views --embodiment aloha --scenes 6000 --hand-near 0.5 --hand-near-yaw 0.785
--out runs/views/aloha-near-6k.npz`, then `tether train-yaw-reader --init checkpoints/aloha
--scene-views runs/views/aloha-near-6k.npz --out runs/pol-reader`. Writes a copy of the
checkpoint with the reader added (everything else unchanged), yaw_reader.json and
yaw_reader.png (held-out yaw error over the steps); see docs/training.md."""

from __future__ import annotations


def add_arguments(p) -> None:
    p.add_argument("--init", required=True, metavar="CHECKPOINT",
                   help="checkpoint directory whose VLM serves a target (--target-token and "
                        "--target-input training)")
    p.add_argument("--scene-views", required=True, action="append", metavar="FILE",
                   help="rendered scene views (`tether scene-views`; with --hand-near and "
                        "--hand-near-yaw 0.785 the hand covers the cube at any angle in some "
                        "of them); repeatable, one platform")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="checkpoint directory to write (not the init one)")
    p.add_argument("--steps", type=int, default=1500, help="optimiser steps (default 1500)")
    p.add_argument("--batch", type=int, default=128, help="crops per step (default 128)")
    p.add_argument("--lr", type=float, default=1e-3,
                   help="peak AdamW learning rate, one-cycle schedule (default 1e-3)")
    p.add_argument("--crop", type=int, default=24,
                   help="side of the square read around the object, px (default 24)")
    p.add_argument("--jitter-px", type=float, default=2.5, metavar="PX",
                   help="standard deviation of the crop centre's random offset in training, "
                        "for the target head's position error (default 2.5)")
    p.add_argument("--val-fraction", type=float, default=0.1, metavar="F",
                   help="the last scenes' share, scored and not trained on (default 0.1)")
    p.add_argument("--eval-every", type=int, default=250, metavar="N",
                   help="steps between held-out scores (default 250)")
    p.add_argument("--refine-position", action="store_true",
                   help="also read where the object is in the crop, and serve that (x, y) in "
                        "place of the target head's (use a --jitter-px as large as the head's "
                        "error in px)")
    p.add_argument("--seed", type=int, default=0, help="seed of the init and the draws")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    import json
    import logging
    import sys

    from tether_training.yaw_reader import (
        YawReaderTrainConfig, YawReaderTrainError, train_yaw_reader,
    )

    try:
        cfg = YawReaderTrainConfig(
            init=args.init, scene_views=tuple(args.scene_views), out=args.out,
            steps=args.steps, batch=args.batch, lr=args.lr, crop=args.crop,
            jitter_px=args.jitter_px, val_fraction=args.val_fraction,
            eval_every=args.eval_every, seed=args.seed,
            refine_position=args.refine_position, progress=not args.no_progress)
        tr = train_yaw_reader(cfg)
    except YawReaderTrainError as e:
        logging.getLogger("tether.training").error("%s", e)
        return 2
    first, last = tr.log[0], tr.log[-1]
    print(f"checkpoint {args.out}: held-out yaw {first['val_centred_deg']} -> "
          f"{last['val_centred_deg']} deg median, {last['val_jittered_deg']} deg with the crop "
          f"jittered (90th percentile {last['val_jittered_p90_deg']}; {len(tr.val_rows)} rows; "
          f"a guess: 22.5 deg)")
    if "val_read_cm" in last:
        print(f"  held-out position {last['val_read_cm']} cm median (90th percentile "
              f"{last['val_read_p90_cm']}) where the jittered crops were placed "
              f"{last['val_placed_cm']} cm ({last['val_placed_p90_cm']})")
    s = tr.summary()
    s.pop("losses")
    s["scores"] = [first, last]
    print(json.dumps({"out": args.out, **s}))
    return 0
