"""The launcher of one host: start in dependency order, wait for readiness, restart, stop safely.

Each service runs in its own process group (so a stop reaches its children too and leaves no
orphans), with stdout+stderr multiplexed onto ours behind a coloured `name |` prefix and copied
to `<run dir>/logs/<service>.log`. Readiness is a Zenoh liveliness token
`tether/alive/<service>/**` seen by a session of the launcher's own (multicast off), or simply
"started". Shutdown goes in reverse dependency order: the smoother, which nothing depends on,
gets SIGTERM first and brings the robot to a hold while the gateway and the inference services
still run; each service gets `stop_timeout_s` before its whole group is SIGKILLed.
"""

from __future__ import annotations

import collections
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from tether_orchestration import zenoh_config
from tether_orchestration.deployment import Deployment, LivelinessReady, Service, StartedReady
from tether_orchestration.errors import LaunchError
from tether_orchestration.kinds import argv_of, readiness_of
from tether_orchestration.state import state_path, write_state

log = logging.getLogger("tether.up")

_COLOURS = (36, 33, 35, 32, 34, 31, 96, 93, 95, 92)


@dataclass
class _Proc:
    name: str
    svc: Service
    argv: list[str]
    env: dict[str, str]
    ready_spec: LivelinessReady | StartedReady
    colour: int
    popen: subprocess.Popen | None = None
    state: str = "pending"
    restarts: int = 0
    last_error: str = ""
    started_at: float = 0.0
    restart_at: float | None = None  # monotonic time of a scheduled restart
    tokens: set[str] = field(default_factory=set)
    ready: threading.Event = field(default_factory=threading.Event)
    tail: collections.deque = field(default_factory=lambda: collections.deque(maxlen=20))
    log_file: TextIO | None = None

    @property
    def pid(self) -> int | None:
        return self.popen.pid if self.popen is not None else None

    def running(self) -> bool:
        return self.popen is not None and self.popen.poll() is None


class Supervisor:
    """Cheap to construct (plans only); `run()` starts, supervises and stops everything."""

    def __init__(self, deployment: Deployment, host: str, profile: str | None, run_dir: Path,
                 *, colour: bool | None = None, out: TextIO = sys.stdout) -> None:
        if host not in deployment.model.hosts:
            raise LaunchError(f"no host {host!r} in {deployment.path}; hosts: "
                              f"{', '.join(deployment.model.hosts)}")
        self.deployment, self.host, self.profile = deployment, host, profile
        self.run_dir = run_dir / f"{deployment.name}-{host}"
        self.state_file = state_path(run_dir, deployment.name, host)
        self.out = out
        if colour is None:
            colour = out.isatty() and not os.environ.get("NO_COLOR")
        self.colour = colour
        wanted = deployment.profile_services(profile)
        self.order = [n for n in deployment.topo_order(wanted, profile)
                      if deployment.service(n, profile).host == host]
        if not self.order:
            raise LaunchError(f"profile {profile or '(all)'} has no service on host {host!r}")
        self.procs: dict[str, _Proc] = {}
        for i, name in enumerate(self.order):
            svc = deployment.service(name, profile)
            self.procs[name] = _Proc(name, svc, argv_of(svc), {}, readiness_of(svc),
                                     _COLOURS[i % len(_COLOURS)])
        self._width = max(len(n) for n in self.order)
        self._out_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self.stopping = threading.Event()
        self._session = None

    # -- output --------------------------------------------------------------------------
    def _emit(self, p: _Proc, line: str) -> None:
        prefix = f"{p.name:<{self._width}} | "
        if self.colour:
            prefix = f"\x1b[{p.colour}m{prefix}\x1b[0m"
        with self._out_lock:
            self.out.write(prefix + line + "\n")
            self.out.flush()

    def _pump(self, p: _Proc, popen: subprocess.Popen) -> None:
        assert popen.stdout is not None
        for raw in iter(popen.stdout.readline, b""):
            line = raw.decode(errors="replace").rstrip("\n")
            p.tail.append(line)
            if p.log_file is not None:
                p.log_file.write(line + "\n")
                p.log_file.flush()
            self._emit(p, line)
        popen.stdout.close()

    def _say(self, p: _Proc, text: str) -> None:
        self._emit(p, f"[tether] {text}")

    # -- state file ----------------------------------------------------------------------
    def _save(self) -> None:
        with self._state_lock:
            write_state(self.state_file, {
                "deployment": self.deployment.name, "file": str(self.deployment.path),
                "host": self.host, "profile": self.profile, "launcher_pid": os.getpid(),
                "updated_at": time.time(),
                "services": {n: {"state": p.state, "pid": p.pid if p.running() else None,
                                 "pgid": p.pid, "restarts": p.restarts,
                                 "last_error": p.last_error, "started_at": p.started_at,
                                 "command": p.argv}
                             for n, p in self.procs.items()}})

    def _set(self, p: _Proc, state: str, error: str | None = None) -> None:
        p.state = state
        if error is not None:
            p.last_error = error
        self._save()

    # -- readiness -----------------------------------------------------------------------
    def _open_session(self) -> None:
        """A peer session of the launcher with the host's transport (TLS/auth included)."""
        from tether_bus import TransportConfig, open_session

        z = self.deployment.model.hosts[self.host].zenoh
        conf = zenoh_config.build(z.model_copy(update={"mode": "peer"}),
                                  self.deployment.resolve_path)
        path = zenoh_config.write(conf, self.run_dir / "zenoh" / "_launcher.json5")
        listen = tuple(z.listen) or ("tcp/127.0.0.1:0",)
        self._session = open_session(TransportConfig(
            mode="peer", connect=tuple(z.connect), listen=listen, config_file=str(path)))
        for p in self.procs.values():
            if isinstance(p.ready_spec, LivelinessReady):
                key = f"tether/alive/{p.ready_spec.liveliness}/**"
                self._session.liveliness().declare_subscriber(
                    key, lambda s, p=p: self._on_token(p, s), history=True)

    def _on_token(self, p: _Proc, sample) -> None:
        import zenoh

        key = str(sample.key_expr)
        if sample.kind == zenoh.SampleKind.PUT:
            p.tokens.add(key)
            if p.running():
                p.ready.set()
                if p.state in ("starting", "unhealthy"):
                    self._say(p, f"ready ({key})")
                    self._set(p, "ready")
        else:
            p.tokens.discard(key)
            if not p.tokens:
                p.ready.clear()
                if p.state == "ready" and p.running():
                    self._say(p, f"liveliness token {key} gone")
                    self._set(p, "unhealthy")

    # -- processes -----------------------------------------------------------------------
    def _prepare(self, p: _Proc) -> None:
        z = self.deployment.zenoh_for(p.name)
        conf = zenoh_config.build(z, self.deployment.resolve_path)
        path = zenoh_config.write(conf, self.run_dir / "zenoh" / f"{p.name}.json5")
        p.env = {**os.environ, "PYTHONUNBUFFERED": "1", **zenoh_config.transport_env(z, path),
                 "TETHER_SERVICE": p.name, **p.svc.env}

    def _spawn(self, p: _Proc) -> None:
        p.ready.clear()
        p.tokens.clear()
        (self.run_dir / "logs").mkdir(parents=True, exist_ok=True)
        if p.log_file is None:
            p.log_file = open(self.run_dir / "logs" / f"{p.name}.log", "a")
        try:
            popen = subprocess.Popen(p.argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, env=p.env,
                                     start_new_session=True)  # own group: stop reaches children
        except OSError as e:
            p.popen = None
            raise LaunchError(f"{p.name}: cannot run {p.argv[0]}: {e.strerror}") from None
        p.popen = popen
        p.started_at = time.time()
        p.restart_at = None
        threading.Thread(target=self._pump, args=(p, popen), daemon=True,
                         name=f"log-{p.name}").start()
        self._say(p, f"started pid {popen.pid}: {' '.join(p.argv)}")
        self._set(p, "starting")
        if isinstance(p.ready_spec, StartedReady):
            if p.ready_spec.delay_s:
                self.stopping.wait(p.ready_spec.delay_s)
            if p.running():
                p.ready.set()
                self._set(p, "ready")

    def _wait_ready(self, p: _Proc) -> None:
        """Block until ready; a crash while starting goes through the restart policy."""
        timeout = (p.ready_spec.timeout_s if isinstance(p.ready_spec, LivelinessReady)
                   else 5.0 + p.ready_spec.delay_s)
        deadline = time.monotonic() + timeout
        while not self.stopping.is_set():
            if p.ready.is_set() and p.running():
                return
            if p.popen is not None and p.popen.poll() is not None:
                self._on_exit(p)
                if p.state in ("failed", "exited"):
                    raise LaunchError(f"{p.name} exited while starting: {p.last_error}")
                deadline = (p.restart_at or time.monotonic()) + timeout
            if p.restart_at is not None and time.monotonic() >= p.restart_at:
                self._spawn(p)
            if time.monotonic() > deadline:
                raise LaunchError(f"{p.name} not ready within {timeout:.0f} s "
                                  f"(waiting for {self._ready_text(p)})")
            time.sleep(0.05)

    @staticmethod
    def _ready_text(p: _Proc) -> str:
        if isinstance(p.ready_spec, LivelinessReady):
            return f"liveliness tether/alive/{p.ready_spec.liveliness}/**"
        return "the process to keep running"

    def _on_exit(self, p: _Proc) -> None:
        """The process ended on its own: record why and apply the restart policy."""
        assert p.popen is not None
        rc = p.popen.returncode
        self._sweep_group(p)
        how = f"killed by {signal.Signals(-rc).name}" if rc < 0 else f"exit code {rc}"
        last = next((ln for ln in reversed(p.tail) if ln.strip()), "")
        err = f"{how}: {last}" if last and rc != 0 else how
        policy = p.svc.restart
        want = policy.policy == "always" or (policy.policy == "on-failure" and rc != 0)
        p.ready.clear()
        if not want:
            self._say(p, f"{how}; restart policy {policy.policy}: not restarting")
            self._set(p, "exited" if rc == 0 else "failed", err if rc != 0 else "")
        elif p.restarts >= policy.max_restarts:
            self._say(p, f"{how}; gave up after {p.restarts} restarts")
            self._set(p, "failed", err)
        else:
            delay = min(policy.backoff_s * (2 ** p.restarts), policy.backoff_max_s)
            p.restarts += 1
            p.restart_at = time.monotonic() + delay
            self._say(p, f"{how}; restart {p.restarts}/{policy.max_restarts} in {delay:.1f} s")
            self._set(p, "restarting", err)

    def _sweep_group(self, p: _Proc) -> None:
        """Kill whatever the service left behind in its process group (no orphans)."""
        if p.pid is None:
            return
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass  # the group is already empty: the normal case

    def _stop(self, p: _Proc) -> None:
        if p.popen is None or p.popen.poll() is not None:
            self._sweep_group(p)
            if p.state not in ("failed", "exited"):
                self._set(p, "stopped")
            return
        self._set(p, "stopping")
        self._say(p, f"SIGTERM (waiting up to {p.svc.stop_timeout_s:.0f} s)")
        try:
            os.killpg(p.popen.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        try:
            rc = p.popen.wait(timeout=p.svc.stop_timeout_s)
            self._say(p, f"stopped ({'exit code %d' % rc if rc >= 0 else signal.Signals(-rc).name})")
        except subprocess.TimeoutExpired:
            self._say(p, "did not stop in time: SIGKILL")
            os.killpg(p.popen.pid, signal.SIGKILL)
            p.popen.wait(timeout=5)
        self._sweep_group(p)
        self._set(p, "stopped")

    # -- main ----------------------------------------------------------------------------
    def install_signal_handlers(self) -> None:
        """SIGINT/SIGTERM set `stopping` (through a relay thread: see tether_bus.process)."""
        from tether_bus.process import stop_on_signals

        stop_on_signals(log, self.stopping, text="stopping (reverse dependency order)")

    def run(self) -> int:
        """Start, supervise until SIGINT/SIGTERM, stop. 0 on a clean stop, 1 if start failed."""
        code = 0
        try:
            for p in self.procs.values():
                self._prepare(p)
            self._save()
            self._open_session()
            for name in self.order:
                p = self.procs[name]
                remote = [d for d in p.svc.depends_on if d not in self.procs]
                if remote:
                    log.info("%s: depends on %s on another host; not waited for", name,
                             ", ".join(remote))
                if self.stopping.is_set():
                    break
                self._spawn(p)
                self._wait_ready(p)
            if not self.stopping.is_set():
                log.info("all %d services of host %s ready: %s", len(self.order), self.host,
                         ", ".join(self.order))
            self._supervise()
        except LaunchError as e:
            log.error("%s", e)
            code = 1
        finally:
            self.stopping.set()
            for name in reversed(self.order):
                self._stop(self.procs[name])
            if self._session is not None:
                self._session.close()
            for p in self.procs.values():
                if p.log_file is not None:
                    p.log_file.close()
            self._save()
        return code

    def _supervise(self) -> None:
        while not self.stopping.wait(0.05):
            for p in self.procs.values():
                if p.popen is not None and p.popen.poll() is not None and p.state in (
                        "starting", "ready", "unhealthy"):
                    self._on_exit(p)
                if p.restart_at is not None and time.monotonic() >= p.restart_at:
                    self._spawn(p)
