"""python -m tether_vlm --model tiny [--checkpoint DIR]: the VLM encoder service."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

log = logging.getLogger("tether.vlm")


def main(argv: list[str] | None = None) -> int:
    from tether_bus import add_transport_args
    from tether_bus.process import stop_on_signals, transport_or_none

    ap = argparse.ArgumentParser(
        prog="python -m tether_vlm",
        description="Serve Qwen-VL backbone features on tether/vlm/<model>/encode.")
    ap.add_argument("--model", default="tiny",
                    help="model id (key placeholder); also the preset without --checkpoint "
                         "(tiny, tiny-context, full, full-context)")
    ap.add_argument("--checkpoint", type=Path, help="tether policy checkpoint directory "
                    "(config.json + vlm.safetensors)")
    ap.add_argument("--hf-backbone", type=Path,
                    help="local Hugging Face Qwen3.5 checkpoint dir whose weights (and tokenizer) "
                         "replace the backbone's")
    ap.add_argument("--seed", type=int, default=0, help="init seed without --checkpoint")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    add_transport_args(ap)
    args = ap.parse_args(argv)
    logging.basicConfig(level=os.environ.get("TETHER_LOG", "INFO").upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # never download at run time

    stop = stop_on_signals(log)
    transport = transport_or_none(args)
    if transport is None:
        return 2

    import torch
    from tether_bus import Bus, open_session

    from tether_vlm.configs import ConfigError
    from tether_vlm.service import VlmService, load_encoder

    torch.set_num_threads(args.threads)
    try:
        enc = load_encoder(args.model, args.checkpoint, args.hf_backbone, args.seed, args.device)
    except (ConfigError, FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if stop.is_set():
        return 0
    session = open_session(transport)
    service = VlmService(enc, args.model)
    try:
        service.start(Bus(session, name="vlm_encoder"))
        while not stop.is_set():
            stop.wait(0.5)
    finally:
        service.stop()
        session.close()
    log.info("vlm_encoder stopped after %d requests", service.served)
    return 0


if __name__ == "__main__":
    sys.exit(main())
