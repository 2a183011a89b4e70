"""Per-embodiment quantile normalisation: [q01, q99] -> [-1, 1] per canonical dim (MODEL.md
section 2). Gripper dims are exempt from the clip (their extremes are real open/closed)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tether_expert.model.packing import ARM_DIMS, CANONICAL_DIM, GRIPPER_DIMS

# Joint slots at the start of each arm block: codec.layout.JOINTS, not imported from there
# because the codec package loads Pinocchio, which sampling must not need.
JOINT_DIMS = 7

_EPS = 1e-6


class StatsError(ValueError):
    """Normalisation statistics are missing or malformed."""


@dataclass(frozen=True)
class NormStats:
    q01: np.ndarray  # float64 [80]
    q99: np.ndarray  # float64 [80]

    def __post_init__(self) -> None:
        for name in ("q01", "q99"):
            a = np.asarray(getattr(self, name), np.float64)
            if a.shape != (CANONICAL_DIM,) or not np.isfinite(a).all():
                raise StatsError(f"{name} must be 80 finite numbers, got shape {list(a.shape)}")
            object.__setattr__(self, name, a)
        if (self.q99 < self.q01).any():
            raise StatsError("q99 < q01 for some dims")

    @property
    def _scale(self) -> np.ndarray:
        return np.maximum(self.q99 - self.q01, _EPS) / 2.0

    def normalize(self, x: np.ndarray, *, clip: bool = True) -> np.ndarray:
        y = (np.asarray(x, np.float64) - self.q01) / self._scale - 1.0
        if clip:
            y = clip_normalized(y)
        return y.astype(np.float32)

    def unnormalize(self, y: np.ndarray) -> np.ndarray:
        return ((np.asarray(y, np.float64) + 1.0) * self._scale + self.q01).astype(np.float32)

    def to_json(self) -> dict:
        return {"q01": self.q01.tolist(), "q99": self.q99.tolist()}

    @classmethod
    def identity(cls) -> "NormStats":
        """q01 = -1, q99 = 1: normalised == canonical (for untrained checkpoints)."""
        return cls(-np.ones(CANONICAL_DIM), np.ones(CANONICAL_DIM))

    @classmethod
    def from_data(cls, x: np.ndarray) -> "NormStats":
        x = np.asarray(x, np.float64).reshape(-1, CANONICAL_DIM)
        return cls(np.quantile(x, 0.01, axis=0), np.quantile(x, 0.99, axis=0))


def relative_dims(action_mask: np.ndarray, state_mask: np.ndarray) -> np.ndarray:
    """bool [80]: the joint slots (0-6 of each arm block) that both the action and the state
    populate. An expert with `relative_joints` models these as action - state (normalised)."""
    joints = np.zeros(CANONICAL_DIM, bool)
    for b in range(CANONICAL_DIM // ARM_DIMS):
        joints[b * ARM_DIMS:b * ARM_DIMS + JOINT_DIMS] = True
    return joints & np.asarray(action_mask, bool) & np.asarray(state_mask, bool)


def clip_normalized(y: np.ndarray) -> np.ndarray:
    g = np.zeros(CANONICAL_DIM, bool)
    g[list(GRIPPER_DIMS)] = True
    return np.where(g, y, np.clip(y, -1.0, 1.0))


def save_stats(path: Path, stats: dict[str, NormStats]) -> None:
    path.write_text(json.dumps({"version": 1, "embodiments": {k: v.to_json() for k, v in
                                                              sorted(stats.items())}}, indent=1))


def load_stats(path: Path) -> dict[str, NormStats]:
    data = json.loads(Path(path).read_text())
    if set(data) != {"version", "embodiments"} or data["version"] != 1:
        raise StatsError(f"{path}: expected keys version=1, embodiments; got {sorted(data)}")
    out = {}
    for name, s in data["embodiments"].items():
        if set(s) != {"q01", "q99"}:
            raise StatsError(f"{path}: embodiment {name!r} needs exactly q01, q99; got {sorted(s)}")
        out[name] = NormStats(np.array(s["q01"]), np.array(s["q99"]))
    return out
