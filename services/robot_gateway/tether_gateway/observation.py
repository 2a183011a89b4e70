"""Robot-side observation assembly in Python: the latest JointState and camera frame of every
described camera, packed into an InferenceRequest.

The Rust smoother does the same for deployment; this mirror serves Python clients of the
policy (benchmarks, evaluation tools, notebooks) so that they send exactly what a robot sends.
"""

from __future__ import annotations

import threading
import time

from tether_bus import Bus, QueryTimeout
from tether_schemas import (
    EmbodimentDescription, Image, InferenceRequest, JointState, PromptFields,
)


class ObservationTimeout(TimeoutError):
    """The gateway did not provide a complete observation in time."""


class ObservationCollector:
    """Subscribes to a robot's state and cameras; `request()` snapshots the newest of each."""

    def __init__(self, bus: Bus, robot_id: str) -> None:
        self.bus = bus
        self.robot_id = robot_id
        self.desc: EmbodimentDescription | None = None
        self._state: JointState | None = None
        self._frames: dict[str, Image] = {}
        self._lock = threading.Lock()

    def start(self, timeout_s: float = 20.0) -> EmbodimentDescription:
        """Query describe (retrying while routes settle) and subscribe to state and cameras."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.desc = self.bus.query("describe", None, EmbodimentDescription,
                                           timeout_s=2.0, robot=self.robot_id)
                break
            except QueryTimeout:
                if time.monotonic() > deadline:
                    raise ObservationTimeout(
                        f"no describe reply from robot {self.robot_id!r} in {timeout_s} s")
        self.bus.subscribe("state", JointState, self._on_state, robot=self.robot_id)
        for cam in self.desc.cameras:
            self.bus.subscribe("camera", Image, self._on_frame, robot=self.robot_id,
                               camera=cam.name)
        return self.desc

    def _on_state(self, msg: JointState) -> None:
        with self._lock:
            self._state = msg

    def _on_frame(self, msg: Image) -> None:
        with self._lock:
            self._frames[msg.camera] = msg

    def wait_complete(self, timeout_s: float = 10.0) -> None:
        assert self.desc is not None, "start() first"
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                missing = [c.name for c in self.desc.cameras if c.name not in self._frames]
                if self._state is not None and not missing:
                    return
            time.sleep(0.02)
        raise ObservationTimeout(f"robot {self.robot_id!r}: no state or frames from "
                                 f"{missing} within {timeout_s} s")

    def request(self, *, step: int, instruction: str, timeout_ms: int = 5000,
                trace_id: str = "") -> InferenceRequest:
        """An InferenceRequest from the newest state and frames (RTC fields left empty)."""
        assert self.desc is not None, "start() first"
        with self._lock:
            state, frames = self._state, dict(self._frames)
        if state is None:
            raise ObservationTimeout(f"robot {self.robot_id!r}: no JointState yet")
        req = InferenceRequest(embodiment=self.desc, step=step, timeout_ms=timeout_ms)
        req.observation.state.CopyFrom(state)
        for cam in self.desc.cameras:
            if cam.name in frames:
                req.observation.images.append(frames[cam.name])
        req.prompt.CopyFrom(PromptFields(
            embodiment=self.desc.platform, instruction=instruction,
            fps=int(round(self.desc.policy_rate_hz)),
            camera_view_direction=self.desc.cameras[0].view_direction if self.desc.cameras
            else ""))
        req.header.robot_id = self.robot_id
        req.header.trace_id = trace_id
        return req
