"""Frozen-VLM features per training sample, computed once (`tether train --freeze-vlm`).

With the VLM frozen, a sample's features depend only on its images and prompt, so each
sample's are computed on its first draw (no autograd, with that draw's augmented images and
prompt) and reused on every later draw. On ALOHA at 224 px (batch 16, this 2-core VM) the
VLM's forward and backward took 1.27 s of a 2.5 s step with scene views, its forward alone
0.55 s: after the first pass over the data a step is the expert's forward and backward only.

Kept in memory as float16: ALOHA's 147 visual and about 200 language tokens of width 128 are
about 90 KB per sample (2.7 GB for 30,000 samples).

`save` and `load` keep a cache on disk (`tether train --feature-cache FILE`) for the next
frozen stage on the same VLM and data, which then skips the slow first pass. The file
(safetensors) carries a `fingerprint` of everything a sample's features depend on; a file
with another fingerprint is not used (a warning says so) and is rewritten at the end. A
reused cache keeps the augmentation (colour jitter, wording, dropped prompt fields) drawn by
the run that encoded each sample.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from tether_training.forward import Batch, Features, vlm_features
from tether_training.paraphrase import training_wordings

log = logging.getLogger("tether.training")

FORMAT = "tether-feature-cache/1"


def fingerprint(vlm, ds, cfg) -> str:
    """sha256 over what cached features depend on: the VLM's weights and config, the
    recordings (path, size, modification time), the dataset's config and sample order, and
    the augmentation a sample's first draw used (`TrainConfig`'s settings, and the training
    wordings of each recorded instruction)."""
    h = hashlib.sha256(FORMAT.encode())
    for k, v in sorted(vlm.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy())
    h.update(repr(vlm.cfg).encode())
    for p in sorted({os.path.abspath(e.path) for e in ds.episodes}):
        st = os.stat(p)
        h.update(f"{p}:{st.st_size}:{st.st_mtime_ns}".encode())
    h.update(repr(ds.cfg).encode())
    h.update(np.asarray(ds.index, dtype=np.int64).tobytes())
    h.update(repr((cfg.jitter, cfg.prompt_dropout, cfg.paraphrase_keep,
                   cfg.word_noise)).encode())
    for ins in sorted({e.instruction for e in ds.episodes}):   # the paraphrases drawn from
        h.update(repr(training_wordings(ins)).encode())
    return h.hexdigest()


class FeatureCache:
    """Per-sample VLM features of one frozen encoder, keyed by dataset index."""

    def __init__(self, vlm) -> None:
        self.vlm = vlm
        self._rows: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}  # visual, language
        # camera ids and token coordinates per visual length: batches of different cameras
        # (UR5e's one, ALOHA's three) lay their visual tokens out differently
        self._layout: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        self.computed = 0   # samples encoded (each once)
        self.loaded = 0     # samples read from a cache file (`load`)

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

    def save(self, path: str | Path, fp: str) -> int:
        """Write every cached sample to `path` (atomically: a temporary file, then a
        rename) under fingerprint `fp`; returns how many."""
        from safetensors.torch import save_file

        by_len: dict[int, list[int]] = defaultdict(list)
        for i, (vis, _) in self._rows.items():
            by_len[vis.shape[0]].append(i)
        tensors = {}
        for n, ids in by_len.items():
            ids.sort()
            langs = [self._rows[i][1] for i in ids]
            cam, coords = self._layout[n]
            tensors |= {f"{n}.index": torch.tensor(ids, dtype=torch.int64),
                        f"{n}.visual": torch.stack([self._rows[i][0] for i in ids]),
                        f"{n}.language": torch.cat(langs),
                        f"{n}.language_len": torch.tensor([x.shape[0] for x in langs]),
                        f"{n}.camera": cam.contiguous(), f"{n}.coords": coords.contiguous()}
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        save_file(tensors, str(tmp), metadata={"format": FORMAT, "fingerprint": fp})
        tmp.replace(path)
        log.info("feature cache: %d samples written to %s", len(self._rows), path)
        return len(self._rows)

    def load(self, path: str | Path, fp: str) -> int:
        """Add the samples of the cache file at `path` if its fingerprint is `fp`; returns
        how many (0, with a warning that says why, for a missing, unreadable or other
        file: those samples are encoded on their first draw as without a file)."""
        from safetensors import SafetensorError, safe_open

        path = Path(path)
        if not path.exists():
            log.info("feature cache: no %s yet; it is written at the end", path)
            return 0
        try:
            with safe_open(str(path), "pt") as f:
                meta = f.metadata() or {}
                if meta.get("format") != FORMAT or meta.get("fingerprint") != fp:
                    log.warning("feature cache: %s was written for another VLM, recordings "
                                "or dataset settings (fingerprint %s, this run %s); encoding "
                                "afresh and overwriting it at the end", path,
                                meta.get("fingerprint", "none")[:12], fp[:12])
                    return 0
                rows, layout = {}, {}
                for n in sorted({int(k.split(".")[0]) for k in f.keys()}):
                    ids = f.get_tensor(f"{n}.index").tolist()
                    vis = f.get_tensor(f"{n}.visual")
                    lang = torch.split(f.get_tensor(f"{n}.language"),
                                       f.get_tensor(f"{n}.language_len").tolist())
                    layout[n] = (f.get_tensor(f"{n}.camera"), f.get_tensor(f"{n}.coords"))
                    rows |= {i: (vis[k], lang[k]) for k, i in enumerate(ids)}
        except (SafetensorError, OSError, KeyError, ValueError) as e:
            log.warning("feature cache: %s is unreadable (%s); encoding afresh and "
                        "overwriting it at the end", path, e)
            return 0
        self._rows |= rows
        self._layout |= layout
        self.loaded += len(rows)
        log.info("feature cache: %d samples read from %s", len(rows), path)
        return len(rows)
