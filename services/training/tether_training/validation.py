"""Flow-matching loss on held-out recordings during training (`tether train --val-episodes`).

The training loss only says how well the model fits the scenes it trains on; held-out
recordings say whether that fit carries over to new scenes, and it takes seconds where a
closed-loop evaluation takes 5-11 minutes, so it can run every few hundred steps. It rules
overfitting in or out; it does not predict the closed loop. Session 26's third frozen ALOHA
stage fit held-out recordings better than the checkpoint it started from (`tether
eval-offline`) while its closed-loop success fell from 5/16 to 0/16.

Every `val_every` steps it computes the masked flow-matching loss (the training loss without
the auxiliary heads), with fixed times and noise, on up to `val_samples` samples spread evenly
over the held-out recordings, and on as many training samples spread over the training set:
the gap between the two is the overfitting. Both use the recorded target input and no
augmentation. With a frozen VLM each set's features are computed once, in caches of their
own (the training cache keeps the augmented first draws it trains on).
"""

from __future__ import annotations

import numpy as np
import torch

from tether_training.dataset import EpisodeDataset, expand_episodes
from tether_training.feature_cache import FeatureCache
from tether_training.forward import vlm_features

VAL_BATCH = 16
VAL_SEED = 4242


def spread(n: int, k: int) -> list[int]:
    """Up to k indices spread evenly over range(n), first and last included."""
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, min(n, k))}) if n else []


class EpisodeValidation:
    """The held-out recordings of one run and the fixed samples it scores."""

    def __init__(self, tr, patterns: tuple[str, ...], max_samples: int) -> None:
        from tether_training.train import TrainError

        train_files = {str(p) for p in expand_episodes(list(tr.cfg.episodes))}
        both = sorted(train_files & {str(p) for p in expand_episodes(list(patterns))})
        if both:
            raise TrainError(f"val_episodes must be held out, but {both} are also training "
                             f"recordings")
        self.ds = EpisodeDataset(list(patterns), tr.ds.cfg)
        unknown = sorted(set(self.ds.platforms) - set(tr.policy.stats))
        if unknown:
            raise TrainError(f"val_episodes: platforms {unknown} are not in the training "
                             f"recordings ({sorted(tr.policy.stats)}): no normalisation")
        self.val_idx = spread(len(self.ds), max_samples)
        self.train_idx = spread(len(tr.ds), len(self.val_idx))
        frozen = tr.features is not None
        self.caches = (FeatureCache(tr.vlm), FeatureCache(tr.vlm)) if frozen else (None, None)

    def __call__(self, tr) -> dict:
        """One validation row: step, held-out and training-sample loss, sample count."""
        return {"step": len(tr.losses),
                "val_loss": self._loss(tr, self.ds, self.val_idx, self.caches[0]),
                "train_loss": self._loss(tr, tr.ds, self.train_idx, self.caches[1]),
                "samples": len(self.val_idx)}

    @staticmethod
    def _loss(tr, ds, idx: list[int], cache) -> float:
        tr.vlm.eval()
        tr.expert.eval()
        total = 0.0
        with torch.no_grad():
            for k in range(0, len(idx), VAL_BATCH):
                chunk = idx[k:k + VAL_BATCH]
                b = tr.make_batch(chunk, train=False, ds=ds)
                feats = cache.features(b) if cache is not None else \
                    vlm_features(tr.vlm, b.images, b.prompts, b.history)
                g = torch.Generator().manual_seed(VAL_SEED + k)
                total += float(tr.flow_loss(b, feats, generator=g)) * len(chunk)
        return total / len(idx)
