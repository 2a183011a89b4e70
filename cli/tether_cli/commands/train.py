"""Train the tiny policy (VLM encoder + action expert) on recorded MCAP episodes:
`tether train --episodes 'runs/demos/*.mcap' --out runs/policy --steps 2000 --seed 0`.
Writes a checkpoint (config.json, vlm/expert.safetensors, stats.json), loss.png and train.json."""

from __future__ import annotations


def add_arguments(p) -> None:
    p.add_argument("--episodes", required=True, action="append", metavar="GLOB",
                   help="MCAP recordings (glob, quote it; repeatable)")
    p.add_argument("--out", required=True, metavar="DIR", help="checkpoint directory to write")
    p.add_argument("--steps", type=int, default=1000, help="optimiser steps (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="seed of init, data order, noise, augmentation")
    p.add_argument("--init", default="tiny", metavar="CHECKPOINT",
                   help="policy preset (tiny) or checkpoint directory to start from")
    p.add_argument("--batch", type=int, default=8, help="samples per step (default 8)")
    p.add_argument("--lr", type=float, default=3e-4, help="peak AdamW learning rate")
    p.add_argument("--warmup-steps", type=int, default=50)
    p.add_argument("--k-repeat", type=int, default=8, help="noise/time draws per VLM forward")
    p.add_argument("--stride", type=int, default=3, help="observation every N policy steps")
    p.add_argument("--checkpoint-every", type=int, default=0, metavar="N",
                   help="also save DIR/step-N every N steps (0: only at the end)")
    p.add_argument("--max-minutes", type=float, default=0.0, metavar="M",
                   help="stop and save after M minutes of training even if steps remain "
                        "(0: no limit)")
    p.add_argument("--anneal-by-clock", action="store_true",
                   help="with --max-minutes: decay the learning rate by the clock as well as "
                        "by the steps, so a run the clock stops still ends at its lowest "
                        "rate (the run is then no longer bit-reproducible)")
    p.add_argument("--aux-weight", type=float, default=0.5, metavar="W",
                   help="weight of the auxiliary localisation losses (where the named "
                        "object and every cube are, from the recordings' privileged object "
                        "poses; 0: off)")
    p.add_argument("--aux-point", action="store_true",
                   help="also train the token-pointing localisation heads (which first-camera "
                        "token shows each cube and the named one; see docs/training.md)")
    p.add_argument("--image-size", type=int, default=0, metavar="PX",
                   help="VLM image size when starting from a preset (multiple of 32; "
                        "0: the preset's, 160 for tiny)")
    p.add_argument("--relative-joints", action="store_true",
                   help="model the joint targets as action - observed state (a preset only; "
                        "see docs/training.md)")
    p.add_argument("--no-state-input", action="store_true",
                   help="the expert gets no proprioception, only images and instruction (a "
                        "preset only; see docs/training.md)")
    p.add_argument("--text-first", action="store_true",
                   help="the VLM reads the prompt before the images, so visual tokens can "
                        "read the instruction (a preset only; see docs/training.md)")
    p.add_argument("--target-token", action="store_true",
                   help="the VLM appends one language token saying where it locates the named "
                        "object (needs --text-first, or --init from a text-first checkpoint, "
                        "which gets a fresh one; see docs/training.md)")
    p.add_argument("--target-input", action="store_true",
                   help="the expert also reads the target token's location, as an offset from "
                        "each arm's reference camera in that camera's axes (needs "
                        "--target-token; trained from the recorded location with noise; see "
                        "docs/training.md)")
    p.add_argument("--anchor-target", action="store_true",
                   help="while a gripper is open, model that arm's ee translation relative to "
                        "the target input, so a reach ends at the same modelled value in every "
                        "scene (needs --target-input and --action-mode ee; works with --init "
                        "from a checkpoint without it; see docs/training.md)")
    p.add_argument("--anchor-carry", action="store_true",
                   help="while a gripper is closed, model that arm's ee translation as its "
                        "horizontal position in the base frame, so a carry to a fixed place "
                        "ends at the same modelled value in every scene (needs --action-mode "
                        "ee; works with --init; see docs/training.md)")
    p.add_argument("--anchor-height", action="store_true",
                   help="with --anchor-target / --anchor-carry, model an anchored arm's height "
                        "as the hand's z in the base frame, not its change, so a descent to "
                        "the table ends at the same modelled value in every scene (works with "
                        "--init; see docs/training.md)")
    p.add_argument("--anchor-receiver", choices=("left", "right"), default="",
                   help="with --anchor-target on a dual-arm robot: the arm of this side "
                        "receives a hand-off and is never anchored at the target, only in the "
                        "carry frame (--anchor-carry): ALOHA's transfer_cube is 'left' (works "
                        "with --init; see docs/training.md)")
    p.add_argument("--anchor-yaw", action="store_true",
                   help="with --anchor-target: also model a reaching arm's turn from the one "
                        "that squares its hand to the target's yaw, so a reach ends with no "
                        "turn left in every scene and the served yaw enters the chunk exactly; "
                        "with --anchor-carry a carrying arm's from the turn back to yaw 0 "
                        "(works with --init; see docs/training.md)")
    p.add_argument("--drop-yaw-reader", action="store_true",
                   help="start from the --init checkpoint without its yaw reader, which reads "
                        "one platform's camera (checkpoints/aloha's reads ALOHA's 'top'): "
                        "needed to train that checkpoint on another robot's recordings")
    p.add_argument("--target-noise", type=float, default=0.015, metavar="M",
                   help="std (metres) of the noise on the recorded location the expert reads "
                        "in training with --target-input, about the token's own error "
                        "(default 0.015)")
    p.add_argument("--action-mode", choices=["joint", "ee"], default="joint",
                   help="action representation to train: joint targets only (default), or also "
                        "the end-effector as camera-frame deltas from the observed pose "
                        "(MODEL.md section 3), which the action expert then decodes with IK")
    p.add_argument("--state-noise", type=float, default=0.0, metavar="STD",
                   help="Gaussian noise on the state input in training, in normalised units "
                        "(targets stay the demonstrated ones: teaches steering back; 0: off)")
    p.add_argument("--word-noise", type=float, default=0.0, metavar="P",
                   help="probability of one made-up-word edit of a training instruction "
                        "(insert, replace or drop a non-colour word; never a held-out word), "
                        "so that unseen wordings do not move the binding (0: off)")
    p.add_argument("--paraphrase-keep", type=float, default=0.25, metavar="P",
                   help="probability of keeping a sample's recorded instruction; otherwise a "
                        "training paraphrase (default 0.25; 1: the recorded wording only, "
                        "e.g. for a frozen stage on a VLM that read only that)")
    p.add_argument("--successful-only", action="store_true",
                   help="skip recorded episodes whose success predicate ended false (e.g. "
                        "demonstrations whose deliberate miss pinched the cube)")
    p.add_argument("--drop-retry-rise", action="store_true",
                   help="drop the samples of a retry's reopening and rise after a missed grasp "
                        "(`tether demos --miss-fraction`): an open hand rising beside the cube "
                        "(see docs/training.md, \"Data\")")
    p.add_argument("--scene-views", action="append", default=[], metavar="FILE",
                   help="rendered scene views (`tether scene-views`): every step also trains "
                        "the localisation heads on --scene-batch of them (repeatable)")
    p.add_argument("--scene-batch", type=int, default=8, metavar="N",
                   help="scene views per step (default 8; 0: only the held-out validation)")
    p.add_argument("--scene-val-every", type=int, default=250, metavar="N",
                   help="localisation error on held-out scene views every N steps "
                        "(default 250; also written to localisation.png)")
    p.add_argument("--val-episodes", action="append", default=[], metavar="PATTERN",
                   help="held-out recordings (repeatable; not training ones): their "
                        "flow-matching loss, and the same on training samples, every "
                        "--val-every steps, in the log, train.json and loss.png")
    p.add_argument("--val-every", type=int, default=250, metavar="N",
                   help="steps between validations (default 250; also the first and last)")
    p.add_argument("--val-samples", type=int, default=256, metavar="N",
                   help="held-out samples scored, spread over the recordings (default 256)")
    p.add_argument("--freeze-vlm", action="store_true",
                   help="train only the action expert, on the --init checkpoint's VLM: each "
                        "sample's VLM features are computed once and reused, so later passes "
                        "over the data cost the expert's step only (no localisation heads or "
                        "scene views; see docs/training.md)")
    p.add_argument("--feature-cache", default="", metavar="FILE",
                   help="with --freeze-vlm: read the samples' features from FILE where it "
                        "was written for the same VLM and settings (per recorded sample, so "
                        "another stride or more recordings reuse what they share), and write "
                        "them there at the end, so the next frozen stage skips the slow "
                        "first pass")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar: a progress line in the log every minute instead")


def run(args) -> int:
    import json
    import logging
    import sys

    from tether_training.dataset import DatasetError
    from tether_training.train import TrainConfig, TrainError, train

    try:
        cfg = TrainConfig(episodes=tuple(args.episodes), out=args.out, steps=args.steps,
                          seed=args.seed, init=args.init, batch=args.batch, lr=args.lr,
                          warmup_steps=args.warmup_steps, k_repeat=args.k_repeat,
                          stride=args.stride, checkpoint_every=args.checkpoint_every,
                          max_minutes=args.max_minutes, anneal_by_clock=args.anneal_by_clock,
                          aux_weight=args.aux_weight,
                          aux_point=args.aux_point,
                          image_size=args.image_size, relative_joints=args.relative_joints,
                          state_input=not args.no_state_input, state_noise=args.state_noise,
                          text_first=args.text_first, target_token=args.target_token,
                          target_input=args.target_input,
                          anchor_target=args.anchor_target,
                          anchor_carry=args.anchor_carry, anchor_height=args.anchor_height,
                          anchor_receiver=args.anchor_receiver, anchor_yaw=args.anchor_yaw,
                          drop_yaw_reader=args.drop_yaw_reader,
                          target_noise=args.target_noise,
                          action_mode=args.action_mode,
                          word_noise=args.word_noise, successful_only=args.successful_only,
                          paraphrase_keep=args.paraphrase_keep,
                          drop_retry_rise=args.drop_retry_rise,
                          scene_views=tuple(args.scene_views), scene_batch=args.scene_batch,
                          scene_val_every=args.scene_val_every, freeze_vlm=args.freeze_vlm,
                          feature_cache=args.feature_cache,
                          val_episodes=tuple(args.val_episodes), val_every=args.val_every,
                          val_samples=args.val_samples,
                          progress=not args.no_progress)
        tr = train(cfg)
    except (TrainError, DatasetError) as e:
        logging.getLogger("tether.training").error("%s", e)
        return 2
    s = tr.summary()
    s.pop("losses")
    s.pop("aux_losses")
    s.pop("config")
    val = s.pop("scene_validation")
    print(f"checkpoint {args.out}: {s['steps_done']} steps, loss {s['loss_first']:.4f} -> "
          f"{s['loss_last']:.4f}, {s['step_s_median']:.2f} s/step (median)"
          + (f", auxiliary loss {s['aux_loss_last']:.4f}" if s["aux_loss_last"] is not None
             else ""))
    if val:
        print(f"held-out scene views: named object {val[0]['named_cm_median']} -> "
              f"{val[-1]['named_cm_median']} cm, every cube {val[0]['cubes_cm_median']} -> "
              f"{val[-1]['cubes_cm_median']} cm (median; always the mean: "
              f"{val[-1]['mean_guess_cm']} cm)"
              + (f"; in held-out wordings {val[-1]['named_cm_median_held_out']} cm"
                 if "named_cm_median_held_out" in val[-1] else ""))
        s["scene_validation_last"] = val[-1]
    ev = s.pop("episode_validation")
    if ev:
        best = min(ev, key=lambda r: r["val_loss"])
        print(f"held-out recordings: flow-matching loss {ev[0]['val_loss']:.4f} -> "
              f"{ev[-1]['val_loss']:.4f} (lowest {best['val_loss']:.4f} at step "
              f"{best['step']}); training samples {ev[0]['train_loss']:.4f} -> "
              f"{ev[-1]['train_loss']:.4f}")
        s["episode_validation_last"] = ev[-1]
    print(json.dumps({"out": args.out, **s}), file=sys.stdout)
    return 0
