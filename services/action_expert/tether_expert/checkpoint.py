"""Policy checkpoints: one directory per policy.

    config.json        PolicyConfig (VLM + expert sizes, image size, chunk length, steps, ...)
    vlm.safetensors    VlmEncoder state dict (Qwen3.5 backbone + history MLPs)
    expert.safetensors ActionExpert state dict
    stats.json         per-embodiment normalisation quantiles

`python -m tether_expert.checkpoint --init tiny --out DIR --seed 0` writes an untrained one.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from tether_expert.model import ActionExpert, ExpertConfig, expert_preset
from tether_expert.normalize import NormStats, load_stats, save_stats
from tether_expert.sampling import valid_noise_scale
from tether_vlm.config import VlmConfig, vlm_preset
from tether_vlm.configs import ConfigError, from_dict, preset, to_dict

log = logging.getLogger("tether.expert.checkpoint")

FORMAT = "tether-policy/1"
DEFAULT_EMBODIMENTS = ("robot_aloha", "robot_ur5e", "robot_panda")
ACTION_MODES = ("joint", "ee")  # codec.MODES (the codec loads Pinocchio; the config must not)


@dataclass(frozen=True)
class PolicyConfig:
    model_id: str
    vlm: VlmConfig
    expert: ExpertConfig
    num_steps: int = 4            # Euler steps (10 for the context variant, MODEL.md 5)
    policy_rate_hz: float = 30.0  # rate the chunk's actions are meant for
    # Serving's sampling temperature (sampling.sample's noise_scale) unless the action expert
    # is given one: set where closed-loop evaluation measured a better one than 1.
    noise_scale: float = 1.0
    # The action representation the expert was trained on (codec MODES). "joint": joint and
    # gripper slots only, so only joint decoding is meaningful. "ee": the camera-frame ee deltas
    # too (MODEL.md section 3; the joint slots are trained as well), so either decoding works.
    action_mode: str = "joint"
    embodiments: tuple[str, ...] = DEFAULT_EMBODIMENTS
    seed: int = 0
    format: str = FORMAT

    def __post_init__(self) -> None:
        if self.format != FORMAT:
            raise ConfigError(f"checkpoint format {self.format!r}, expected {FORMAT!r}")
        if self.vlm.hidden != self.expert.d_vlm:
            raise ConfigError(f"expert d_vlm {self.expert.d_vlm} != VLM hidden {self.vlm.hidden}")
        if self.num_steps < 1 or self.policy_rate_hz <= 0:
            raise ConfigError("num_steps >= 1 and policy_rate_hz > 0 required")
        if not valid_noise_scale(self.noise_scale):
            raise ConfigError(f"noise_scale {self.noise_scale}: must be finite and >= 0")
        if self.action_mode not in ACTION_MODES:
            raise ConfigError(f"action_mode {self.action_mode!r}: expected one of {ACTION_MODES}")
        if (self.expert.anchor_target or self.expert.anchor_carry) and self.action_mode != "ee":
            raise ConfigError("expert.anchor_target / anchor_carry shift the ee translation "
                              "slots: they need action_mode 'ee'")

    @property
    def chunk_len(self) -> int:
        return self.expert.chunk_len

    @property
    def uses_context(self) -> bool:
        return self.vlm.context_chunks > 0


def _policy(model_id: str, vlm: str, expert: str, steps: int) -> PolicyConfig:
    return PolicyConfig(model_id=model_id, vlm=vlm_preset(vlm), expert=expert_preset(expert),
                        num_steps=steps)


POLICY_PRESETS: dict[str, PolicyConfig] = {
    "tiny": _policy("tiny", "tiny", "tiny", 4),
    "tiny-context": _policy("tiny-context", "tiny-context", "tiny", 10),
    "full": _policy("full", "full", "full", 4),
    "full-context": _policy("full-context", "full-context", "full", 10),
}


def policy_preset(name: str) -> PolicyConfig:
    return preset(POLICY_PRESETS, name, "policy")


@dataclass
class Policy:
    cfg: PolicyConfig
    expert: ActionExpert | None
    stats: dict[str, NormStats] = field(default_factory=dict)
    vlm: object | None = None  # tether_vlm.model.VlmEncoder


def build_policy(cfg: PolicyConfig, *, seed: int | None = None, with_vlm: bool = True,
                 device: str = "cpu") -> Policy:
    """Untrained policy, deterministic from the seed."""
    from tether_vlm.model import build_encoder

    seed = cfg.seed if seed is None else seed
    cfg = replace(cfg, seed=seed)
    torch.manual_seed(seed + 1)
    with torch.device(device):
        expert = ActionExpert(cfg.expert).eval()
    vlm = build_encoder(cfg.vlm, seed=seed, device=device) if with_vlm else None
    return Policy(cfg, expert, {e: NormStats.identity() for e in cfg.embodiments}, vlm)


def save_checkpoint(directory: Path, policy: Policy) -> None:
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    (d / "config.json").write_text(json.dumps(to_dict(policy.cfg), indent=1))
    if policy.expert is not None:
        save_file({k: v.contiguous() for k, v in policy.expert.state_dict().items()},
                  str(d / "expert.safetensors"))
    if policy.vlm is not None:
        # The backbone ties nothing, but safetensors refuses shared storage: clone to be safe.
        save_file({k: v.contiguous().clone() for k, v in policy.vlm.state_dict().items()},
                  str(d / "vlm.safetensors"))
    save_stats(d / "stats.json", policy.stats)
    log.info("saved policy %s to %s", policy.cfg.model_id, d)


def copy_checkpoint_files(src: Path, dst: Path) -> None:
    """Every file of checkpoint directory `src` copied into `dst` (made if missing): the base
    a stage that adds or replaces some weights (`tether train-target`, `train-yaw-reader`)
    writes over, so everything it does not touch stays the init's, byte for byte."""
    import shutil

    dst.mkdir(parents=True, exist_ok=True)
    for f in src.iterdir():
        if f.is_file():
            shutil.copy2(f, dst / f.name)


def load_config(directory: Path) -> PolicyConfig:
    path = Path(directory) / "config.json"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file (is {directory} a tether checkpoint?)")
    return from_dict(PolicyConfig, json.loads(path.read_text()), where=str(path))


def load_checkpoint(directory: Path, *, expert: bool = True, vlm: bool = False,
                    device: str = "cpu") -> Policy:
    """Load the parts asked for; missing or mismatched tensors fail loudly (strict)."""
    from tether_vlm.model import load_encoder_weights

    d = Path(directory)
    cfg = load_config(d)
    stats = load_stats(d / "stats.json")
    missing = [e for e in cfg.embodiments if e not in stats]
    if missing:
        raise ConfigError(f"{d}/stats.json lacks embodiments {missing}")
    net = None
    if expert:
        with torch.device("meta"):
            net = ActionExpert(cfg.expert)
        net.load_state_dict(load_file(str(d / "expert.safetensors"), device=device),
                            strict=True, assign=True)
        net.eval()
    enc = None
    if vlm:
        enc = load_encoder_weights(d, cfg.vlm, device=device)
    return Policy(cfg, net, stats, enc)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tether_expert.checkpoint",
                                 description="Create an untrained tether policy checkpoint.")
    ap.add_argument("--init", required=True, metavar="PRESET",
                    help=f"policy preset: {', '.join(POLICY_PRESETS)}")
    ap.add_argument("--out", required=True, type=Path, help="checkpoint directory to write")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--embodiment", action="append", metavar="PLATFORM",
                    help=f"normalisation-stats key, repeatable (default: {', '.join(DEFAULT_EMBODIMENTS)})")
    args = ap.parse_args(argv)
    logging.basicConfig(level="INFO", format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        cfg = policy_preset(args.init)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.embodiment:
        cfg = replace(cfg, embodiments=tuple(args.embodiment))
    torch.set_num_threads(2)
    save_checkpoint(args.out, build_policy(cfg, seed=args.seed))
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
