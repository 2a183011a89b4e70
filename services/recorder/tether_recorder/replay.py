"""Replay gateway: a recorded episode played back into the stack as if it were the robot.

`python -m tether_recorder.replay FILE --robot-id R [--listen ...]` serves the recorded
EmbodimentDescription on `describe`, publishes the recorded joint states and camera frames at
their recorded pace (looping), and accepts JointCommand through the shared gateway contract
(validated, clamped to the recorded limits, NaN rejected).

Until the first command the joint state is the recording (open-loop playback: a policy sees
what the robot saw). From the first command on, the joints follow the commanded setpoint as
an ideal first-order servo, because a stack that commands the robot must see its commands
take effect (and hold) or its smoother would fight a recording it cannot move. Camera frames
keep playing from the recording either way. `episode/reset` restarts the playback.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tether_gateway import (
    CameraFrame, EpisodeControl, GatewayConfig, GatewayError, JointSample, NotStartedError,
    RobotGateway,
)
from tether_gateway.config import ConfigError
from tether_schemas import EmbodimentDescription, EpisodeStatus

from tether_recorder.reader import Episode, _decode_jpeg, open_episodes

log = logging.getLogger("tether.replay")


@dataclass(frozen=True)
class ReplayConfig(GatewayConfig):
    path: str = ""
    episode: int = 0            # index of the episode in the file
    loop: bool = True           # start over at the end (otherwise hold the last sample)
    speed: float = 1.0          # playback speed factor
    servo_tau_s: float = 0.02   # time constant of the joints once commanded

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.path:
            raise ConfigError("path: the recording to replay is required")
        if not 0.01 <= self.speed <= 100:
            raise ConfigError(f"speed={self.speed} outside [0.01, 100]")
        if not 0.001 <= self.servo_tau_s <= 1.0:
            raise ConfigError(f"servo_tau_s={self.servo_tau_s} outside [0.001, 1]")
        if self.episode < 0:
            raise ConfigError(f"episode={self.episode} must be >= 0")


def load_episode(path: str, index: int) -> Episode:
    if not Path(path).exists():
        raise GatewayError(f"recording {path} does not exist")
    episodes = open_episodes(path, decode_images=False)
    if not episodes:
        raise GatewayError(f"recording {path} holds no messages")
    if index >= len(episodes):
        raise GatewayError(f"recording {path} has {len(episodes)} episodes, not {index + 1}")
    ep = episodes[index]
    if ep.description is None:
        raise GatewayError(f"recording {path} has no EmbodimentDescription (describe was not "
                           "answered while recording)")
    if ep.time_ns.shape[0] == 0:
        raise GatewayError(f"episode {index} of {path} has no joint states")
    return ep


class ReplayGateway(RobotGateway, EpisodeControl):
    def __init__(self, config: ReplayConfig, episode: Episode | None = None) -> None:
        super().__init__(config)
        self.config: ReplayConfig = config
        self._episode = episode
        self._desc: EmbodimentDescription | None = None
        self._lock = threading.Lock()
        self._t0 = 0.0
        self._resets = 0
        self._target: np.ndarray | None = None   # None: open-loop playback
        self._q = np.zeros(0)
        self._v = np.zeros(0)
        self._last_read = 0.0
        self._stop = threading.Event()
        self._cam_thread: threading.Thread | None = None

    # -- lifecycle -----------------------------------------------------------------------
    def start(self) -> None:
        ep = self._episode or load_episode(self.config.path, self.config.episode)
        self._episode = ep
        desc = EmbodimentDescription()
        desc.CopyFrom(ep.description)
        desc.ClearField("header")   # restamped with this gateway's robot id and session
        self._desc = desc
        self._set_limits(desc)
        self._rel = (ep.time_ns - ep.time_ns[0]) / 1e9
        self._span = max(float(self._rel[-1]), 1e-3)
        self._restart()
        self._stop.clear()
        if self.config.cameras and ep.cameras:
            self._cam_thread = threading.Thread(target=self._camera_loop, name="replay-cams",
                                                daemon=True)
            self._cam_thread.start()
        log.info("replaying episode %d of %s: task %r, %.1f s, %d states, cameras %s",
                 self.config.episode, self.config.path, ep.task, self._span,
                 ep.time_ns.shape[0], sorted(ep.cameras))

    def stop(self) -> None:
        self._stop.set()
        if self._cam_thread is not None:
            self._cam_thread.join(timeout=2.0)
            self._cam_thread = None

    def describe(self) -> EmbodimentDescription:
        if self._desc is None:
            raise NotStartedError("ReplayGateway", "describe")
        return self._desc

    # -- playback ------------------------------------------------------------------------
    def _restart(self) -> None:
        with self._lock:
            self._t0 = time.monotonic()
            self._target = None
            self._q = self._episode.joint_position[0].copy()
            self._v = np.zeros_like(self._q)
            self._last_read = self._t0

    def _playback_time(self, now: float) -> float:
        t = (now - self._t0) * self.config.speed
        return t % self._span if self.config.loop else min(t, self._span)

    def _recorded_index(self, now: float) -> int:
        i = int(np.searchsorted(self._rel, self._playback_time(now), side="right")) - 1
        return max(0, min(i, self._rel.shape[0] - 1))

    def read_state(self) -> JointSample:
        if self._desc is None:
            raise NotStartedError("ReplayGateway", "read_state")
        ep = self._episode
        now = time.monotonic()
        with self._lock:
            if self._target is None:
                i = self._recorded_index(now)
                self._q = ep.joint_position[i].copy()
                self._v = np.nan_to_num(ep.joint_velocity[i])
            else:
                dt = max(now - self._last_read, 0.0)
                alpha = 1.0 - math.exp(-dt / self.config.servo_tau_s)
                q_new = self._q + alpha * (self._target - self._q)
                self._v = (q_new - self._q) / dt if dt > 0 else np.zeros_like(self._q)
                self._q = q_new
            self._last_read = now
            return JointSample(stamp_ns=time.time_ns(), position=self._q.copy(),
                               velocity=self._v.copy(), effort=np.zeros(0))

    def _apply(self, position: np.ndarray) -> None:
        with self._lock:
            if self._target is None:
                log.info("first command: joints now follow the commands (cameras keep "
                         "replaying)")
                self._last_read = time.monotonic()
            self._target = position.copy()

    def _camera_loop(self) -> None:
        ep = self._episode
        events = sorted((int(t), name, k) for name, cam in ep.cameras.items()
                        for k, t in enumerate(cam.time_ns))
        rel = [max((t - int(ep.time_ns[0])) / 1e9, 0.0) for t, _, _ in events]
        pos, lap, t0 = 0, 0, self._t0
        while not self._stop.is_set():
            if self._t0 != t0:            # a reset restarted the playback clock
                pos, lap, t0 = 0, 0, self._t0
            if pos >= len(events):
                if not self.config.loop:
                    return
                pos, lap = 0, lap + 1
            due = t0 + (lap * self._span + rel[pos]) / self.config.speed
            delay = due - time.monotonic()
            if delay > 0:
                self._stop.wait(min(delay, 0.1))   # short waits: notice resets and stop
                continue
            _, name, k = events[pos]
            pos += 1
            if delay < -0.2:
                continue   # behind (busy host): skip rather than burst old frames
            try:
                rgb = _decode_jpeg(ep.cameras[name].jpeg[k])
            except OSError as e:
                log.warning("recorded frame %d of %s does not decode: %s", k, name, e)
                continue
            with self._lock:
                q = self._q.copy()
            self._emit_frame(CameraFrame(camera=name, stamp_ns=time.time_ns(), rgb=rgb,
                                         joint_position=q))

    # -- episode control -----------------------------------------------------------------
    def reset_episode(self, seed: int, task: str) -> EpisodeStatus:
        self._resets += 1
        self._restart()
        log.info("reset: playback restarted (recorded seed %d; requested seed %d ignored)",
                 self._episode.seed, seed)
        return self.episode_status()

    def episode_status(self) -> EpisodeStatus:
        ep = self._episode
        return EpisodeStatus(task=ep.task, instruction=ep.instruction, seed=ep.seed,
                             success=ep.success, episode=self._resets + 1,
                             sim_time=self._playback_time(time.monotonic()))


def main(argv: list[str] | None = None) -> int:
    from tether_bus import TransportConfig, TransportConfigError, add_transport_args
    from tether_gateway import serve, setup_logging

    p = argparse.ArgumentParser(prog="python -m tether_recorder.replay",
                                description="Replay a recorded episode as a robot gateway.")
    p.add_argument("file", help="MCAP recording (tether record)")
    p.add_argument("--robot-id", required=True, help="robot id to serve as (may differ)")
    p.add_argument("--episode", type=int, default=0, help="episode index in the file")
    p.add_argument("--once", action="store_true", help="play once and hold (default: loop)")
    p.add_argument("--speed", type=float, default=1.0, help="playback speed factor")
    p.add_argument("--no-cameras", action="store_true", help="do not publish camera frames")
    p.add_argument("--control-rate", type=float, default=None, metavar="HZ",
                   help="state rate (default: the recorded description's control rate)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: until SIGTERM/SIGINT)")
    add_transport_args(p)
    args = p.parse_args(argv)
    setup_logging()
    try:
        ep = load_episode(args.file, args.episode)
        rate = args.control_rate or ep.description.control_rate_hz or 500.0
        cfg = ReplayConfig(robot_id=args.robot_id, path=args.file, episode=args.episode,
                           loop=not args.once, speed=args.speed, cameras=not args.no_cameras,
                           control_rate_hz=rate)
        transport = TransportConfig.from_args(args)
    except (ConfigError, TransportConfigError, GatewayError) as e:
        log.error("cannot replay: %s", e)
        return 2
    try:
        serve(ReplayGateway(cfg, ep), transport, duration_s=args.duration)
    except GatewayError as e:
        log.error("replay gateway %s failed: %s", cfg.robot_id, e)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
