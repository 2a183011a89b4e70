"""The contract every robot platform implements (real hardware or simulation).

Lifecycle (copper-rs style): `__init__(config)` only validates, `start()` acquires the robot
(opens buses, spawns control threads), `stop()` leaves it safe: it holds its last position.
`GatewayNode` serves any `RobotGateway` over Zenoh; platforms never touch the bus.

Safety is part of the contract, not of each platform: `RobotGateway.command` validates and
clamps before the platform's `_apply` sees a setpoint, so no adapter can forget it.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Callable

import numpy as np
from tether_schemas import EmbodimentDescription, EpisodeStatus

from tether_gateway.config import GatewayConfig
from tether_gateway.errors import CommandRejected, NotStartedError


@dataclass(frozen=True)
class JointSample:
    """Measured joint state at one instant (native joint order of the description)."""

    stamp_ns: int
    position: np.ndarray   # rad or m
    velocity: np.ndarray   # rad/s or m/s
    effort: np.ndarray     # N*m or N; may be empty


@dataclass(frozen=True)
class CameraFrame:
    """One rendered/captured RGB frame and the joint positions at that instant."""

    camera: str
    stamp_ns: int
    rgb: np.ndarray               # (height, width, 3) uint8
    joint_position: np.ndarray    # native order; needed for link-attached cameras


FrameSink = Callable[[CameraFrame], None]
StateSink = Callable[[JointSample], None]


class RobotGateway(ABC):
    """One robot: describe it, read its joints, command setpoints, stream camera frames.

    State reaches the node in one of two ways. Polled (default): the node reads `read_state`
    at the control rate on its own clock. Pushed (`pushes_state = True`): the platform's own
    control cycle (a simulator step, a hardware bus cycle) calls `_emit_state` once per tick,
    which publishes every measured sample exactly once and keeps the rate when the host is
    busy, because the cycle that catches up also publishes.
    """

    pushes_state: bool = False

    def __init__(self, config: GatewayConfig) -> None:
        self.config = config
        self._limits_lo: np.ndarray | None = None
        self._limits_hi: np.ndarray | None = None
        self._frame_sink: FrameSink | None = None
        self._state_sink: StateSink | None = None
        self._cmd_lock = threading.Lock()

    # -- implemented by each platform ----------------------------------------------------
    @abstractmethod
    def start(self) -> None:
        """Acquire the robot; afterwards `describe`, `read_state` and `command` work."""

    @abstractmethod
    def stop(self) -> None:
        """Release resources leaving the robot safe: holding its last position. Idempotent."""

    @abstractmethod
    def describe(self) -> EmbodimentDescription:
        """The complete, honest description (joints, limits, arms, cameras, rates)."""

    @abstractmethod
    def read_state(self) -> JointSample:
        """Latest measured joint state; must not block longer than one control period."""

    @abstractmethod
    def _apply(self, position: np.ndarray) -> None:
        """Hold `position` (already validated and clamped) until the next setpoint."""

    # -- shared by every platform --------------------------------------------------------
    def set_frame_sink(self, sink: FrameSink | None) -> None:
        """Where camera frames go (GatewayNode publishes them); called before `start`."""
        self._frame_sink = sink

    def _emit_frame(self, frame: CameraFrame) -> None:
        sink = self._frame_sink
        if sink is not None:
            sink(frame)

    def set_state_sink(self, sink: StateSink | None) -> None:
        """Where pushed state samples go (only used when `pushes_state`)."""
        self._state_sink = sink

    def _emit_state(self, sample: JointSample) -> None:
        sink = self._state_sink
        if sink is not None:
            sink(sample)

    def _set_limits(self, desc: EmbodimentDescription) -> None:
        self._limits_lo = np.array([j.min_position for j in desc.joints], dtype=np.float64)
        self._limits_hi = np.array([j.max_position for j in desc.joints], dtype=np.float64)

    def command(self, position) -> np.ndarray:
        """Validate and clamp one setpoint, then apply it; returns what was applied.

        Raises CommandRejected (nothing applied) on a wrong length or a non-finite value.
        """
        if self._limits_lo is None or self._limits_hi is None:
            raise NotStartedError(type(self).__name__, "command")
        q = np.asarray(position, dtype=np.float64).reshape(-1)
        n = self._limits_lo.shape[0]
        if q.shape[0] != n:
            raise CommandRejected(f"{q.shape[0]} positions, the robot has {n} joints")
        bad = ~np.isfinite(q)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise CommandRejected(f"position[{i}] is {q[i]} (non-finite)")
        clamped = np.clip(q, self._limits_lo, self._limits_hi)
        with self._cmd_lock:
            self._apply(clamped)
        return clamped


class EpisodeControl(ABC):
    """Optional: gateways that can reset a scene (simulation, scripted rigs)."""

    @abstractmethod
    def reset_episode(self, seed: int, task: str) -> EpisodeStatus:
        """Reset the scene; empty `task` keeps the current one. UnknownTaskError if unknown."""

    @abstractmethod
    def episode_status(self) -> EpisodeStatus:
        """Current task, seed, instruction and success predicate."""

