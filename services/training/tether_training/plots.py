"""Training plots: `loss.png` (`write_loss_plot`), written next to every checkpoint."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _running_mean(v: np.ndarray, w: int) -> np.ndarray:
    """Mean of the finite values in each window of w (NaN marks a step without a value)."""
    ok = np.isfinite(v)
    return np.convolve(np.where(ok, v, 0), np.ones(w), "valid") / np.maximum(
        np.convolve(ok, np.ones(w), "valid"), 1)


def write_loss_plot(losses: list[float], path: Path, aux: list[float] | None = None,
                    aux_weight: float = 0.0, validation: list[dict] | None = None) -> None:
    """Total loss per step and its running mean; with auxiliary losses, also the running means
    of the flow-matching part (total - aux_weight * aux) and of the auxiliary loss. With
    `validation` (`validation.EpisodeValidation` rows), the flow-matching loss on held-out
    recordings and on training samples with the same fixed draws, as points."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    total = np.asarray(losses, float)
    x = np.arange(1, len(total) + 1)
    w = max(5, len(total) // 50)
    a = np.asarray(aux if aux is not None else [], float)
    has_aux = len(a) == len(total) and np.isfinite(a).sum() >= 10
    ax.plot(x, total, lw=0.6, alpha=0.4, label="total, per step")
    if len(total) >= 10:
        ax.plot(x[w - 1:], _running_mean(total, w), lw=1.5, label=f"total (mean of {w})")
    if has_aux:
        flow = total - aux_weight * np.where(np.isfinite(a), a, 0.0)
        ax.plot(x[w - 1:], _running_mean(flow, w), lw=1.2, label="flow matching")
        ax.plot(x[w - 1:], _running_mean(a, w), lw=1.2, label="auxiliary localisation")
    if validation:
        vx = [r["step"] for r in validation]
        ax.plot(vx, [r["val_loss"] for r in validation], "o-", ms=3, lw=1.0,
                label="flow matching, held-out recordings")
        ax.plot(vx, [r["train_loss"] for r in validation], "s--", ms=3, lw=1.0,
                label="flow matching, training samples (same draws)")
    ax.set_xlabel("step")
    ax.set_ylabel(f"loss (flow + {aux_weight:g} x auxiliary)" if has_aux
                  else "masked flow-matching loss")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
