"""The remote profile with the real services across two network namespaces.

GPU namespace `a` (10.77.1.1): the Zenoh router (TLS with mutual authentication, usrpwd, the
access control of orchestration/deployments/remote.yaml), the VLM encoder and the action expert
as clients of it, and the user-space link emulator (wifi-busy) in front of the router.
Robot namespace `b` (10.77.1.2): the MuJoCo gateway (ALOHA, cameras on) and the Rust smoother.
The gateway is a peer that only listens on 127.0.0.1 inside the robot namespace: its 500 Hz
state, its camera frames and the 500 Hz commands never cross the WiFi hop. The smoother is a
peer that connects to the gateway over loopback and to the router through the link, with the
robot identity (client certificate + password of `robot-aloha0`). An observer peer in the
robot namespace reads the smoother's status, request copies and accepted chunks.

Checks: chunks flow over wifi-busy (and what a request -> chunk round trip costs); a 2 s link cut
makes the smoother hold within limits and it resumes RUNNING with new chunks after; an identity
that the ACL does not name gets no policy reply and its commands are not delivered, while the
robot's own commands are (tests/test_remote.py covers the rest of the ACL and the no-credentials
case with the stand-in agents).
"""

from __future__ import annotations

import json
import os
import re
import signal
import time

import pytest
from conftest import PYTHON, REPO, Launcher, remote_deployment, untrained_checkpoint

from tether_orchestration import zenoh_config
from tether_orchestration.deployment import Tls, UsrPwd
from tether_orchestration.netns import NetnsPair, NetnsUnavailable, check

pytestmark = pytest.mark.timeout(240)

ROUTER_PORT, LINK_PORT, GW_PORT, SM_PORT = 7447, 7448, 7450, 7451
SMOOTHER = os.path.join(os.environ.get("CARGO_TARGET_DIR", "/root/.cache/tether/cargo-target"),
                        "release", "tether-smoother")
AGENT = str(REPO / "tests" / "remote_agent.py")
OBSERVER = str(REPO / "tests" / "remote_stack_observer.py")
RUNNING, HOLDING = 1, 2  # tether.v1.SmootherState


def _wait(pred, timeout_s: float, what: str, *logs) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.1)
    tails = "\n".join(f"--- {p.name}\n{p.log_text()[-1500:]}" for p in logs)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}\n{tails}")


class Events:
    """The observer's JSON lines, parsed on demand."""

    def __init__(self, proc) -> None:
        self.proc = proc

    def all(self, ev: str) -> list[dict]:
        out = []
        for line in self.proc.log_text().splitlines():
            if line.startswith("{"):
                try:
                    d = json.loads(line)
                except ValueError:
                    continue  # a line being written
                if d.get("ev") == ev:
                    out.append(d)
        return out

    def status(self) -> dict | None:
        s = self.all("status")
        return s[-1] if s else None


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    if not os.path.exists(SMOOTHER):
        pytest.skip(f"no smoother binary at {SMOOTHER} (cargo build --release)")
    try:
        check()
    except NetnsUnavailable as e:
        pytest.skip(str(e))
    tmp = tmp_path_factory.mktemp("remote_stack")
    ck = tmp / "ck"
    untrained_checkpoint(ck)
    pair = NetnsPair(tag=f"s{os.getpid() % 10000}", net="10.77.1", bandwidth_mbit=50.0)
    pair.create()
    procs = Launcher(tmp)
    try:
        certs, dep = remote_deployment(tmp, pair.addr_a, ROUTER_PORT)
        direct = f"tls/{pair.addr_a}:{ROUTER_PORT}"
        via_link = f"tls/{pair.addr_a}:{LINK_PORT}"
        gw_ep, sm_ep = f"tcp/127.0.0.1:{GW_PORT}", f"tcp/127.0.0.1:{SM_PORT}"
        robot = dep.model.hosts["robot"].zenoh
        # Robot-local listeners (gateway, smoother) authenticate who connects over loopback
        # too: a usrpwd dictionary with the robot's own identity only.
        robot_users = tmp / "robot-users.txt"
        pw = (certs / "robot.password").read_text().splitlines()[0]
        robot_users.write_text(f"robot-aloha0:{pw}\n")
        os.chmod(robot_users, 0o600)
        local_auth = robot.auth.model_copy(update={"dictionary_file": str(robot_users)})
        confs = {
            "router": dep.zenoh_for("router"),
            "gpu": dep.model.hosts["gpu"].zenoh,
            # robot-local only: nothing of the gateway goes over the WiFi hop
            "gateway": robot.model_copy(update={"mode": "peer", "listen": [gw_ep],
                                                "connect": [], "auth": local_auth}),
            "smoother": robot.model_copy(update={"mode": "peer", "listen": [sm_ep],
                                                 "connect": [gw_ep, via_link],
                                                 "auth": local_auth}),
            "observer": robot.model_copy(update={"mode": "peer", "listen": [],
                                                 "connect": [sm_ep]}),
            "robot-client": robot.model_copy(update={"connect": [via_link]}),
            "intruder": robot.model_copy(update={
                "connect": [via_link],
                "tls": Tls(root_ca=str(certs / "ca.pem"), cert=str(certs / "intruder.pem"),
                           key=str(certs / "intruder.key")),
                "auth": UsrPwd(user="intruder", password_file=str(certs / "intruder.password"))}),
        }
        files, modes = {}, {}
        for name, z in confs.items():
            conf = zenoh_config.build(z.model_copy(update={"gossip": False}), dep.resolve_path)
            assert conf["scouting"]["multicast"]["enabled"] is False
            assert conf["scouting"]["gossip"]["enabled"] is False
            assert all("127.0.0.1" in e or pair.net in e
                       for e in conf["listen"]["endpoints"] + conf["connect"]["endpoints"])
            files[name] = str(zenoh_config.write(conf, tmp / f"{name}.json5"))
            modes[name] = z.mode
        assert modes["router"] == "router" and modes["gpu"] == "client"
        assert "access_control" in json.loads(open(files["router"]).read())

        def run(name, ns, argv, conf, *listen):
            # the flags override mode and listen of the file (tether's transport rules); the
            # connect endpoints, TLS, usrpwd and ACL come from the file
            flags = ["--mode", modes[conf], "--config", files[conf]]
            for ep in listen:
                flags += ["--listen", ep]
            return procs(name, pair.exec_argv(ns, [*argv, *flags]))

        py = lambda mod: [PYTHON, "-m", mod]  # noqa: E731
        router = run("router", pair.a, py("tether_orchestration.router"), "router", direct)
        assert router.wait_for_log("listening", 60), router.log_text()
        report = tmp / "link.json"
        link = procs("link", pair.exec_argv(pair.a, [
            *py("tether_orchestration.linkemu"), "--listen", f"{pair.addr_a}:{LINK_PORT}",
            "--forward", f"{pair.addr_a}:{ROUTER_PORT}", "--profile", "wifi-busy",
            "--seed", "7", "--signal-cut", "2", "--report", str(report)]))
        vlm = run("vlm", pair.a, [*py("tether_vlm"), "--model", "tiny", "--checkpoint", str(ck)],
                  "gpu")
        expert = run("expert", pair.a, [*py("tether_expert"), "--model", "tiny",
                                        "--checkpoint", str(ck), "--vlm-model", "tiny"], "gpu")
        gateway = run("gateway", pair.b, [*py("tether_sim"), "--embodiment", "aloha",
                                          "--robot-id", "aloha0"], "gateway", gw_ep)
        assert link.wait_for_log("link ready", 30), link.log_text()
        _wait(lambda: "scene built" in gateway.log_text(), 90, "the gateway", gateway)
        smoother = run("smoother", pair.b, [SMOOTHER, "--source", "policy", "--robot-id",
                                            "aloha0", "--model", "tiny"], "smoother", sm_ep)
        observer = run("observer", pair.b, [PYTHON, OBSERVER, "--robot-id", "aloha0"],
                       "observer")
        ev = Events(observer)
        _wait(lambda: ev.status() is not None, 60, "smoother status at the observer",
              smoother, observer, gateway)
        _wait(lambda: "vlm_encoder tiny ready" in vlm.log_text(), 120, "the VLM encoder", vlm)
        _wait(lambda: "action_expert tiny ready" in expert.log_text(), 120, "the action expert",
              expert)
        yield dict(pair=pair, procs=procs, run=run, ev=ev, link=link, report=report,
                   smoother=smoother, expert=expert, vlm=vlm, gateway=gateway, router=router)
    finally:
        pids = [p.pid for p in procs.procs]
        procs.close()
        for pid in pids:  # anything a service started in its own session (start_new_session)
            try:
                os.killpg(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        left = [pid for ns in (pair.a, pair.b) for pid in pair.pids(ns)]
        pair.delete()  # kills whatever is left, then removes both namespaces
    assert not left, f"processes left in the namespaces after teardown: {left}"


def _latencies(ev: Events, since: float = 0.0) -> list[float]:
    """Request (smoother's send stamp) -> accepted chunk at the observer, ms, per step."""
    sent = {r["step"]: r["stamp"] for r in ev.all("request")}
    return sorted((c["t"] - sent[c["step"]]) * 1e3 for c in ev.all("chunk")
                  if c["step"] in sent and c["t"] > since)


def test_chunks_flow_over_wifi_busy(stack):
    ev = stack["ev"]
    logs = (stack["smoother"], stack["expert"], stack["vlm"])
    _wait(lambda: ev.status()["chunks"] >= 5 and ev.status()["state"] == RUNNING, 90,
          "chunks flowing and RUNNING", *logs)
    c0, t0 = ev.status()["chunks"], time.time()
    time.sleep(6.0)
    s = ev.status()
    rate = (s["chunks"] - c0) / (time.time() - t0)
    lats = _latencies(ev)
    assert lats, "no request/chunk pairs seen"
    p50, p90 = lats[len(lats) // 2], lats[int(len(lats) * 0.9)]
    print(f"\nchunks {s['chunks']} ({rate:.1f}/s); request -> chunk over wifi-busy: "
          f"p50 {p50:.0f} ms, p90 {p90:.0f} ms, min {lats[0]:.0f} ms (n={len(lats)}); "
          f"delay estimate {s['delay']:.1f} steps")
    assert s["chunks"] > c0, "chunks stopped"
    assert s["violations"] == 0 and s["rejected"] == 0, s
    # one link crossing each way is 30 +- 15 ms (plus the model): never below ~30 ms
    assert lats[0] > 25.0


def test_link_cut_holds_within_limits_and_resumes(stack):
    ev, link = stack["ev"], stack["link"]
    _wait(lambda: ev.status()["state"] == RUNNING, 60, "RUNNING before the cut",
          stack["smoother"])
    before = ev.status()["chunks"]
    t_cut = time.time()
    os.kill(link.pid, signal.SIGUSR1)  # --signal-cut 2: nothing forwarded for 2 s
    _wait(lambda: any(s["state"] == HOLDING and s["t"] > t_cut for s in ev.all("status")),
          10, "HOLDING during the cut", stack["smoother"])
    t_hold = min(s["t"] for s in ev.all("status") if s["state"] == HOLDING and s["t"] > t_cut)

    def resumed():
        return [s for s in ev.all("status") if s["t"] > t_hold and s["state"] == RUNNING
                and s["chunks"] > before]
    _wait(lambda: bool(resumed()), 30, "RUNNING with new chunks after the cut",
          stack["smoother"], stack["expert"])
    t_run = resumed()[0]["t"]
    time.sleep(2.0)
    # Still served 2 s on: RUNNING with more chunks. The backlog the cut leaves in the link
    # (down delay up to ~1.8 s on a loaded CI machine) can make one status catch a HOLDING
    # while late chunks are dropped as stale, so wait for a RUNNING status rather than
    # asserting a single snapshot (CI saw that once); it must come within 15 s.
    t_check = time.time()

    def served():
        return [s for s in ev.all("status") if s["t"] > t_check and s["state"] == RUNNING
                and s["chunks"] > before + 2]
    _wait(lambda: bool(served()), 15, "RUNNING with more chunks 2 s after resuming",
          stack["smoother"], stack["expert"])
    after = [s for s in ev.all("status") if t_run < s["t"] <= t_check]
    running_share = sum(s["state"] == RUNNING for s in after) / max(len(after), 1)
    s = served()[0]
    lats = _latencies(ev, since=t_run + 0.5)
    os.kill(link.pid, signal.SIGUSR2)  # write the measured delays
    time.sleep(0.5)
    rep = json.loads(stack["report"].read_text())
    print(f"\ncut at 0: HOLDING after {t_hold - t_cut:.2f} s, RUNNING again after "
          f"{t_run - t_cut:.2f} s (cut ends at 2.00 s); chunks {before} -> {s['chunks']}, "
          f"stale {s['stale']}, violations {s['violations']}; post-cut latency p50 "
          f"{lats[len(lats) // 2] if lats else float('nan'):.0f} ms; RUNNING in "
          f"{running_share:.0%} of the {len(after)} statuses of the 2 s after resuming")
    print("link emulator measured:", json.dumps({k: rep[k] for k in ("up", "down", "cuts")}))
    assert t_hold - t_cut < 2.5, "the smoother did not hold while the link was cut"
    last = ev.status()  # the counters are cumulative: the latest covers the whole run
    assert last["violations"] == 0 and last["rejected"] == 0, last
    assert rep["cuts"]


def _cmd_ticks(text: str) -> list[int]:
    return [int(t) for t in re.findall(r"cmd tick=(\d+)", text)]


def test_identity_not_in_acl_gets_no_policy_and_cannot_command(stack):
    run, pair = stack["run"], stack["pair"]
    # a command subscriber at the router with the robot identity: it sees what the router
    # accepts on tether/aloha0/command (the smoother's own commands: the positive control)
    watch = run("cmd-watch", pair.b, [PYTHON, AGENT, "gateway", "--duration", "20"],
                "robot-client")
    assert watch.wait_for_log("subscribed", 30), watch.log_text()
    intruder = run("intruder", pair.b, [PYTHON, AGENT, "intruder", "--duration", "4"],
                   "intruder")
    assert intruder.proc.wait(timeout=60) == 0, intruder.log_text()
    text = intruder.log_text()
    assert "open ok routers=1" in text, text  # CA-signed and password accepted...
    assert "query failed" in text and "query ok" not in text, text  # ...but no policy reply
    assert int(re.search(r"published (\d+)", text).group(1)) > 50
    time.sleep(1.0)
    ticks = _cmd_ticks(watch.log_text())
    assert [t for t in ticks if t < 1_000_000], "the robot's own commands did not arrive"
    assert not [t for t in ticks if t >= 1_000_000], "foreign commands were delivered"
    # The robot is still served: RUNNING again within a few seconds. A single status can
    # catch a HOLDING from the emulated WiFi's own drops (wifi-busy), which the cut test
    # shows resolves; what the intruder must not cause is a stop or a limit violation.
    t_after = time.time()
    _wait(lambda: any(s["state"] == RUNNING and s["t"] > t_after
                      for s in stack["ev"].all("status")),
          15, "RUNNING after the intruder", stack["smoother"])
    s = stack["ev"].status()
    assert s["violations"] == 0, s
