"""Issue-4 end to end: vlm_encoder + action_expert as separate processes answer an
InferenceRequest built from a real MuJoCo gateway observation (state + JPEG frames + its own
EmbodimentDescription) with a chunk whose native waypoints are within the robot's limits."""

from __future__ import annotations


import numpy as np
import pytest

from conftest import close_bus, loopback_endpoint, untrained_checkpoint
from tether_bus import Bus, TransportConfig, open_session
from tether_gateway import ObservationCollector
from tether_schemas import ActionChunk, DType
from tether_schemas.tensors import expect

pytestmark = pytest.mark.timeout(240)


@pytest.fixture(scope="module")
def stack(launch_module, tmp_path_factory):
    ck = tmp_path_factory.mktemp("ck") / "tiny"
    untrained_checkpoint(ck, seed=1)
    gw, vlm_ep, ex = loopback_endpoint(), loopback_endpoint(), loopback_endpoint()
    env = {"HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}
    procs = {}
    for emb in ("aloha", "ur5e"):
        ep = gw if emb == "aloha" else loopback_endpoint()
        procs[emb] = (ep, launch_module.python_module(
            f"sim-{emb}", "tether_sim", "--robot-id", f"{emb}0", "--embodiment", emb,
            "--listen", ep, env=env))
    vlm = launch_module.python_module("vlm", "tether_vlm", "--model", "tiny", "--checkpoint",
                                      str(ck), "--listen", vlm_ep, env=env)
    assert vlm.wait_for_log("ready", 90), vlm.log_text()
    expert = launch_module.python_module("expert", "tether_expert", "--model", "tiny",
                                         "--checkpoint", str(ck), "--vlm-model", "tiny",
                                         "--connect", vlm_ep, "--listen", ex, env=env)
    assert expert.wait_for_log("ready", 90), expert.log_text()
    endpoints = tuple(ep for ep, _ in procs.values()) + (ex,)
    bus = Bus(open_session(TransportConfig(connect=endpoints)), name="test-client")
    yield bus
    close_bus(bus)


@pytest.mark.parametrize("embodiment", ["aloha", "ur5e"])
def test_chunk_from_gateway_observation_is_within_limits(stack, embodiment):
    bus = stack
    obs = ObservationCollector(bus, f"{embodiment}0")
    desc = obs.start(timeout_s=60)
    obs.wait_complete(30)
    req = obs.request(step=17, instruction="pick up the red cube", timeout_ms=30000)
    assert len(req.observation.images) == len(desc.cameras) >= 2
    chunk = bus.query("infer", req, ActionChunk, timeout_s=60, model="tiny")

    n = len(desc.joints)
    wp = expect(chunk.waypoints, field="waypoints", dtype=DType.DTYPE_FLOAT64, shape=(None, n))
    can = expect(chunk.canonical, field="canonical", dtype=DType.DTYPE_FLOAT32,
                 shape=(wp.shape[0], 80))
    mask = expect(chunk.mask, field="mask", dtype=DType.DTYPE_BOOL, shape=(80,))
    assert chunk.step == 17 and chunk.dt == pytest.approx(1 / desc.policy_rate_hz)
    assert np.isfinite(wp).all() and np.isfinite(can).all()
    lo = np.array([j.min_position for j in desc.joints])
    hi = np.array([j.max_position for j in desc.joints])
    assert (wp >= lo - 1e-9).all() and (wp <= hi + 1e-9).all(), "waypoints outside limits"
    assert not can[:, ~mask].any(), "unpopulated canonical dims must stay zero"
    arm_blocks = {29 * a.arm_index for a in desc.arms}
    assert {i // 29 * 29 for i in np.flatnonzero(mask) if i < 58} == arm_blocks
    t = chunk.timings
    assert t.encode_ms > 0 and t.sample_ms > 0 and t.total_ms >= t.sample_ms
