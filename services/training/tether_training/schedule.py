"""The learning-rate schedule of `tether train`: linear warm-up, then cosine decay.

The decay is laid out over `--steps`. With `--anneal-by-clock` it also follows the wall clock:
its progress is the larger of the steps done and the time used of what `--max-minutes` leaves
after the warm-up, so a run the clock stops still ends at `min_lr_ratio`.

Why: the same recipe's step time varies about 2x between these VMs (and more with anything
running beside it), and a run cut short by `--max-minutes` used to stop at a high learning
rate (session 23's ALOHA run: 965 of 1300 steps, at a third of the peak).
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from tether_training.train import TrainConfig


def warmup_steps(cfg: TrainConfig) -> int:
    return min(cfg.warmup_steps, max(cfg.steps - 1, 0))


def lr_factor(step: int, cfg: TrainConfig, clock_progress: float = 0.0) -> float:
    """Linear warm-up to 1, then cosine to min_lr_ratio at the last step, or earlier where
    `clock_progress` (the decay's share of the time budget used, in [0, 1]) is ahead."""
    w = warmup_steps(cfg)
    if step < w:
        return (step + 1) / w
    p = max((step - w) / max(cfg.steps - w, 1), min(max(clock_progress, 0.0), 1.0))
    return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * p))


class DecayClock:
    """The decay's progress by the wall clock for `--anneal-by-clock`; always 0 without it.

    `start` is called when the first step begins (loading the data does not count against
    the budget, as it does not for `--max-minutes`); the decay's share of the budget begins
    when the warm-up ends.
    """

    def __init__(self, cfg: TrainConfig, now=time.monotonic) -> None:
        self._budget_s = 60.0 * cfg.max_minutes if cfg.anneal_by_clock else 0.0
        self._warmup = warmup_steps(cfg)
        self._now = now
        self._t0: float | None = None
        self._t_warm: float | None = None

    def start(self, t0: float | None = None) -> None:
        self._t0 = self._now() if t0 is None else t0

    def progress(self, step: int) -> float:
        if not self._budget_s or self._t0 is None or step < self._warmup:
            return 0.0
        now = self._now()
        if self._t_warm is None:
            self._t_warm = now
        left = self._t0 + self._budget_s - self._t_warm
        if left <= 0:
            return 1.0
        return min(max((now - self._t_warm) / left, 0.0), 1.0)


# The step time for the --max-minutes check is measured between these steps: the first few
# are slow (allocation, the first scene validation); the mean over the 30 after them is fair.
BUDGET_CHECK_STEPS = (10, 40)


def budget_warning(cfg: TrainConfig, done: int, elapsed_s: float, step_s: float) -> str | None:
    """What to say when --max-minutes will stop the run before its schedule ends, else None.
    With --anneal-by-clock the schedule ends with the clock, so it is a note on the steps."""
    if not cfg.max_minutes or step_s <= 0:
        return None
    fits = done + int(max(60 * cfg.max_minutes - elapsed_s, 0) / step_s)
    if fits >= cfg.steps:
        return None
    if cfg.anneal_by_clock:
        return (f"at {step_s:.2f} s/step, --max-minutes {cfg.max_minutes:g} holds about {fits} "
                f"of {cfg.steps} steps; --anneal-by-clock decays the learning rate by the clock")
    return (f"at {step_s:.2f} s/step, --max-minutes {cfg.max_minutes:g} holds about {fits} of "
            f"{cfg.steps} steps: the learning rate will still be {lr_factor(fits, cfg):.0%} "
            f"of its peak when the clock stops the run (--steps {fits} would decay it fully, "
            f"or --anneal-by-clock)")
