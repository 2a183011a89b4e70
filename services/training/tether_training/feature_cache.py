"""Frozen-VLM features per training sample, computed once (`tether train --freeze-vlm`).

With the VLM frozen, a sample's features depend only on its images and prompt, so each
sample's are computed on its first draw (no autograd, with that draw's augmented images and
prompt) and reused on every later draw. On ALOHA at 224 px (batch 16, this 2-core VM) the
VLM's forward and backward took 1.27 s of a 2.5 s step with scene views, its forward alone
0.55 s: after the first pass over the data a step is the expert's forward and backward only.

Kept in memory as float16: ALOHA's 147 visual and about 200 language tokens of width 128 are
about 90 KB per sample (2.7 GB for 30,000 samples).

`save` and `load` keep a cache on disk (`tether train --feature-cache FILE`) for the next
frozen stage on the same VLM, which then skips the slow first pass. Rows are keyed per sample
by its recording (path, size, modification time), the episode's position in that file and
its policy step, so a run at another stride, or on more recordings, reads the samples it
shares with the file and encodes only the others; the rows it does not use are kept and
written back. The file (safetensors) carries a `fingerprint` of everything else the features
depend on; a file with another fingerprint is not used (a warning says so) and is rewritten
at the end. A reused row keeps the augmentation (colour jitter, wording, dropped prompt
fields) drawn by the run that encoded it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections import defaultdict
from pathlib import Path

import torch

from tether_training.forward import Batch, Features, vlm_features

log = logging.getLogger("tether.training")

FORMAT = "tether-feature-cache/2"
Key = tuple[str, int, int]   # recording ("path|size|mtime_ns"), episode in it, policy step


def fingerprint(vlm, ds, cfg) -> str:
    """sha256 over what a sample's cached features depend on besides the sample itself: the
    VLM's weights and config, the image size and history of the dataset's samples, and the
    augmentation its first draw used (`TrainConfig`'s settings and the paraphrase
    vocabulary)."""
    from tether_training import paraphrase as pp

    h = hashlib.sha256(FORMAT.encode())
    for k, v in sorted(vlm.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy())
    h.update(repr(vlm.cfg).encode())
    h.update(repr((ds.cfg.image_size, ds.cfg.context_chunks, ds.cfg.context_steps)).encode())
    h.update(repr((cfg.jitter, cfg.prompt_dropout, cfg.paraphrase_keep,
                   cfg.word_noise)).encode())
    h.update(repr((pp.COLOURS_TRAIN, pp.OBJECTS_TRAIN, pp.POLITE_TRAIN,
                   pp.TEMPLATES)).encode())
    return h.hexdigest()


def sample_keys(ds) -> list[Key]:
    """Each dataset sample's `Key`, in dataset order."""
    files: dict[str, str] = {}
    for e in ds.episodes:
        if e.path not in files:
            st = os.stat(e.path)
            files[e.path] = f"{os.path.abspath(e.path)}|{st.st_size}|{st.st_mtime_ns}"
    return [(files[ds.episodes[e].path], ds.episodes[e].file_index,
             int(ds.episodes[e].steps[k])) for e, k in ds.index]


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
        # rows of a loaded file that are not samples of this run's dataset, written back
        self._other: dict[Key, tuple[torch.Tensor, torch.Tensor]] = {}

    def __len__(self) -> int:
        return len(self._rows)

    def has(self, index: int) -> bool:
        """Whether dataset sample `index` has its features here (loaded or encoded)."""
        return index in self._rows

    def visual(self, index: int) -> torch.Tensor:
        """Dataset sample `index`'s visual tokens [T, D] (float16), as `features` reads them."""
        return self._rows[index][0]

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

    def save(self, path: str | Path, fp: str, keys: list[Key]) -> int:
        """Write every cached sample (`keys`: `sample_keys` of the dataset), and the loaded
        rows of other samples, to `path` under fingerprint `fp`, atomically (a temporary
        file, then a rename); returns how many rows."""
        from safetensors.torch import save_file

        rows = {keys[i]: r for i, r in self._rows.items()} | self._other
        files = sorted({k[0] for k in rows})
        file_no = {f: n for n, f in enumerate(files)}
        by_len: dict[int, list[Key]] = defaultdict(list)
        for k, (vis, _) in rows.items():
            by_len[vis.shape[0]].append(k)
        tensors = {}
        for n, ks in by_len.items():
            ks.sort()
            langs = [rows[k][1] for k in ks]
            cam, coords = self._layout[n]
            tensors |= {f"{n}.file": torch.tensor([file_no[k[0]] for k in ks], dtype=torch.int32),
                        f"{n}.episode": torch.tensor([k[1] for k in ks], dtype=torch.int32),
                        f"{n}.step": torch.tensor([k[2] for k in ks], dtype=torch.int64),
                        f"{n}.visual": torch.stack([rows[k][0] for k in ks]),
                        f"{n}.language": torch.cat(langs),
                        f"{n}.language_len": torch.tensor([x.shape[0] for x in langs]),
                        f"{n}.camera": cam.contiguous(), f"{n}.coords": coords.contiguous()}
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        save_file(tensors, str(tmp), metadata={"format": FORMAT, "fingerprint": fp,
                                               "files": json.dumps(files)})
        tmp.replace(path)
        log.info("feature cache: %d samples written to %s", len(rows), path)
        return len(rows)

    def load(self, path: str | Path, fp: str, keys: list[Key]) -> int:
        """Add the rows of the cache file at `path` if its fingerprint is `fp`: those of this
        dataset's samples (`keys`, as for `save`) as cached, the others kept for `save`.
        Returns how many of this dataset's samples it had (0, with a warning that says why,
        for an unreadable file or one with another fingerprint: the samples are then
        encoded on their first draw, as without a file)."""
        from safetensors import SafetensorError, safe_open

        path = Path(path)
        if not path.exists():
            log.info("feature cache: no %s yet; it is written at the end", path)
            return 0
        index = {k: i for i, k in enumerate(keys)}
        try:
            with safe_open(str(path), "pt") as f:
                meta = f.metadata() or {}
                if meta.get("format") != FORMAT or meta.get("fingerprint") != fp:
                    log.warning("feature cache: %s was written for another VLM, image size or "
                                "augmentation (fingerprint %s, this run %s); encoding afresh "
                                "and overwriting it at the end", path,
                                meta.get("fingerprint", "none")[:12], fp[:12])
                    return 0
                files = json.loads(meta["files"])
                rows, other, layout = {}, {}, {}
                for n in sorted({int(k.split(".")[0]) for k in f.keys()}):
                    fs, eps, steps = (f.get_tensor(f"{n}.{c}").tolist()
                                      for c in ("file", "episode", "step"))
                    vis = f.get_tensor(f"{n}.visual")
                    lang = torch.split(f.get_tensor(f"{n}.language"),
                                       f.get_tensor(f"{n}.language_len").tolist())
                    layout[n] = (f.get_tensor(f"{n}.camera"), f.get_tensor(f"{n}.coords"))
                    for j, key in enumerate(zip((files[x] for x in fs), eps, steps)):
                        if key in index:
                            rows[index[key]] = (vis[j], lang[j])
                        else:
                            other[key] = (vis[j], lang[j])
        except (SafetensorError, OSError, KeyError, ValueError, IndexError) as e:
            log.warning("feature cache: %s is unreadable (%s); encoding afresh and "
                        "overwriting it at the end", path, e)
            return 0
        self._rows |= rows
        self._other |= other
        self._layout |= layout
        self.loaded += len(rows)
        log.info("feature cache: %d of this run's %d samples read from %s (%d rows of other "
                 "samples kept)", len(rows), len(keys), path, len(other))
        return len(rows)
