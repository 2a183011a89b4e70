"""Fresh parts for a loaded policy (`train.initial_policy`): a checkpoint trained without a part
that a run asks for gets it newly initialised from the run's seed; every other weight stays."""

from __future__ import annotations

from dataclasses import replace


def with_target_input(pol, seed: int) -> None:
    """Give a loaded expert a freshly initialised target input (from `seed`), as
    `ActionExpert` builds one; the rest of its weights stay."""
    import torch

    from tether_expert.model.target import target_mlp

    ecfg = replace(pol.cfg.expert, target_input=True)
    with torch.random.fork_rng():
        torch.manual_seed(seed + 13)
        pol.expert.target_mlp = target_mlp(ecfg.hidden)
    pol.expert.cfg = ecfg
    pol.cfg = replace(pol.cfg, expert=ecfg)


def with_target_token(pol, seed: int) -> None:
    """Give a loaded text-first policy a freshly initialised target token (from `seed`)."""
    import torch

    from tether_vlm.target import TargetToken

    vcfg = replace(pol.cfg.vlm, target_token=True)
    with torch.random.fork_rng():
        torch.manual_seed(seed + 11)
        pol.vlm.target = TargetToken(vcfg.hidden)
    pol.vlm.cfg = vcfg
    pol.cfg = replace(pol.cfg, vlm=vcfg)
