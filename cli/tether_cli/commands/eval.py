"""Closed-loop evaluation of a checkpoint through the distributed stack (gateway, smoother
`--source policy`, VLM encoder, action expert; optional link emulator): success rate with a 95 %
Wilson interval per task and wording (recorded instruction, seen and held-out paraphrases) and
time to success. Prints a table; the last line is one JSON object.
`tether eval --checkpoint runs/policy --task pick_cube --episodes 10`."""

from __future__ import annotations


def add_arguments(p) -> None:
    p.add_argument("--checkpoint", required=True, metavar="DIR", help="policy checkpoint")
    p.add_argument("--task", required=True, action="append", help="sim task; repeatable")
    p.add_argument("--episodes", type=int, default=5, help="episodes per task and wording kind")
    p.add_argument("--seed", type=int, default=1000, help="seed of the first episode (then +1)")
    p.add_argument("--timeout", type=float, default=30.0, metavar="S", help="episode timeout")
    p.add_argument("--wordings", default="original,seen,held_out",
                   help="comma list of original, seen, held_out")
    p.add_argument("--link", default="", metavar="PROFILE",
                   help="put the link emulator (none, wifi-good, wifi-busy) between smoother and "
                        "policy")
    p.add_argument("--link-rtt", type=float, default=None, metavar="MS",
                   help="through the link emulator with this round trip (each way half of it, "
                        "+-10 %% jitter), in place of the profile's delay; without --link, the "
                        "'none' profile. 0 puts the hop in with no delay, as every cell of "
                        "`./tether bench closed-loop` has it")
    p.add_argument("--method", default="rtc_identity",
                   choices=["sync", "naive", "hard", "rtc_vjp", "rtc_identity"])
    p.add_argument("--model", default="tiny", help="policy model id (key placeholder)")
    p.add_argument("--log-dir", default="runs/eval-logs", help="per-process logs")
    p.add_argument("--noise-scale", type=float, default=None, metavar="S",
                   help="the action expert's initial flow noise x S (0: deterministic; "
                        "default: the checkpoint's noise_scale)")
    p.add_argument("--action-mode", choices=["joint", "ee"], default=None,
                   help="how the action expert decodes chunks: joint slots, or IK from the "
                        "ee deltas (a policy trained with --action-mode ee); default: the "
                        "checkpoint's")
    p.add_argument("--target-hold-chunks", type=int, default=3, metavar="N",
                   help="the action expert's --target-hold-chunks: per episode, serve the "
                        "median of the VLM's first N target estimates for the rest of it "
                        "(0: every chunk gets the VLM's own estimate)")
    p.add_argument("--flow-steps", type=int, default=None, metavar="N",
                   help="the action expert's Euler steps per chunk (its --steps); default: "
                        "the checkpoint's num_steps")
    p.add_argument("--traces", action="store_true",
                   help="per episode, the gripper path and object heights as LOG_DIR/"
                        "<task>-<wording>-<seed>.png (and -trace.json); for a policy with a "
                        "target input also the served target's error (served-targets.jsonl)")


def run(args) -> int:
    import json
    import logging
    from pathlib import Path

    from tether_training.evaluate import EvalConfig, evaluate, format_table

    try:
        cfg = EvalConfig(checkpoint=Path(args.checkpoint), tasks=tuple(args.task),
                         episodes=args.episodes, seed=args.seed, timeout_s=args.timeout,
                         kinds=tuple(k.strip() for k in args.wordings.split(",") if k.strip()),
                         link_profile=args.link, link_rtt_ms=args.link_rtt,
                         method=args.method, model_id=args.model,
                         log_dir=Path(args.log_dir), traces=args.traces,
                         noise_scale=args.noise_scale, action_mode=args.action_mode,
                         target_hold_chunks=args.target_hold_chunks,
                         flow_steps=args.flow_steps)
        cells = evaluate(cfg)
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        logging.getLogger("tether.training.eval").error("%s", e)
        return 1
    print(format_table(cells))
    from tether_expert.checkpoint import load_config

    pc = load_config(Path(args.checkpoint))
    # what the served expert used: the checkpoint's where not given
    noise = pc.noise_scale if args.noise_scale is None else args.noise_scale
    mode = args.action_mode or pc.action_mode
    steps = args.flow_steps or pc.num_steps
    print(json.dumps({"checkpoint": args.checkpoint, "noise_scale": noise, "action_mode": mode,
                      "target_hold_chunks": args.target_hold_chunks, "flow_steps": steps,
                      "method": args.method,
                      "link": args.link or None,
                      "link_rtt_ms": args.link_rtt, "results": [c.summary() for c in cells],
                      "episodes": [vars(r) for c in cells for r in c.results]}))
    return 0
