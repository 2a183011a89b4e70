"""MujocoGateway: the RobotGateway contract over a MuJoCo scene, in real time.

Threads: physics steps at the model's 500 Hz paced to the wall clock; the render thread wakes at
the camera rate, copies qpos under the lock (microseconds) and renders from its own MjData, so a
20 ms render never delays a physics step. State reads and commands swap whole arrays, so the
control path never waits for rendering either.
"""

from __future__ import annotations

import logging
import threading
import time

import mujoco
import numpy as np
from tether_gateway import (
    CameraFrame, ConfigError, EpisodeControl, JointSample, NotStartedError, RobotGateway,
    UnknownTaskError,
)
from tether_schemas import EmbodimentDescription, EpisodeStatus

from tether_sim.config import SimConfig
from tether_sim.embodiment import SimScene, describe_scene

log = logging.getLogger("tether.sim")
MAX_LAG_S = 0.05   # physics further behind the wall clock than this drops the backlog


def build_scene(embodiment: str) -> SimScene:
    if embodiment == "aloha":
        from tether_sim import aloha
        return aloha.build()
    if embodiment == "ur5e":
        from tether_sim import ur5e
        return ur5e.build()
    raise ConfigError(f"unknown embodiment {embodiment!r}")


def hidden_sites_option() -> mujoco.MjvOption:
    """Scene option for camera images: no debug sites (robosuite's grip-site markers)."""
    opt = mujoco.MjvOption()
    opt.sitegroup[:] = 0
    return opt


def disable_fancy_flags(scene: mujoco.MjvScene) -> None:
    for f in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
              mujoco.mjtRndFlag.mjRND_SKYBOX):
        scene.flags[f] = False


class MujocoGateway(RobotGateway, EpisodeControl):
    # One state per physics step, published from the physics thread (see RobotGateway).
    pushes_state = True

    def __init__(self, config: SimConfig) -> None:
        if not isinstance(config, SimConfig):
            raise ConfigError(f"MujocoGateway needs a SimConfig, not {type(config).__name__}")
        super().__init__(config)
        self.config: SimConfig = config
        self._scene: SimScene | None = None
        self._lock = threading.Lock()        # guards self._data
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._sample: JointSample | None = None
        self._ctrl: np.ndarray | None = None
        self._task = ""
        self._seed = 0
        self._episode = 0
        self.slips = 0                       # times physics fell behind by > MAX_LAG_S
        self.render_ms: list[float] = []     # render time per frame, recent ticks

    # -- lifecycle -----------------------------------------------------------------------
    def start(self) -> None:
        if self._scene is not None:
            return
        cfg = self.config
        t0 = time.perf_counter()
        scene = build_scene(cfg.embodiment)
        self._scene = scene
        self._model = scene.model
        # One physics step per control tick: each step publishes one JointState.
        self._model.opt.timestep = 1.0 / cfg.control_rate_hz
        self._data = mujoco.MjData(scene.model)
        self._desc = describe_scene(scene, width=cfg.image_width, height=cfg.image_height,
                                    camera_rate_hz=cfg.camera_rate_hz,
                                    control_rate_hz=cfg.control_rate_hz,
                                    policy_rate_hz=cfg.policy_rate_hz, with_cameras=cfg.cameras)
        self._set_limits(self._desc)
        self._reset_locked(cfg.seed, cfg.task or scene.default_task)
        self._stop.clear()
        self._threads = [threading.Thread(target=self._physics_loop, name="physics", daemon=True)]
        if cfg.cameras:
            self._threads.append(threading.Thread(target=self._render_loop, name="render",
                                                  daemon=True))
        for t in self._threads:
            t.start()
        log.info("%s scene built in %.0f ms: nq=%d nu=%d, task %s seed %d", cfg.embodiment,
                 1e3 * (time.perf_counter() - t0), self._model.nq, self._model.nu, self._task,
                 self._seed)

    def stop(self) -> None:
        if self._scene is None:
            return
        sample = self._sample
        if sample is not None:
            # Safe state = hold where the robot is now, not where the last command pointed.
            self._apply(np.clip(sample.position, self._scene.lower, self._scene.upper))
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        self._scene = None
        render = f"{np.median(self.render_ms):.1f} ms" if self.render_ms else "n/a"
        log.info("simulation stopped: %d real-time slips, median render %s per frame",
                 self.slips, render)

    # -- contract ------------------------------------------------------------------------
    def describe(self) -> EmbodimentDescription:
        if self._scene is None:
            raise NotStartedError("MujocoGateway", "describe")
        out = EmbodimentDescription()
        out.CopyFrom(self._desc)
        return out

    def read_state(self) -> JointSample:
        sample = self._sample
        if sample is None:
            raise NotStartedError("MujocoGateway", "read_state")
        return sample

    def _apply(self, position: np.ndarray) -> None:
        self._ctrl = self._scene.ctrl_for(position)   # swapped whole; read once per step

    # -- episodes ------------------------------------------------------------------------
    def reset_episode(self, seed: int, task: str) -> EpisodeStatus:
        if self._scene is None:
            raise NotStartedError("MujocoGateway", "reset_episode")
        return self._reset_locked(seed, task or self._task)

    def episode_status(self) -> EpisodeStatus:
        if self._scene is None:
            raise NotStartedError("MujocoGateway", "episode_status")
        with self._lock:
            return self._status_held()

    def _status_held(self) -> EpisodeStatus:
        """The episode's status; the caller holds the physics lock."""
        t = self._scene.tasks[self._task]
        return EpisodeStatus(task=self._task, instruction=t.instruction(), seed=self._seed,
                             success=t.success(self._model, self._data),
                             sim_time=float(self._data.time), episode=self._episode,
                             objects=t.objects(self._model, self._data))

    def _reset_locked(self, seed: int, task: str) -> EpisodeStatus:
        """Reset the scene and return its status as placed: the status is built under the same
        lock, so the physics thread cannot step the objects in between."""
        scene = self._scene
        if task not in scene.tasks:
            raise UnknownTaskError(task, sorted(scene.tasks))
        m, d = self._model, self._data
        with self._lock:
            mujoco.mj_resetData(m, d)
            scene.set_joints(d, scene.home)
            scene.tasks[task].reset(m, d, np.random.default_rng(seed))
            mujoco.mj_forward(m, d)
            self._ctrl = d.ctrl.copy()
            self._snapshot()
            self._task, self._seed = task, seed
            self._episode += 1
            status = self._status_held()
        log.info("episode %d: task %s seed %d: %s", self._episode, task, seed,
                 scene.tasks[task].instruction())
        return status

    # -- threads -------------------------------------------------------------------------
    def _snapshot(self) -> None:
        s, d = self._scene, self._data
        self._sample = JointSample(stamp_ns=time.time_ns(), position=d.qpos[s.qpos_adr].copy(),
                                   velocity=d.qvel[s.dof_adr].copy(),
                                   effort=d.actuator_force[s.effort_act].copy())

    def _physics_loop(self) -> None:
        m, d = self._model, self._data
        dt = m.opt.timestep
        warned = np.zeros(len(d.warning), dtype=int)
        next_t = time.perf_counter()
        steps = 0
        while not self._stop.is_set():
            with self._lock:
                d.ctrl[:] = self._ctrl
                mujoco.mj_step(m, d)
                self._snapshot()
            try:
                self._emit_state(self._sample)
            except Exception:  # a publishing failure must not stop the simulated robot
                log.exception("state sink failed at t=%.3f s", d.time)
            steps += 1
            if steps % 500 == 0:
                counts = np.array([w.number for w in d.warning])
                if (counts > warned).any():
                    names = [mujoco.mjtWarning(i).name for i in np.flatnonzero(counts > warned)]
                    log.warning("MuJoCo warnings at t=%.2f s: %s", d.time, names)
                    warned = counts
            next_t += dt
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            elif delay < -MAX_LAG_S:
                # Catching up would run the robot faster than real time: drop the backlog.
                self.slips += 1
                if self.slips % 100 == 1:
                    log.warning("physics %.0f ms behind real time (slip %d)", -1e3 * delay,
                                self.slips)
                next_t = time.perf_counter()

    def _render_loop(self) -> None:
        cfg, m = self.config, self._model
        names = [c.name for c in self._desc.cameras]
        rd = mujoco.MjData(m)
        try:
            renderer = mujoco.Renderer(m, cfg.image_height, cfg.image_width)
        except Exception:
            log.exception("cannot create the offscreen renderer (MUJOCO_GL=egl?); no cameras")
            return
        disable_fancy_flags(renderer.scene)
        opt = hidden_sites_option()
        period = 1.0 / cfg.camera_rate_hz
        next_t = time.perf_counter()
        try:
            while not self._stop.is_set():
                with self._lock:
                    rd.qpos[:] = self._data.qpos
                    rd.time = self._data.time
                    joints = self._sample.position
                busy = 0.0   # rendering only (kinematics + scene + GL), not JPEG/publish
                t0 = time.perf_counter()
                mujoco.mj_kinematics(m, rd)
                mujoco.mj_camlight(m, rd)
                stamp = time.time_ns()
                for name in names:
                    renderer.update_scene(rd, camera=name, scene_option=opt)
                    rgb = renderer.render()
                    busy += time.perf_counter() - t0
                    self._emit_frame(CameraFrame(camera=name, stamp_ns=stamp, rgb=rgb,
                                                 joint_position=joints))
                    t0 = time.perf_counter()
                self.render_ms = (self.render_ms + [1e3 * busy / len(names)])[-300:]
                next_t += period
                delay = next_t - time.perf_counter()
                if delay > 0:
                    self._stop.wait(delay)
                else:
                    next_t = time.perf_counter()   # a slow frame: skip, never burst
        except Exception:
            log.exception("render thread failed; camera frames stopped")
        finally:
            renderer.close()
