"""python -m tether_expert.bench: CPU timings of the tiny policy (numbers in docs/model.md).

Reports median and minimum of repeated runs: on a shared 2-core machine the minimum is the
closest to the uncontended cost, the median to what a busy host sees.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import numpy as np
import torch


def _time(fn, n: int) -> dict:
    fn()
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": round(statistics.median(ts), 2), "min_ms": round(min(ts), 2)}


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m tether_expert.bench")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("-n", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    torch.set_num_threads(args.threads)
    from tether_expert.checkpoint import build_policy, policy_preset
    from tether_expert.model import count_parameters
    from tether_expert.normalize import NormStats
    from tether_expert.sampling import PolicyInputs, RtcConfig, sample
    from tether_vlm.prompt import Prompt

    cfg = policy_preset(args.preset)
    pol = build_policy(cfg, seed=0)
    rng = np.random.default_rng(0)
    s = cfg.vlm.image_size
    views = [rng.integers(0, 256, (s, s, 3), dtype=np.uint8) for _ in range(3)]
    prompt = Prompt("robot_aloha", "Take the toy off the table and put it on the mat.", 1000, 30,
                    "arm side")
    out = {"preset": args.preset, "threads": args.threads, "load_avg": os.getloadavg()[0],
           "expert_params": count_parameters(pol.expert),
           "vlm_params": sum(p.numel() for p in pol.vlm.parameters())}
    out["encode_3_views"] = _time(lambda: pol.vlm.encode(views, prompt), args.n)
    feats = pol.vlm.encode(views, prompt)
    mask = np.zeros(80, bool)
    mask[0:17] = mask[29:46] = True
    eye = np.stack([np.eye(4)] * 3)
    inp = PolicyInputs(state=np.where(mask, 0.1, 0.0), mask=mask, ee_types=(2, 3),
                       calibrated=True, visual_tokens=feats.visual_tokens,
                       visual_camera_index=feats.visual_camera_index,
                       visual_patch_coords=feats.visual_patch_coords,
                       language_tokens=feats.language_tokens, camera_poses=eye,
                       reference_poses=eye[:2])
    st = NormStats.identity()
    h = cfg.chunk_len
    prev = sample(pol.expert, inp, st, seed=1)
    for steps in (4, 10):
        out[f"sample_{steps}_steps_naive"] = _time(
            lambda: sample(pol.expert, inp, st, num_steps=steps), args.n)
        for jac in ("identity", "vjp"):
            rtc = RtcConfig(prefix=prev[5:], prefix_start_step=5, delay_steps=4,
                            execution_horizon=h // 2, jacobian=jac)
            out[f"sample_{steps}_steps_rtc_{jac}"] = _time(
                lambda: sample(pol.expert, inp, st, num_steps=steps, chunk_step=5, rtc=rtc),
                args.n)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
