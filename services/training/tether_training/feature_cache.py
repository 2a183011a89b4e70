"""Frozen-VLM features per training sample, computed once (`tether train --freeze-vlm`).

With the VLM frozen, a sample's features depend only on its images and prompt, so each
sample's are computed on its first draw (no autograd, with that draw's augmented images and
prompt) and reused on every later draw. On ALOHA at 224 px (batch 16, this 2-core VM) the
VLM's forward and backward took 1.27 s of a 2.5 s step with scene views, its forward alone
0.55 s: after the first pass over the data a step is the expert's forward and backward only.

Kept in memory as float16: ALOHA's 147 visual and about 200 language tokens of width 128 are
about 90 KB per sample (2.7 GB for 30,000 samples).
"""

from __future__ import annotations

import torch

from tether_training.forward import Batch, Features, vlm_features


class FeatureCache:
    """Per-sample VLM features of one frozen encoder, keyed by dataset index."""

    def __init__(self, vlm) -> None:
        self.vlm = vlm
        self._rows: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}  # visual, language
        # camera ids and token coordinates per visual length: batches of different cameras
        # (UR5e's one, ALOHA's three) lay their visual tokens out differently
        self._layout: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        self.computed = 0   # samples encoded (each once)

    def __len__(self) -> int:
        return len(self._rows)

    def features(self, batch: Batch) -> Features:
        """The batch's features, encoding the samples not seen before. Needs
        `batch.sample_index` (`Trainer.make_batch` sets it)."""
        idx = list(batch.sample_index)
        if len(idx) != len(batch.prompts):
            raise ValueError(f"feature cache: the batch has {len(batch.prompts)} samples but "
                             f"{len(idx)} sample indices (make_batch sets them)")
        new = [j for j, i in enumerate(idx) if i not in self._rows]
        if new:
            self._encode(batch, new)
        vis = torch.stack([self._rows[i][0] for i in idx]).float()
        langs = [self._rows[i][1] for i in idx]
        width = max(x.shape[0] for x in langs)
        lang = torch.zeros(len(idx), width, vis.shape[-1])
        valid = torch.zeros(len(idx), width, dtype=torch.bool)
        for j, x in enumerate(langs):
            lang[j, :x.shape[0]] = x.float()
            valid[j, :x.shape[0]] = True
        cam, coords = self._layout[vis.shape[1]]
        b = len(idx)
        return Features(vis, cam.expand(b, -1), coords.expand(b, -1, -1), lang, valid)

    def _encode(self, batch: Batch, rows: list[int]) -> None:
        hist = None
        if batch.history is not None:
            frames, states, actions = batch.history
            hist = (frames[rows], states[rows], actions[rows])
        with torch.no_grad():
            f = vlm_features(self.vlm, batch.images[rows], [batch.prompts[j] for j in rows],
                             hist)
        self._layout.setdefault(f.visual.shape[1], (f.visual_camera[:1].clone(),
                                                    f.visual_coords[:1].clone()))
        for k, j in enumerate(rows):
            # language_valid is a prefix: the real tokens, left-aligned (then the target token)
            n = int(f.language_valid[k].sum())
            self._rows[batch.sample_index[j]] = (f.visual[k].half(),
                                                 f.language[k, :n].half().clone())
        self.computed += len(rows)
