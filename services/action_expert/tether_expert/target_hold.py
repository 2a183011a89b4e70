"""Target hold (`ServiceConfig.target_hold_chunks`): per robot and episode, the action expert
serves the target its VLM located in the episode's first chunks, before the hands came near
the object, for the rest of the episode.

Why. The expert was trained with the named object's initial pose as its target, the same
value for the whole episode (`tether train --target-input`: the recorded pose plus noise).
The VLM's target head was trained on the demonstrations' frames, where a hand near the cube is
always right over it, so the hand is as good a cue to the cube's place as the cube itself. In
closed loop a hand that comes down a few centimetres beside the cube pulls the estimate
towards itself, and the anchored reach (`tether_expert.anchor`) follows the estimate: a loop
that drifted the served target 2-5 cm towards the hand and closed the gripper 4-7 cm beside the
cube in most failures of session 42 (the estimate was within a centimetre before the hand came
down). A yaw read from a crop the hand covers degrades the same way. Holding the first
estimates breaks the loop and gives the expert what it was trained on.

An episode, for one robot (`header.robot_id`), starts with its first request, when its policy
step goes back (a new smoother session), when its episode counter changes
(`InferenceRequest.episode`: the smoother counts the episode resets it re-anchors at, across
which the step goes on) or when its prompt or platform changes. The first
`chunks` requests of an episode get the encoder's own estimate; from then on the encoder is
sent their per-component median (`VlmEncodeRequest.held_target`), which it serves and embeds
as the target token. The cost: an object that is moved during an episode, by hand or by a
knock, is not followed until the next episode starts.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger("tether.expert")


@dataclass
class _Episode:
    key: bytes                     # the episode counter, platform and prompt it started with
    step: int                      # its latest request's policy step
    estimates: list[np.ndarray] = field(default_factory=list)
    held: np.ndarray | None = None


class TargetHold:
    """Per robot: which target to serve. `chunks` = 0 turns it off (every request gets the
    encoder's own estimate). Thread-safe; remembers at most `robots` robots (least recently
    seen dropped)."""

    def __init__(self, chunks: int, robots: int = 64) -> None:
        if chunks < 0:
            raise ValueError(f"target hold chunks {chunks}: must be >= 0 (0 = off)")
        self.chunks = chunks
        self._robots = robots
        self._episodes: OrderedDict[str, _Episode] = OrderedDict()
        self._lock = threading.Lock()

    def target_for(self, robot: str, step: int, key: bytes) -> np.ndarray | None:
        """The target [4] to send with this request, or None: the encoder's own estimate is
        wanted (hand it to `observe`). `key`: the request's episode counter, platform and
        prompt, serialised: a different one starts a new episode."""
        if self.chunks == 0:
            return None
        with self._lock:
            ep = self._episodes.get(robot)
            if ep is None or step < ep.step or key != ep.key:
                ep = _Episode(key=key, step=step)
                self._episodes[robot] = ep
            ep.step = step
            self._episodes.move_to_end(robot)
            while len(self._episodes) > self._robots:
                self._episodes.popitem(last=False)
            return None if ep.held is None else ep.held.copy()

    def observe(self, robot: str, target: np.ndarray) -> None:
        """The encoder's own estimate [4] for `robot`'s latest request; the `chunks`-th of an
        episode fixes the held target."""
        with self._lock:
            ep = self._episodes.get(robot)
            if ep is None or ep.held is not None:
                return
            ep.estimates.append(np.asarray(target, np.float32).reshape(-1).copy())
            if len(ep.estimates) >= self.chunks:
                ep.held = np.median(np.stack(ep.estimates), axis=0).astype(np.float32)
                log.info("robot %s: target held at x %.3f y %.3f m (median of the episode's "
                         "first %d) from step %d", robot, ep.held[0], ep.held[1], self.chunks,
                         ep.step)

    def held(self, robot: str) -> np.ndarray | None:
        """`robot`'s held target, once fixed (diagnostics and tests)."""
        with self._lock:
            ep = self._episodes.get(robot)
            return None if ep is None or ep.held is None else ep.held.copy()
