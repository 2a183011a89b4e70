"""The learning-rate schedule of `tether train` (schedule.py): by step, and by the clock."""

from __future__ import annotations

import pytest


def _cfg(**kw):
    from tether_training.train import TrainConfig

    return TrainConfig(**{"episodes": ("x",), "out": "y", **kw})


def test_budget_warning_says_when_the_clock_cuts_the_schedule_short() -> None:
    """`tether train --max-minutes`: measured early, a step time at which the limit stops the
    run before its cosine schedule ends is reported with the steps that fit and the learning
    rate left then; a step time that fits, or no limit, says nothing."""
    from tether_training.schedule import budget_warning

    cfg = _cfg(steps=2800, warmup_steps=150, max_minutes=80)
    msg = budget_warning(cfg, done=40, elapsed_s=180.0, step_s=3.75)
    # 40 + (4800 - 180) / 3.75 = 1272 steps; the cosine is then at 66 % of the peak
    assert msg is not None and "about 1272 of 2800 steps" in msg and "66%" in msg, msg
    assert "--steps 1272" in msg
    assert budget_warning(cfg, done=40, elapsed_s=180.0, step_s=1.5) is None
    assert budget_warning(_cfg(steps=2800), 40, 180.0, 3.75) is None
    clocked = budget_warning(_cfg(steps=2800, warmup_steps=150, max_minutes=80,
                                  anneal_by_clock=True), done=40, elapsed_s=180.0, step_s=3.75)
    assert clocked is not None and "about 1272 of 2800" in clocked and "by the clock" in clocked


def test_decay_clock_takes_the_cosine_to_its_floor_when_the_budget_ends() -> None:
    """Progress is 0 through the warm-up, then the share of the budget left after it: with
    1000 steps that would need 100 min in a 10 min budget, the rate is at the floor when the
    clock runs out, where by steps alone it would still be near the peak."""
    from tether_training.schedule import DecayClock, lr_factor

    cfg = _cfg(steps=1000, warmup_steps=10, max_minutes=10, anneal_by_clock=True,
               min_lr_ratio=0.1)
    t = [100.0]
    clock = DecayClock(cfg, now=lambda: t[0])
    assert clock.progress(20) == 0.0            # not started: data loading is not counted
    clock.start()
    t[0] += 30.0                                # the warm-up took 30 s
    assert clock.progress(5) == 0.0 and lr_factor(5, cfg, clock.progress(5)) == pytest.approx(0.6)
    assert clock.progress(10) == 0.0            # the decay starts here, 570 s left
    t[0] += 285.0
    assert clock.progress(11) == pytest.approx(0.5)
    assert lr_factor(11, cfg, clock.progress(11)) == pytest.approx(0.55)
    t[0] += 285.0
    assert lr_factor(60, cfg, clock.progress(60)) == pytest.approx(0.1)
    assert lr_factor(60, cfg) > 0.99           # by steps alone
    t[0] += 100.0
    assert clock.progress(61) == 1.0            # clamped past the budget
    # steps ahead of the clock still lead; without the flag the clock never moves it
    assert lr_factor(999, cfg, 0.2) == pytest.approx(0.1, abs=1e-4)
    plain = DecayClock(_cfg(steps=1000, warmup_steps=10, max_minutes=10), now=lambda: t[0])
    plain.start()
    t[0] += 1e4
    assert plain.progress(500) == 0.0
