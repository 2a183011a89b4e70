"""python -m tether_expert --model tiny --checkpoint DIR --vlm-model tiny: the policy service."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

log = logging.getLogger("tether.expert")


def main(argv: list[str] | None = None) -> int:
    from tether_bus import add_transport_args
    from tether_bus.process import stop_on_signals, transport_or_none

    ap = argparse.ArgumentParser(
        prog="python -m tether_expert",
        description="Serve action chunks on tether/policy/<model>/infer (flow matching + RTC).")
    ap.add_argument("--model", default="tiny", help="model id (key placeholder)")
    ap.add_argument("--checkpoint", type=Path, required=True,
                    help="policy checkpoint directory (python -m tether_expert.checkpoint "
                         "--init tiny --out DIR makes an untrained one)")
    ap.add_argument("--vlm-model", default=None,
                    help="model id of the VLM encoder to query (default: --model)")
    ap.add_argument("--vlm-timeout", type=float, default=5.0, help="s to wait for VLM features")
    ap.add_argument("--vlm-wait", type=float, default=30.0,
                    help="s to wait at start for a vlm_encoder liveliness token before "
                         "announcing readiness")
    ap.add_argument("--action-mode", choices=["joint", "ee"], default=None,
                    help="decode chunks from the joint slots, or with IK from the camera-frame "
                         "ee deltas (only for a policy trained with --action-mode ee); "
                         "default: the mode the checkpoint was trained in")
    ap.add_argument("--steps", type=int, default=None,
                    help="Euler steps (default: the checkpoint's, 4 or 10 with context)")
    ap.add_argument("--noise-scale", type=float, default=None, metavar="S",
                    help="multiply the initial flow noise (a temperature; 0: deterministic; "
                         "default: the checkpoint's noise_scale, 1 unless its config sets it)")
    ap.add_argument("--target-log", default=None, metavar="PATH",
                    help="append one JSON line per chunk with the VLM target it was sampled "
                         "with (a checkpoint with a target input; diagnostics)")
    ap.add_argument("--target-hold-chunks", type=int, default=3, metavar="N",
                    help="per robot and episode, serve the median of the VLM's first N target "
                         "estimates for the rest of the episode, before a hand near the "
                         "object can pull them (tether_expert.target_hold; 0: every chunk "
                         "gets the VLM's own estimate)")
    ap.add_argument("--hard-mask-jacobian", choices=["vjp", "identity"], default="vjp")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    ap.add_argument("--device", default="cpu")
    add_transport_args(ap)
    args = ap.parse_args(argv)
    logging.basicConfig(level=os.environ.get("TETHER_LOG", "INFO").upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    stop = stop_on_signals(log)
    transport = transport_or_none(args)
    if transport is None:
        return 2

    import torch
    from tether_bus import Bus, open_session

    from tether_expert.checkpoint import load_checkpoint
    from tether_expert.service import PolicyService, ServiceConfig
    from tether_vlm.configs import ConfigError

    torch.set_num_threads(args.threads)
    try:
        policy = load_checkpoint(args.checkpoint, device=args.device)
        cfg = ServiceConfig(model_id=args.model, vlm_model=args.vlm_model or args.model,
                            vlm_timeout_s=args.vlm_timeout, action_mode=args.action_mode,
                            hard_mask_jacobian=args.hard_mask_jacobian, num_steps=args.steps,
                            noise_scale=args.noise_scale, target_log=args.target_log,
                            target_hold_chunks=args.target_hold_chunks)
        service = PolicyService(policy, cfg)  # refuses ee decoding of a joint-trained policy
    except (ConfigError, FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if stop.is_set():
        return 0
    session = open_session(transport)
    try:
        service.start(Bus(session, name="action_expert"), vlm_wait_s=args.vlm_wait, stop=stop)
        while not stop.is_set():
            stop.wait(0.5)
    finally:
        service.stop()
        session.close()
    log.info("action_expert stopped after %d requests", service.served)
    return 0


if __name__ == "__main__":
    sys.exit(main())
