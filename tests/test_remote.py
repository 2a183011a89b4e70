"""Remote profile over two network namespaces: GPU host `a` (router + policy double) and robot
host `b` (gateway + smoother doubles), joined by a veth pair with a 50 Mbit tbf, the robot
reaching the router through the user-space link emulator (wifi-busy). Zenoh configs are built
from orchestration/deployments/remote.yaml: TLS with mutual authentication, usrpwd, and the
router's access control.

Checks: typed commands and queries flow through the router; a peer without credentials cannot
even open a session; a CA-signed, password-authenticated identity that the ACL does not name
can neither command the robot nor query the policy; a 2 s link cut pauses delivery and it
resumes after.
"""

from __future__ import annotations

import os
import re
import signal
import time
from pathlib import Path

import pytest
from conftest import PYTHON, REPO, Launcher, remote_deployment

from tether_orchestration import zenoh_config
from tether_orchestration.deployment import Tls, UsrPwd
from tether_orchestration.netns import NetnsPair, NetnsUnavailable, check

pytestmark = pytest.mark.timeout(240)

ROUTER_PORT, LINK_PORT = 7447, 7448
AGENT = str(REPO / "tests" / "remote_agent.py")


@pytest.fixture(scope="module")
def remote(tmp_path_factory):
    try:
        check()
    except NetnsUnavailable as e:
        pytest.skip(str(e))
    tmp = tmp_path_factory.mktemp("remote")
    pair = NetnsPair(tag=f"{os.getpid() % 100000}", net="10.77.0", bandwidth_mbit=50.0)
    pair.create()
    procs = Launcher(tmp)
    try:
        certs, dep = remote_deployment(tmp, pair.addr_a, ROUTER_PORT)
        via_link = [f"tls/{pair.addr_a}:{LINK_PORT}"]
        direct = [f"tls/{pair.addr_a}:{ROUTER_PORT}"]
        robot_z = dep.model.hosts["robot"].zenoh.model_copy(update={"connect": via_link})
        confs = {
            "router": dep.zenoh_for("router"),
            "gpu": dep.model.hosts["gpu"].zenoh,
            "robot": robot_z,
            "intruder": robot_z.model_copy(update={
                "tls": Tls(root_ca=str(certs / "ca.pem"), cert=str(certs / "intruder.pem"),
                           key=str(certs / "intruder.key")),
                "auth": UsrPwd(user="intruder", password_file=str(certs / "intruder.password"))}),
            "nocreds": robot_z.model_copy(update={
                "tls": Tls(root_ca=str(certs / "ca.pem"), mtls=False), "auth": None}),
        }
        files = {}
        for name, z in confs.items():
            conf = zenoh_config.build(z, dep.resolve_path)
            assert conf["scouting"]["multicast"]["enabled"] is False
            files[name] = str(zenoh_config.write(conf, tmp / f"{name}.json5"))

        def agent(ns, role, conf, connect, *extra):
            return [*pair.exec_argv(ns, [PYTHON, AGENT, role, "--mode", "client",
                                         "--connect", connect[0], "--config", files[conf],
                                         *extra])]

        report = tmp / "link.json"
        r = procs("router", pair.exec_argv(pair.a, [
            PYTHON, "-m", "tether_orchestration.router", "--listen", direct[0],
            "--config", files["router"]]))
        assert r.wait_for_log("listening", 30), r.log_text()
        link = procs("link", pair.exec_argv(pair.a, [
            PYTHON, "-m", "tether_orchestration.linkemu", "--listen",
            f"{pair.addr_a}:{LINK_PORT}", "--forward", f"{pair.addr_a}:{ROUTER_PORT}",
            "--profile", "wifi-busy", "--seed", "7", "--report", str(report)]))
        assert link.wait_for_log("link ready", 30), link.log_text()
        policy = procs("policy", agent(pair.a, "policy", "gpu", direct))
        assert policy.wait_for_log("serving", 30), policy.log_text()
        gateway = procs("gateway", agent(pair.b, "gateway", "robot", via_link))
        assert gateway.wait_for_log("subscribed", 30), gateway.log_text()
        smoother = procs("smoother", agent(pair.b, "smoother", "robot", via_link))
        assert smoother.wait_for_log("query ok", 30), smoother.log_text() + gateway.log_text()
        yield dict(pair=pair, procs=procs, agent=agent, via_link=via_link, direct=direct,
                   gateway=gateway, smoother=smoother, link=link, report=report, tmp=tmp)
    finally:
        procs.close()
        pair.delete()


def _cmds(text: str) -> list[tuple[int, float, float]]:
    return [(int(t), float(lat), float(at)) for t, lat, at in
            re.findall(r"cmd tick=(\d+) lat_ms=([\d.]+) t=([\d.]+)", text)]


def test_typed_commands_and_queries_flow_through_the_router(remote):
    time.sleep(2.0)
    cmds = _cmds(remote["gateway"].log_text())
    assert len(cmds) > 40, remote["gateway"].log_text()[-2000:]
    lats = sorted(lat for _, lat, _ in cmds[-100:])
    rtts = sorted(float(x) for x in re.findall(r"query ok step=\d+ rtt_ms=([\d.]+)",
                                               remote["smoother"].log_text()))
    assert rtts, remote["smoother"].log_text()
    med, rtt = lats[len(lats) // 2], rtts[len(rtts) // 2]
    print(f"command latency robot->router->robot (2 link crossings): median {med:.1f} ms; "
          f"policy query rtt median {rtt:.1f} ms")
    # wifi-busy is 30 +- 15 ms per crossing: two crossings cannot be under ~30 ms
    assert 25.0 < med < 400.0
    assert 10.0 < rtt < 600.0  # one crossing each way (the policy sits beside the router)


def test_peer_without_credentials_cannot_connect(remote):
    for mode in ("client", "peer"):
        argv = remote["agent"](remote["pair"].b, "intruder", "nocreds", remote["via_link"],
                               "--duration", "3")
        argv[argv.index("client")] = mode
        p = remote["procs"](f"nocreds-{mode}", argv)
        assert p.proc.wait(timeout=60) in (0, 3)
        text = p.log_text()
        # a client cannot open at all; a peer opens alone (no router) and reaches nobody
        assert "open failed" in text or "open ok routers=0" in text, text
        assert "query ok" not in text
    assert not [t for t, _, _ in _cmds(remote["gateway"].log_text()) if t >= 1_000_000]


def test_identity_not_in_acl_can_neither_command_nor_query(remote):
    p = remote["procs"]("intruder", remote["agent"](remote["pair"].b, "intruder", "intruder",
                                                    remote["via_link"], "--duration", "3"))
    assert p.proc.wait(timeout=60) == 0
    text = p.log_text()
    assert "open ok routers=1" in text, text  # TLS + password accepted...
    assert "query failed" in text and "query ok" not in text, text  # ...but no policy
    published = int(re.search(r"published (\d+)", text).group(1))
    assert published > 50
    time.sleep(1.0)
    intruding = [t for t, _, _ in _cmds(remote["gateway"].log_text()) if t >= 1_000_000]
    assert not intruding, f"the gateway received {len(intruding)} foreign commands"


def test_gpu_identity_cannot_command_the_robot(remote):
    p = remote["procs"]("gpu-cmd", remote["agent"](remote["pair"].a, "intruder", "gpu",
                                                   remote["direct"], "--duration", "2"))
    assert p.proc.wait(timeout=60) == 0
    assert "open ok routers=1" in p.log_text()
    time.sleep(1.0)
    assert not [t for t, _, _ in _cmds(remote["gateway"].log_text()) if t >= 1_000_000]


def test_link_cut_pauses_and_resumes(remote):
    gw = remote["gateway"]
    before = len(_cmds(gw.log_text()))
    t_cut = time.time()
    os.kill(remote["link"].pid, signal.SIGUSR1)  # 2 s cut
    time.sleep(5.0)
    cmds = _cmds(gw.log_text())[before:]
    during = [at for _, _, at in cmds if t_cut + 0.3 < at < t_cut + 1.9]
    after = [at for _, _, at in cmds if at > t_cut + 2.5]
    assert not during, f"{len(during)} commands delivered during the cut"
    assert len(after) > 20, ("delivery did not resume after the cut",
                             gw.log_text()[-1500:], remote["smoother"].log_text()[-800:])
    os.kill(remote["link"].pid, signal.SIGUSR2)  # write the measured delays
    time.sleep(0.5)
    import json

    rep = json.loads(Path(remote["report"]).read_text())
    print("link emulator measured:", json.dumps({k: rep[k] for k in ("up", "down", "cuts")}))
    assert rep["up"]["delay_ms_p50"] >= 15.0 and rep["cuts"]
