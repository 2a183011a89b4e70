"""The auxiliary localisation heads of training (`train.py` module doc); not in checkpoints,
except that with the target token (`tether_vlm.target`) "named" and "named_pool" are the
encoder's own modules, trained here and served there.

"named" predicts where the instruction's object rests from one pooled feature: the mean
language token when the images come first (the text follows them, so it can see them), an
attention pool over the visual tokens when the text comes first (then only the visual tokens
can read both). "cubes_<platform>" reads every cube's (x, y) off the first camera's visual
tokens. With pointing (`aux_point`), "point_<platform>" scores every first-camera token per
cube colour, and the named cube is pointed at by `named_scores`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from tether_vlm.target import VisualPool, named_head

POINT_DIM = 64


def aux_heads(width: int, tokens_per_view: int, platforms: list[str], seed: int,
              point: bool = False, text_first: bool = False) -> nn.ModuleDict:
    """"named": pooled feature -> the named object's target (4 numbers). "cubes_<platform>":
    the first camera's visual tokens, flattened -> every cube's (x, y) (6 numbers): a direct,
    spatial readout that gives the vision tower a localisation signal before the language side
    can route one (one per platform, since the camera geometry differs). With `point`: also
    "point_<platform>" (a score per cube colour on every first-camera visual token) and, with
    the images first, "named_query"/"named_key" (language-query over visual-key scores). With
    `text_first`: "named_pool", the pool that feeds "named" and whose scores point."""
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        heads = {"named": named_head(width)}
        for p in platforms:
            heads[f"cubes_{p}"] = nn.Linear(tokens_per_view * width, 6)
        if point:   # after the others, so they draw the same initial weights either way
            for p in platforms:
                heads[f"point_{p}"] = nn.Linear(width, 3)
            if not text_first:
                heads["named_query"] = nn.Linear(width, POINT_DIM)
                heads["named_key"] = nn.Linear(width, POINT_DIM)
        if text_first:   # last, for the same reason
            heads["named_pool"] = VisualPool(width)
        return nn.ModuleDict(heads)


def pooled_language(feats) -> torch.Tensor:
    """Mean of the valid language tokens [B, D]."""
    valid = feats.language_valid.to(feats.language.dtype)
    return (feats.language * valid[..., None]).sum(1) / valid.sum(1, keepdim=True)


def named_input(heads: nn.ModuleDict, feats) -> torch.Tensor:
    """What the "named" head reads [B, D]: the named pool over every visual token (text
    first) or the mean language token (images first)."""
    if "named_pool" in heads:
        return heads["named_pool"](feats.visual)
    return pooled_language(feats)


def named_prediction(heads: nn.ModuleDict, feats, pooled: torch.Tensor) -> torch.Tensor:
    """The "named" head's normalised target [B, 4]: the target token's own prediction when the
    features carry one (the same modules, already run by the forward), else from `pooled`."""
    target = getattr(feats, "target", None)
    return target if target is not None else heads["named"](pooled)


def named_scores(heads: nn.ModuleDict, vis: torch.Tensor, pooled: torch.Tensor) -> torch.Tensor:
    """Named-cube pointing logits [n, T] over first-camera tokens `vis` [n, T, D]. Text first:
    the named pool's own attention scores, so the pool that feeds "named" is the one taught
    to look at the named cube. Images first: a query from `pooled` (the mean language token,
    [n, D]) against token keys, the look-up the expert's cross-attention has to make."""
    if "named_pool" in heads:
        return heads["named_pool"].scores(vis)
    q = heads["named_query"](pooled)                                    # [n, P]
    k = heads["named_key"](vis)                                         # [n, T, P]
    return (k @ q[:, :, None]).squeeze(2) / math.sqrt(POINT_DIM)


def token_index(uv: torch.Tensor, side: int) -> torch.Tensor:
    """Normalised image coordinates [..., 2] -> the merged visual token that covers them
    (row-major over the side x side grid, as `patch_coords` orders them)."""
    cell = torch.clamp((uv * side).long(), 0, side - 1)
    return cell[..., 1] * side + cell[..., 0]


Norms = dict[str, tuple[np.ndarray, np.ndarray]]   # "named"/"cubes" -> (offset, scale)


def localisation_norms(targets: np.ndarray, cubes: np.ndarray, cubes_mask: np.ndarray) -> Norms:
    """(offset, scale) of the targets: "named" standardises x and y of the named objects
    `targets` [N, 4] (the yaw features are already in [-1, 1]); "cubes" standardises every cube
    coordinate of `cubes` [N, 6] over the rows where that cube exists (`cubes_mask`)."""
    off, scale = np.zeros(4, np.float32), np.ones(4, np.float32)
    c_off, c_scale = np.zeros(6, np.float32), np.ones(6, np.float32)
    if len(targets):
        t = np.asarray(targets, np.float64)
        off[:2], scale[:2] = t[:, :2].mean(0), np.maximum(t[:, :2].std(0), 0.01)
        c, m = np.asarray(cubes, np.float64), np.asarray(cubes_mask, bool)
        for d in range(6):
            if m[:, d].any():
                c_off[d] = c[m[:, d], d].mean()
                c_scale[d] = max(c[m[:, d], d].std(), 0.01)
    return {"named": (off, scale), "cubes": (c_off, c_scale)}


def vlm_target_norms(norms: dict[str, Norms]) -> tuple[tuple, ...]:
    """VlmConfig.target_norms rows (platform, x off, y off, x scale, y scale) from per-platform
    `localisation_norms`' "named" (offset, scale)."""
    rows = []
    for p in sorted(norms):
        off, scale = norms[p]["named"]
        rows.append((p, float(off[0]), float(off[1]), float(scale[0]), float(scale[1])))
    return tuple(rows)


@dataclass
class LocalisationErrors:
    """Per-row results on held-out samples, gathered over batches (`Localisation.errors`)."""

    named: list[float] = field(default_factory=list)       # m, named head's (x, y)
    guess: list[float] = field(default_factory=list)       # m, always the mean position
    cubes: list[float] = field(default_factory=list)       # m, per present cube
    point_named: list[bool] = field(default_factory=list)  # top token is the named cube's
    point_any: list[bool] = field(default_factory=list)    # top token is some cube's

    def summary(self, step: int) -> dict | None:
        if not self.named:
            return None

        def cm(v):
            return round(100 * float(np.median(v)), 2) if v else None

        out = {"step": step, "rows": len(self.named), "named_cm_median": cm(self.named),
               "named_cm_mean": round(100 * float(np.mean(self.named)), 2),
               "cubes_cm_median": cm(self.cubes), "mean_guess_cm": cm(self.guess)}
        if self.point_named:
            # Pointing from the instruction: the top token is the named cube's (binding), or
            # at least some cube's (localisation without binding: 1/3 of those by chance).
            out["named_point_acc"] = round(float(np.mean(self.point_named)), 3)
            out["named_point_on_a_cube"] = round(float(np.mean(self.point_any)), 3)
        return out


class Localisation:
    """The heads, their targets' normalisation per platform and what pointing uses: the
    auxiliary loss of a batch and its held-out errors. A batch is anything with the target
    fields of `forward.Batch` (demonstration samples or `scene_views.AuxBatch`)."""

    def __init__(self, heads: nn.ModuleDict, norms: dict[str, Norms], tokens_per_view: int,
                 point: bool) -> None:
        self.heads, self.norms, self.point = heads, norms, point
        self.tpv = tokens_per_view
        self.side = int(round(math.sqrt(tokens_per_view)))

    def loss(self, batch, feats) -> tuple[torch.Tensor | None, dict[str, float]]:
        """Named-object plus every-cube mean squared error of the normalised targets over
        the valid samples, plus the pointing cross-entropies; (None, {}) when no sample of
        the batch has a target."""
        ok = batch.target_valid
        if ok is None or not bool(ok.any()) or batch.platform not in self.norms:
            return None, {}
        norms = self.norms[batch.platform]
        pooled = named_input(self.heads, feats)
        off, scale = (torch.as_tensor(a) for a in norms["named"])
        named = ((named_prediction(self.heads, feats, pooled) -
                  (batch.target - off) / scale) ** 2).mean(1)
        loss = named[ok].mean()
        m = batch.cubes_mask[ok]
        if bool(m.any()):
            flat = feats.visual[ok, :self.tpv].flatten(1)        # the first camera's tokens
            off, scale = (torch.as_tensor(a) for a in norms["cubes"])
            err = (self.heads[f"cubes_{batch.platform}"](flat) -
                   (batch.cubes[ok] - off) / scale) ** 2
            loss = loss + err[m].mean()
        parts = {"named": float(named[ok].mean().detach())}
        for k, v in self.point_losses(batch, feats, pooled).items():
            loss = loss + v
            parts[k] = float(v.detach())
        return loss, parts

    def point_losses(self, batch, feats, pooled) -> dict[str, torch.Tensor]:
        """Cross-entropy over the first camera's visual tokens of the token showing each cube
        ("point") and the named cube ("named_point"; `named_scores`)."""
        if not self.point:
            return {}
        ok = batch.target_valid
        vis = feats.visual[:, :self.tpv]                               # [B, T, D]
        idx = token_index(batch.cube_uv, self.side)                    # [B, 3]
        seen = batch.cube_uv_mask & ok[:, None]
        out = {}
        if bool(seen.any()):
            scores = self.heads[f"point_{batch.platform}"](vis).transpose(1, 2)   # [B, 3, T]
            out["point"] = F.cross_entropy(scores[seen], idx[seen])
        # the recorded instruction's cube (the prompt may be a paraphrase: "scarlet block"),
        # where the instruction names one and the first camera sees it
        c = batch.named_cube.clamp(min=0)[:, None]
        has = (batch.named_cube >= 0) & seen.gather(1, c).squeeze(1)
        if bool(has.any()):
            out["named_point"] = F.cross_entropy(
                named_scores(self.heads, vis[has], pooled[has]), idx.gather(1, c).squeeze(1)[has])
        return out

    @torch.no_grad()
    def errors(self, batch, feats, into: LocalisationErrors) -> LocalisationErrors:
        """Add the batch's per-row errors (every row is taken as valid: held-out scene views)."""
        off, scale = (torch.as_tensor(a) for a in self.norms[batch.platform]["named"])
        pooled = named_input(self.heads, feats)
        xy = (named_prediction(self.heads, feats, pooled) * scale + off)[:, :2]
        into.named += (xy - batch.target[:, :2]).norm(dim=1).tolist()
        into.guess += (off[:2] - batch.target[:, :2]).norm(dim=1).tolist()
        off, scale = (torch.as_tensor(a) for a in self.norms[batch.platform]["cubes"])
        pred = self.heads[f"cubes_{batch.platform}"](feats.visual[:, :self.tpv].flatten(1))
        err = ((pred * scale + off) - batch.cubes).reshape(-1, 3, 2).norm(dim=2)
        into.cubes += err[batch.cubes_mask.reshape(-1, 3, 2)[..., 0]].tolist()
        if self.point:
            idx = token_index(batch.cube_uv, self.side)                # [B, 3]
            c = batch.named_cube.clamp(min=0)[:, None]
            has = (batch.named_cube >= 0) & batch.cube_uv_mask.gather(1, c).squeeze(1)
            if bool(has.any()):
                top = named_scores(self.heads, feats.visual[has, :self.tpv],
                                   pooled[has]).argmax(1)               # [n]
                into.point_named += (top == idx.gather(1, c).squeeze(1)[has]).tolist()
                into.point_any += ((top[:, None] == idx[has]) &
                                   batch.cube_uv_mask[has]).any(1).tolist()
        return into
