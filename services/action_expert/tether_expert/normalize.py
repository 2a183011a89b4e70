"""Per-embodiment quantile normalisation: [q01, q99] -> [-1, 1] per canonical dim (MODEL.md
section 2). Gripper dims are exempt from the clip (their extremes are real open/closed).

States and actions share a dim's quantiles where the dim means the same in both (joints and
grippers, both absolute). The end-effector slots do not: a state holds the absolute pose in the
base frame, an "ee"-mode action a camera-frame delta from it (MODEL.md section 3), so such a
policy carries separate action quantiles (`action_q01`, `action_q99`)."""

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
    q01: np.ndarray  # float64 [80]: states, and actions where action_q01 is None
    q99: np.ndarray  # float64 [80]
    action_q01: np.ndarray | None = None  # float64 [80]: actions' own quantiles (ee mode)
    action_q99: np.ndarray | None = None

    def __post_init__(self) -> None:
        if (self.action_q01 is None) != (self.action_q99 is None):
            raise StatsError("action_q01 and action_q99 come together or not at all")
        names = ("q01", "q99") + (("action_q01", "action_q99") if self.action_q01 is not None
                                  else ())
        for name in names:
            a = np.asarray(getattr(self, name), np.float64)
            if a.shape != (CANONICAL_DIM,) or not np.isfinite(a).all():
                raise StatsError(f"{name} must be 80 finite numbers, got shape {list(a.shape)}")
            object.__setattr__(self, name, a)
        if (self.q99 < self.q01).any():
            raise StatsError("q99 < q01 for some dims")
        if self.action_q01 is not None and (self.action_q99 < self.action_q01).any():
            raise StatsError("action_q99 < action_q01 for some dims")

    @property
    def separate_actions(self) -> bool:
        return self.action_q01 is not None

    @staticmethod
    def _norm(x, lo, hi, clip: bool) -> np.ndarray:
        y = (np.asarray(x, np.float64) - lo) / (np.maximum(hi - lo, _EPS) / 2.0) - 1.0
        if clip:
            y = clip_normalized(y)
        return y.astype(np.float32)

    @staticmethod
    def _unnorm(y, lo, hi) -> np.ndarray:
        return ((np.asarray(y, np.float64) + 1.0) * (np.maximum(hi - lo, _EPS) / 2.0) + lo
                ).astype(np.float32)

    def action_range(self) -> tuple[np.ndarray, np.ndarray]:
        """(q01, q99) the actions are normalised with."""
        return (self.q01, self.q99) if self.action_q01 is None else \
            (self.action_q01, self.action_q99)

    def normalize(self, x: np.ndarray, *, clip: bool = True) -> np.ndarray:
        """A state (or anything in the state's units) -> normalised."""
        return self._norm(x, self.q01, self.q99, clip)

    def unnormalize(self, y: np.ndarray) -> np.ndarray:
        return self._unnorm(y, self.q01, self.q99)

    def normalize_action(self, x: np.ndarray, *, clip: bool = True) -> np.ndarray:
        """An action row (or chunk) -> normalised, with the action quantiles where separate."""
        return self._norm(x, *self.action_range(), clip)

    def unnormalize_action(self, y: np.ndarray) -> np.ndarray:
        return self._unnorm(y, *self.action_range())

    def to_json(self) -> dict:
        out = {"q01": self.q01.tolist(), "q99": self.q99.tolist()}
        if self.action_q01 is not None:
            out |= {"action_q01": self.action_q01.tolist(), "action_q99": self.action_q99.tolist()}
        return out

    @classmethod
    def identity(cls) -> "NormStats":
        """q01 = -1, q99 = 1: normalised == canonical (for untrained checkpoints)."""
        return cls(-np.ones(CANONICAL_DIM), np.ones(CANONICAL_DIM))

    @classmethod
    def from_data(cls, x: np.ndarray) -> "NormStats":
        x = np.asarray(x, np.float64).reshape(-1, CANONICAL_DIM)
        return cls(np.quantile(x, 0.01, axis=0), np.quantile(x, 0.99, axis=0))


def _joint_slots() -> np.ndarray:
    """bool [80]: slots 0-6 of each arm block."""
    joints = np.zeros(CANONICAL_DIM, bool)
    for b in range(CANONICAL_DIM // ARM_DIMS):
        joints[b * ARM_DIMS:b * ARM_DIMS + JOINT_DIMS] = True
    return joints


def relative_dims(action_mask: np.ndarray, state_mask: np.ndarray) -> np.ndarray:
    """bool [80]: the joint slots (0-6 of each arm block) that both the action and the state
    populate. An expert with `relative_joints` models these as action - state (normalised)."""
    return _joint_slots() & np.asarray(action_mask, bool) & np.asarray(state_mask, bool)


def shared_dims() -> np.ndarray:
    """bool [80]: the dims a state and an action mean alike (joint and gripper slots, both
    absolute), whose quantiles must stay shared (relative joints subtract one from the other)."""
    m = _joint_slots()
    m[list(GRIPPER_DIMS)] = True
    return m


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
        if set(s) not in ({"q01", "q99"}, {"q01", "q99", "action_q01", "action_q99"}):
            raise StatsError(f"{path}: embodiment {name!r} needs q01, q99 (and optionally "
                             f"action_q01, action_q99); got {sorted(s)}")
        act = [np.array(s[k]) if k in s else None for k in ("action_q01", "action_q99")]
        try:
            out[name] = NormStats(np.array(s["q01"]), np.array(s["q99"]), *act)
        except StatsError as e:
            raise StatsError(f"{path}: embodiment {name!r}: {e}") from None
    return out
