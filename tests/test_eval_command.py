"""`tether eval` as a user runs it: its configuration's refusals, and one real episode through
the whole stack (MuJoCo gateway, VLM encoder, action expert, the link emulator with a round-trip
override, Rust smoother) on an untrained checkpoint, read back from the last-line JSON.

The run needs the release smoother ($CARGO_TARGET_DIR/release/tether-smoother); without it the
test fails (it does not skip).
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
from conftest import REPO, untrained_checkpoint

from tether_training.evaluate import EvalConfig
from tether_training.procs import smoother_binary


def _ck(tmp_path) -> Path:
    d = tmp_path / "ck"
    d.mkdir()
    (d / "config.json").write_text("{}")
    return d


@pytest.mark.parametrize("kw, message", [
    ({"link_rtt_ms": -5.0}, "link_rtt_ms -5.0: a round trip >= 0 ms"),
    ({"link_rtt_ms": float("nan")}, "a round trip >= 0 ms"),
    ({"link_profile": "wifi-god"}, "no link profile 'wifi-god'.*did you mean 'wifi-good'"),
    ({"method": "rtc"}, "method 'rtc'"),
    ({"kinds": ("unseen",)}, "kinds \\['unseen'\\]"),
    ({"flow_steps": 0}, "flow_steps 0: must be >= 1"),
])
def test_config_refuses_what_it_cannot_run(kw, message, tmp_path) -> None:
    with pytest.raises(ValueError, match=message):
        EvalConfig(checkpoint=_ck(tmp_path), tasks=("pick_cube",), **kw)


def test_config_takes_a_round_trip_with_or_without_a_profile(tmp_path) -> None:
    ck = _ck(tmp_path)
    assert EvalConfig(checkpoint=ck, tasks=("pick_cube",), link_rtt_ms=0.0).link_rtt_ms == 0.0
    c = EvalConfig(checkpoint=ck, tasks=("pick_cube",), link_profile="wifi-good",
                   link_rtt_ms=120.0)
    assert (c.link_profile, c.link_rtt_ms) == ("wifi-good", 120.0)


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_one_episode_through_a_link_with_a_round_trip(tmp_path) -> None:
    """`--link-rtt 100`: the episode's requests cross the emulator at about 50 ms each way, and
    the result says so (rtt_ms, the link's own one-way median, the smoother's delay)."""
    assert smoother_binary().exists(), f"{smoother_binary()} missing: cargo build --release"
    ck = untrained_checkpoint(tmp_path / "tiny")
    logs = tmp_path / "logs"
    p = subprocess.run([str(REPO / "tether"), "eval", "--checkpoint", str(ck), "--task",
                        "pick_cube", "--episodes", "1", "--wordings", "original", "--timeout",
                        "4", "--noise-scale", "0", "--link-rtt", "100", "--flow-steps", "2",
                        "--log-dir", str(logs)],
                       cwd=REPO, capture_output=True, text=True, timeout=220)
    assert p.returncode == 0, f"exit {p.returncode}:\n{p.stdout[-2000:]}\n{p.stderr[-4000:]}"
    lines = p.stdout.strip().splitlines()
    assert "95% CI" in lines[0]                       # the human table first
    out = json.loads(lines[-1])
    assert (out["link"], out["link_rtt_ms"], out["noise_scale"]) == (None, 100.0, 0.0)
    # --flow-steps reached the served expert, and the JSON says what it used
    assert out["flow_steps"] == 2
    assert ", 2 steps, noise scale" in (logs / "action_expert.log").read_text()
    (cell,) = out["results"]
    assert (cell["task"], cell["wording"], cell["episodes"]) == ("pick_cube", "original", 1)
    assert cell["limit_violations"] == 0
    (ep,) = out["episodes"]
    assert ep["seed"] == 1000 and ep["rtt_ms"] == 100.0 and ep["chunks_received"] >= 1
    assert ep["link_up_bytes"] > 10_000                # camera JPEGs crossed the link
    assert 45.0 <= ep["link_one_way_ms_p50"] <= 150.0
    # the smoother measured at least the round trip: 100 ms is 3 steps at 30 Hz (-10 % jitter)
    assert ep["measured_delay_steps_p50"] is not None and ep["measured_delay_steps_p50"] >= 2.5
    # and how busy the host was beside it: measured (this test runs alone), in the JSON and
    # in the table's last column
    assert ep["other_cpu_cores"] is not None and ep["other_cpu_cores"] >= 0.0
    assert cell["other_cpu_cores_max"] == ep["other_cpu_cores"]
    assert "other CPU (max)" in lines[0]
    assert (logs / "link-pick_cube-original-1000.json").exists()
    assert not (logs / "link-pick_cube-warmup-1000.json").exists()   # the warm-up is direct
