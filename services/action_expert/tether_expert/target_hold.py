"""Holding the VLM's target while the hand covers it (`ServiceConfig.target_hold_m`).

The VLM encoder locates the named object in every observation. With the hand far from the
object its estimate is steady; with the open hand a few centimetres from it, the arm and the
fingers cover the object in the front and wrist views and the estimate jumps from chunk to
chunk. In session 19's evaluations the served target's error was a median 1.6 cm (90th
percentile 1.9 cm) with the hand 20-60 cm away, and a 90th percentile of 4-6 cm within 6 cm
of the object and below 5 cm of height. An expert with anchored translation
(`tether_expert.anchor`) moves the hand to wherever the latest target says, so the hand
chased the jumps above the cube and did not descend.

`TargetHold` keeps, per robot, the coordinate-wise median of the last `window` targets that
were estimated while no open hand was within `radius_m` (horizontally) of the held target,
and serves that. Far from the object it is a short median filter; near it the target is
held. With every gripper closed (carrying) the fresh estimate goes through untouched: the
expert was trained to read no more than a coarse location then, and the object moves with
the hand. A step lower than the robot's last one, or a new instruction, starts a new episode
and forgets what was held.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from tether_expert.anchor import EE_POS, gripper_open
from tether_expert.model.packing import ARM_DIMS


@dataclass
class _Episode:
    instruction: str
    step: int
    far: deque = field(default_factory=deque)     # recent targets taken with the hand away


class TargetHold:
    """Cheap to construct; `apply` per request (callers serialise: the service's lock)."""

    def __init__(self, radius_m: float, window: int = 5) -> None:
        if not (np.isfinite(radius_m) and radius_m > 0):
            raise ValueError(f"target hold radius {radius_m} m: must be > 0")
        if window < 1:
            raise ValueError(f"target hold window {window}: must be >= 1")
        self.radius_m, self.window = float(radius_m), int(window)
        self._episodes: dict[str, _Episode] = {}
        self.held = 0         # requests served a held target instead of the fresh one

    def apply(self, robot: str, step: int, instruction: str, target: np.ndarray | None,
              state: np.ndarray, state_norm: np.ndarray, blocks) -> np.ndarray | None:
        """The target to sample with. state: canonical [80] (base-frame hand position at
        slots 7-9 of each arm block), state_norm: the same normalised (the gripper test,
        as in `tether_expert.anchor`), blocks: the arm blocks in use."""
        if target is None:
            return None
        target = np.asarray(target, np.float64).reshape(-1)
        if not np.isfinite(target).all():
            return target.astype(np.float32)    # sampling rejects it; never held
        ep = self._episodes.get(robot)
        if ep is None or step < ep.step or instruction != ep.instruction:
            ep = self._episodes[robot] = _Episode(instruction, step, deque(maxlen=self.window))
        ep.step = step
        hands = [np.asarray(state, np.float64)[b * ARM_DIMS + EE_POS.start:
                                                b * ARM_DIMS + EE_POS.start + 2]
                 for b in blocks if gripper_open(state_norm, b)]
        if not hands:
            return target.astype(np.float32)
        held = np.median(np.stack(ep.far), axis=0) if ep.far else None
        if held is not None and min(np.linalg.norm(h - held[:2]) for h in hands) < self.radius_m:
            self.held += 1
            return held.astype(np.float32)
        ep.far.append(target)
        return np.median(np.stack(ep.far), axis=0).astype(np.float32)
