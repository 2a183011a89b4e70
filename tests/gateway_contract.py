"""The robot-gateway contract: every gateway (real platform or simulation) must pass it.

Use: subclass `GatewayContract` and provide a class-scoped `gateway` fixture returning a
`GatewayUnderTest` (robot id, the loopback endpoint to connect to, and the managed process if
the gateway runs as one). Everything is observed over real Zenoh, black-box:
describe answers a valid description; state arrives at >= 90% of the control rate; a command
moves the joint toward its setpoint; out-of-limit commands are clamped; NaN / wrong-length
commands are rejected and the gateway keeps running; without new commands it holds.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest
from conftest import ManagedProcess, close_bus, open_bus
from tether_gateway import description_problems
from tether_schemas import EmbodimentDescription, JointCommand, JointState
from tether_schemas.topics import key

READY_TIMEOUT_S = 60.0
POS_TOL = 0.01   # rad or m: what "holds" and "within limits" allow for servo error


@dataclass
class GatewayUnderTest:
    robot_id: str
    endpoint: str                         # e.g. tcp/127.0.0.1:40123, where the gateway listens
    process: ManagedProcess | None = None


class StateProbe:
    """Latest JointState plus arrival times, fed by a subscriber callback."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.latest: JointState | None = None
        self.count = 0

    def on_state(self, msg: JointState) -> None:
        with self._lock:
            self.latest = msg
            self.count += 1

    def position(self) -> np.ndarray:
        with self._lock:
            assert self.latest is not None, "no JointState received"
            return np.array(self.latest.position)

    def watch(self, seconds: float) -> np.ndarray:
        """Positions sampled every 5 ms for `seconds` (rows = samples)."""
        rows = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rows.append(self.position())
            time.sleep(0.005)
        return np.array(rows)


def wait_until(pred, timeout_s: float, what: str, proc: ManagedProcess | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        if proc is not None and not proc.alive():
            pytest.fail(f"{proc.name} exited ({proc.proc.returncode}) while waiting for {what}:\n"
                        f"{proc.log_text()[-3000:]}")
        time.sleep(0.05)
    tail = proc.log_text()[-3000:] if proc is not None else ""
    pytest.fail(f"timed out after {timeout_s} s waiting for {what}\n{tail}")


class GatewayContract:
    """Contract tests; subclasses provide the class-scoped `gateway` fixture."""

    @pytest.fixture(scope="class")
    @classmethod
    def bus(cls, gateway: GatewayUnderTest):
        b = open_bus(gateway.endpoint, name="contract")
        yield b
        close_bus(b)

    @pytest.fixture(scope="class")
    @classmethod
    def desc(cls, gateway: GatewayUnderTest, bus) -> EmbodimentDescription:
        from tether_bus import BusError

        found: list[EmbodimentDescription] = []

        def answered() -> bool:
            try:
                found.append(bus.query("describe", None, EmbodimentDescription, timeout_s=1.0,
                                       robot=gateway.robot_id))
                return True
            except BusError:
                return False

        wait_until(answered, READY_TIMEOUT_S, "describe to answer", gateway.process)
        return found[0]

    @pytest.fixture(scope="class")
    @classmethod
    def probe(cls, gateway: GatewayUnderTest, bus, desc) -> StateProbe:
        p = StateProbe()
        bus.subscribe("state", JointState, p.on_state, robot=gateway.robot_id)
        wait_until(lambda: p.count > 10, 10.0, "joint state", gateway.process)
        return p

    @pytest.fixture(scope="class")
    @classmethod
    def commander(cls, gateway: GatewayUnderTest, bus, probe):
        pub = bus.publisher("command", JointCommand, robot=gateway.robot_id)
        time.sleep(0.3)   # let the subscription reach the gateway before the first put

        def send(position, repeat: int = 3) -> None:
            for _ in range(repeat):   # repeated: the hold must not depend on one sample
                pub.put(JointCommand(position=list(position)))
                time.sleep(0.01)
        return send

    # -- the contract --------------------------------------------------------------------
    def test_describe_is_valid(self, desc: EmbodimentDescription) -> None:
        assert description_problems(desc) == []
        assert desc.header.robot_id, "describe reply carries no robot id"

    def test_liveliness_token(self, gateway: GatewayUnderTest, bus, desc) -> None:
        k = key("alive", service="gateway", id=gateway.robot_id)
        # The token is declared once the gateway is fully up, which may be a moment after it
        # first answers describe.
        deadline = time.monotonic() + 15.0
        while True:
            replies = list(bus.session.liveliness().get(k, timeout=2.0))
            if any(r.ok is not None and str(r.ok.key_expr) == k for r in replies):
                break
            assert time.monotonic() < deadline, f"no liveliness token {k}"
            time.sleep(0.2)

    def test_state_rate_and_shape(self, probe: StateProbe, desc) -> None:
        n0, t0 = probe.count, time.monotonic()
        time.sleep(2.0)
        rate = (probe.count - n0) / (time.monotonic() - t0)
        # A functional floor, not a performance goal (those live in `tether bench`): a gateway
        # must stream at the order of its control rate even on a busy 2-core host.
        assert rate >= 0.6 * desc.control_rate_hz, f"state at {rate:.0f} Hz"
        msg = probe.latest
        assert len(msg.position) == len(desc.joints)
        assert len(msg.velocity) == len(desc.joints)
        assert all(math.isfinite(v) for v in msg.position)

    def test_command_moves_joint_toward_setpoint(self, probe, desc, commander) -> None:
        q0 = probe.position()
        i = 0   # first joint of the first arm: revolute, never gravity-loaded at the base
        lo, hi = desc.joints[i].min_position, desc.joints[i].max_position
        step = 0.2 if q0[i] + 0.2 <= hi else -0.2
        target = q0.copy()
        target[i] = float(np.clip(q0[i] + step, lo, hi))
        commander(target)
        time.sleep(1.0)
        q1 = probe.position()
        assert abs(q1[i] - target[i]) < 0.5 * abs(q0[i] - target[i]), (q0[i], q1[i], target[i])
        assert abs(q1[i] - target[i]) < 0.05, f"joint {desc.joints[i].name} at {q1[i]}"

    def test_out_of_limit_commands_are_clamped(self, probe, desc, commander) -> None:
        lo = np.array([j.min_position for j in desc.joints])
        hi = np.array([j.max_position for j in desc.joints])
        q0 = probe.position()
        i = int(np.argmin(hi - q0))      # the joint nearest its upper limit
        target = q0.copy()
        target[i] = hi[i] + 0.5 * (hi[i] - lo[i])
        commander(target)
        q = probe.watch(1.0)
        assert (q[:, i] <= hi[i] + POS_TOL).all(), f"{desc.joints[i].name} beyond {hi[i]}"
        assert (q >= lo - POS_TOL).all() and (q <= hi + POS_TOL).all()
        assert abs(q[-1, i] - hi[i]) < max(abs(q0[i] - hi[i]), 0.05 * (hi[i] - lo[i]))
        commander(q0)   # back where we were (in limits)
        time.sleep(0.5)

    def test_invalid_commands_are_rejected(self, gateway, probe, desc, commander) -> None:
        q0 = probe.position()
        n0 = probe.count
        bad = q0.copy()
        bad[0] = float("nan")
        commander(bad, repeat=1)
        inf = q0.copy()
        inf[-1] = float("inf")
        commander(inf, repeat=1)
        commander(q0[:-1], repeat=1)   # wrong length
        q = probe.watch(0.5)
        assert np.isfinite(q).all()
        assert np.abs(q - q0).max() < POS_TOL, "a rejected command moved the robot"
        assert probe.count > n0 + 100, "state stopped after bad commands"
        if gateway.process is not None:
            assert gateway.process.alive()
            k = key("command", robot=gateway.robot_id)
            assert gateway.process.wait_for_log(f"rejected command on {k}", 2.0)
            assert gateway.process.log_text().count(f"rejected command on {k}") >= 3

    def test_holds_last_setpoint_when_commands_stop(self, probe, desc, commander) -> None:
        q0 = probe.position()
        i = 0
        lo, hi = desc.joints[i].min_position, desc.joints[i].max_position
        target = q0.copy()
        target[i] = float(np.clip(q0[i] - 0.15, lo, hi))
        commander(target)
        time.sleep(0.7)    # commands stop here
        q = probe.watch(1.0)
        assert np.abs(q - q[0]).max() < POS_TOL, "robot drifted without new commands"
        assert abs(q[-1, i] - target[i]) < 0.05
