"""Normalisation statistics for training: per-platform quantiles of the recorded states and
actions (`compute_stats`), the auxiliary targets' scales (`target_norms`), and what a
fine-tuned checkpoint keeps of its own (`finetune_stats`)."""

from __future__ import annotations

import numpy as np


def _quantiles(vals: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    q01, q99 = -np.ones(vals.shape[1]), np.ones(vals.shape[1])
    for d in range(vals.shape[1]):
        v = vals[ok[:, d], d]
        if len(v):
            lo, hi = np.quantile(v, 0.01), np.quantile(v, 0.99)
            mid, half = (lo + hi) / 2, max((hi - lo) / 2, 0.02)
            q01[d], q99[d] = mid - half, mid + half
    return q01, q99


def compute_stats(ds, platforms: list[str]) -> dict:
    """q01/q99 per populated dim over every state and valid action of the platform; dims
    without data keep [-1, 1]; near-constant dims get a minimum span (a joint that never moved
    must not turn millimetres into saturated inputs). Where the actions populate end-effector
    slots (ee mode: deltas, not the state's absolute pose), those get their own action
    quantiles and the state's come from states alone; joints and grippers stay shared."""
    from tether_expert.normalize import NormStats, shared_dims

    out = {}
    for p in platforms:
        vals, ok, is_action = ds.norm_values(p)
        both = shared_dims()
        sep = ~both & ok[is_action].any(axis=0)
        if not sep.any():
            out[p] = NormStats(*_quantiles(vals, ok))
            continue
        q01, q99 = _quantiles(vals, ok & (both | ~is_action[:, None]))
        a01, a99 = _quantiles(vals, ok & (both | is_action[:, None]))
        out[p] = NormStats(q01, q99, np.where(sep, a01, q01), np.where(sep, a99, q99))
    return out


def target_norms(ds) -> dict:
    """Per platform (offset, scale) of the auxiliary targets (`heads.localisation_norms`),
    over the episodes that have object poses."""
    from tether_training.heads import localisation_norms

    out = {}
    for p in ds.platforms:
        eps = [e for e in ds.episodes if e.platform == p and e.target is not None]
        out[p] = localisation_norms(np.array([e.target for e in eps]).reshape(-1, 4),
                                    np.array([e.cubes for e in eps]).reshape(-1, 6),
                                    np.array([e.cubes_mask for e in eps]).reshape(-1, 6))
    return out


def finetune_stats(init, data):
    """The normalisation a fine-tuned policy uses: the one its weights learned (`init`), except
    that a joint-mode checkpoint fine-tuned in ee mode takes the dataset's action quantiles for
    the ee slots, which it never normalised before (its state quantiles stay)."""
    from tether_expert.normalize import NormStats

    if init.separate_actions or not data.separate_actions:
        return init
    new = (data.action_q01 != data.q01) | (data.action_q99 != data.q99)
    return NormStats(init.q01, init.q99, np.where(new, data.action_q01, init.q01),
                     np.where(new, data.action_q99, init.q99))


def is_identity(s) -> bool:
    """Whether NormStats `s` maps every dim to itself (q01 -1, q99 1: an untrained preset's)."""
    return bool(np.all(s.q01 == -1) and np.all(s.q99 == 1))
