"""`tether bench closed-loop` (bench/closed_loop.py): the run plan, the per-cell rows (success
rate, Wilson 95 % interval, median time to success), the table, the plot and the last-line
JSON from real EpisodeResult records; argument validation; and one real smoke run through the
whole stack (gateway, VLM encoder, action expert, link emulator at 200 ms round trip, Rust
smoother `--method rtc_identity`) on an untrained checkpoint.

The smoke run needs the release smoother ($CARGO_TARGET_DIR/release/tether-smoother); without
it the test fails (it does not skip).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
from conftest import REPO, untrained_checkpoint

sys.path.insert(0, str(REPO / "bench"))
import closed_loop as cl  # noqa: E402  (bench/closed_loop.py)

from tether_training.evaluate import EpisodeResult, LinkSpec  # noqa: E402
from tether_training.procs import smoother_binary  # noqa: E402


def _ep(method: str, rtt: float | None, seed: int, tts: float | None, **kw) -> EpisodeResult:
    return EpisodeResult("pick_cube", "original", "pick up the red cube", seed, tts is not None,
                         tts, method=method, rtt_ms=rtt, **kw)


EPISODES = [
    # sync at 0 ms: 2 of 3 (4.0 s, 6.0 s)
    _ep("sync", 0.0, 1000, 4.0, chunks_received=20, measured_delay_steps_p50=4.0,
        link_one_way_ms_p50=0.4, link_up_bytes=300_000),
    _ep("sync", 0.0, 1001, None, chunks_received=30, measured_delay_steps_p50=5.0,
        link_one_way_ms_p50=0.6, link_up_bytes=400_000),
    _ep("sync", 0.0, 1002, 6.0, chunks_received=25, measured_delay_steps_p50=6.0,
        link_one_way_ms_p50=0.5, link_up_bytes=350_000),
    # rtc at 200 ms: 3 of 3 (5.0, 7.5, 9.0 s)
    _ep("rtc_identity", 200.0, 1000, 9.0, chunks_received=40, measured_delay_steps_p50=11.0,
        link_one_way_ms_p50=101.0, stale_chunks=1),
    _ep("rtc_identity", 200.0, 1001, 5.0, chunks_received=42, measured_delay_steps_p50=12.0,
        link_one_way_ms_p50=99.0),
    _ep("rtc_identity", 200.0, 1002, 7.5, chunks_received=38, measured_delay_steps_p50=13.0,
        link_one_way_ms_p50=103.0),
    # naive at 200 ms: 0 of 1
    _ep("naive", 200.0, 1000, None, chunks_received=10),
    # rtc at 0 ms (listed last on purpose: rows sort by delay, then method order)
    _ep("rtc_identity", 0.0, 1000, 3.0, chunks_received=33),
]


def _row(rows, method, delay):
    (r,) = [r for r in rows if r["method"] == method and r["delay_ms"] == delay]
    return r


# ----------------------------------------------------------------------------- pure logic


def test_method_names_map_to_smoother_methods() -> None:
    assert [cl.smoother_method(m) for m in cl.METHODS] == ["sync", "naive", "rtc_identity"]
    assert cl.smoother_method("rtc", "rtc_vjp") == "rtc_vjp"
    assert [cl.bench_method(m) for m in ("sync", "naive", "rtc_identity", "rtc_vjp")] == \
        ["sync", "naive", "rtc", "rtc"]
    with pytest.raises(ValueError, match="unknown method"):
        cl.smoother_method("hard")


def test_link_spec_injects_half_the_round_trip_each_way() -> None:
    a = LinkSpec(profile="none", rtt_ms=200.0, jitter_frac=0.1, seed=7).argv()
    assert a == ["--profile", "none", "--seed", "7", "--delay-ms", "100", "--jitter-ms", "10"]
    assert "--delay-ms" not in LinkSpec(profile="wifi-good").argv()   # the profile's own delay


def test_plan_is_paired_and_rotated() -> None:
    seeds = [1000, 1001, 1002, 1003]
    p = cl.plan(["pick_cube"], seeds, [0.0, 200.0], ["sync", "naive", "rtc"])
    assert len(p) == 4 * 6
    # every configuration sees every seed exactly once (paired comparison)
    per_cfg = Counter((d, m) for _, _, d, m in p)
    assert set(per_cfg.values()) == {4} and len(per_cfg) == 6
    for d, m in per_cfg:
        assert sorted(s for _, s, dd, mm in p if (dd, mm) == (d, m)) == seeds
    # all configurations of a seed before the next seed, order rotated by one per seed
    assert [s for _, s, _, _ in p] == [s for s in seeds for _ in range(6)]
    first = [(d, m) for _, s, d, m in p if s == 1000]
    second = [(d, m) for _, s, d, m in p if s == 1001]
    assert first[0] == (0.0, "sync") and second == first[1:] + first[:1]


def test_summarize_rows() -> None:
    rows = cl.summarize(EPISODES)
    assert [(r["delay_ms"], r["method"]) for r in rows] == \
        [(0.0, "sync"), (0.0, "rtc"), (200.0, "naive"), (200.0, "rtc")]
    s = _row(rows, "sync", 0.0)
    assert (s["episodes"], s["successes"], s["success_rate"]) == (3, 2, 0.6667)
    assert s["ci95"] == [0.2077, 0.9385]               # Wilson 2/3, worked by hand
    assert s["time_to_success_s"] == 5.0               # median of 4.0 and 6.0
    assert s["times_to_success_s"] == [4.0, 6.0] and s["seeds"] == [1000, 1001, 1002]
    assert s["smoother_method"] == "sync" and s["chunks_received_mean"] == 25.0
    assert s["measured_delay_steps_p50"] == 5.0 and s["link_one_way_ms_p50"] == 0.5
    r = _row(rows, "rtc", 200.0)
    assert (r["successes"], r["success_rate"], r["ci95"]) == (3, 1.0, [0.4385, 1.0])
    assert r["time_to_success_s"] == 7.5 and r["smoother_method"] == "rtc_identity"
    assert r["stale_chunks"] == 1 and r["limit_violations"] == 0
    n = _row(rows, "naive", 200.0)
    assert n["time_to_success_s"] is None and n["ci95"] == [0.0, 0.7935]
    assert n["measured_delay_steps_p50"] is None and n["link_one_way_ms_p50"] is None


def test_direct_cells_are_their_own_rows(tmp_path) -> None:
    """Episodes without the link emulator (rtt_ms None) are not merged into the 0 ms cells:
    `direct` rows come first, with delay_ms 0 and link false, in the table, plot and JSON."""
    direct = [_ep("rtc_identity", None, 1000, 2.0, chunks_received=35),
              _ep("rtc_identity", None, 1001, None, chunks_received=36)]
    rows = cl.summarize(EPISODES + direct)
    assert [(cl.row_label(r), r["method"]) for r in rows] == \
        [("direct", "rtc"), ("0", "sync"), ("0", "rtc"), ("200", "naive"), ("200", "rtc")]
    d, z = rows[0], _row(rows[1:], "rtc", 0.0)
    assert (d["delay_ms"], d["link"], d["episodes"], d["successes"]) == (0.0, False, 2, 1)
    assert d["seeds"] == [1000, 1001] and d["link_one_way_ms_p50"] is None
    assert (z["link"], z["episodes"], z["seeds"]) == (True, 1, [1000])   # not merged
    t = cl.table(rows).splitlines()
    assert t[1].split()[:3] == ["pick_cube", "rtc", "(rtc_identity)"] and " direct " in t[1]
    assert cl.plot(rows, tmp_path / "p.png", timeout_s=30.0)
    out = json.loads(json.dumps(cl.result_json(rows, EPISODES + direct, {}, [])))
    _check_schema(out)
    assert [e["link"] for e in out["episodes"]][-3:] == [True, False, False]


def test_table_json_and_plot(tmp_path) -> None:
    rows = cl.summarize(EPISODES)
    t = cl.table(rows).splitlines()
    assert len(t) == 1 + len(rows)
    assert "95% CI" in t[0] and "t_success med" in t[0]
    assert "rtc (rtc_identity)" in t[-1] and "[0.44, 1.00]" in t[-1] and "7.5 s" in t[-1]
    assert "[0.00, 0.79]" in t[3] and " - " in t[3]     # naive: no success, no time
    png = cl.plot(rows, tmp_path / "closed_loop.png", timeout_s=30.0)
    assert Path(png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out = json.loads(json.dumps(cl.result_json(rows, EPISODES, {"episodes": 3}, [png])))
    _check_schema(out)
    assert [e["bench_method"] for e in out["episodes"]][3:] == ["rtc", "rtc", "rtc", "naive", "rtc"]
    assert out["episodes"][3]["delay_ms"] == 200.0


def _check_schema(out: dict) -> None:
    assert set(out) >= {"results", "config", "plots", "episodes"}
    for r in out["results"]:
        for key, typ in (("task", str), ("method", str), ("delay_ms", float),
                         ("success_rate", float), ("ci95", list), ("episodes", int),
                         ("successes", int)):
            assert isinstance(r[key], typ), (key, r[key])
        assert r["method"] in cl.METHODS
        lo, hi = r["ci95"]
        assert 0.0 <= lo <= r["success_rate"] <= hi <= 1.0
        assert r["success_rate"] == round(r["successes"] / r["episodes"], 4)
        t = r["time_to_success_s"]
        assert (t is None) == (r["successes"] == 0)
        assert t is None or t > 0


# ----------------------------------------------------------------------------- arguments


def _ck(tmp_path) -> Path:
    d = tmp_path / "ck"
    d.mkdir()
    (d / "config.json").write_text("{}")     # enough for the argument check (not served)
    return d


@pytest.mark.parametrize("argv, message", [
    (["--episodes", "0"], "--episodes 0: at least 1"),
    (["--timeout", "0"], "--timeout 0.0: must be > 0"),
    (["--delays", "0,abc"], "comma-separated round-trip ms, or 'direct'"),
    (["--delays", "direct,direct"], "must not repeat"),
    (["--delays", "0,-100"], "round-trip delays >= 0"),
    (["--delays", ""], "round-trip delays >= 0"),
    (["--methods", "rtc,hard"], "unknown ['hard']"),
    (["--methods", "rtc,rtc"], "must not repeat"),
    (["--task", "pick_cube", "--task", "stack_cubes"], "unknown task 'stack_cubes'"),
    (["--rtc-method", "hard"], "invalid choice: 'hard'"),
    (["--noise-scale", "-1"], "--noise-scale -1.0: must be finite and >= 0"),
    (["--noise-scale", "nan"], "--noise-scale nan: must be finite and >= 0"),
])
def test_argument_errors(argv, message, tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as e:
        cl.parse_args(["--checkpoint", str(_ck(tmp_path)), *argv])
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_missing_checkpoint_says_how_to_train(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.setattr(cl, "DEFAULT_CHECKPOINT", tmp_path / "checkpoints" / "ur5e")
    with pytest.raises(SystemExit) as e:
        cl.parse_args([])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "no checkpoint at" in err and "./tether train" in err
    with pytest.raises(SystemExit):
        cl.parse_args(["--checkpoint", str(tmp_path)])          # exists, but no config.json
    assert "not a checkpoint directory" in capsys.readouterr().err


def test_defaults_and_quick(tmp_path) -> None:
    ck = _ck(tmp_path)
    a = cl.parse_args(["--checkpoint", str(ck)])
    assert (a.tasks, a.episodes, a.timeout, a.seed) == (["pick_cube"], 10, 30.0, 1000)
    assert (a.delay_list, a.method_list, a.rtc_method) == ([0.0, 200.0], list(cl.METHODS),
                                                           "rtc_identity")
    q = cl.parse_args(["--checkpoint", str(ck), "--quick", "--methods", "rtc", "--delays", "200"])
    assert (q.episodes, q.timeout, q.method_list, q.delay_list) == (1, cl.QUICK_TIMEOUT_S,
                                                                    ["rtc"], [200.0])
    d = cl.parse_args(["--checkpoint", str(ck), "--delays", "direct,0,200"])
    assert d.delay_list == [None, 0.0, 200.0]
    assert [x for _, _, x, _ in cl.plan(["pick_cube"], [1000], d.delay_list, ["rtc"])] == \
        [None, 0.0, 200.0]
    q = cl.parse_args(["--checkpoint", str(ck), "--quick", "--episodes", "2", "--timeout", "5"])
    assert (q.episodes, q.timeout) == (2, 5.0)
    assert a.noise_scale is None                    # the checkpoint's own
    assert cl.parse_args(["--checkpoint", str(ck), "--noise-scale", "0"]).noise_scale == 0.0


def test_listed_by_tether_bench() -> None:
    out = subprocess.run([sys.executable, "-m", "tether_cli", "bench"], cwd=REPO,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "closed-loop" in out.stdout and "rtc" in out.stdout


# ----------------------------------------------------------------------------- smoke run


@pytest.mark.slow
@pytest.mark.timeout(200)
def test_quick_run_through_the_link(tmp_path) -> None:
    """One rtc episode at 200 ms round trip and one without the link (`direct`) on an untrained
    checkpoint, through `./tether`. Cameras at 10 Hz: rendering two llvmpipe views at 30 Hz
    costs most of a core here."""
    assert smoother_binary().exists(), f"{smoother_binary()} missing: cargo build --release"
    ck = untrained_checkpoint(tmp_path / "tiny")
    out_dir = tmp_path / "bench"
    t0 = time.monotonic()
    p = subprocess.run([str(REPO / "tether"), "bench", "closed-loop", "--quick", "--methods",
                        "rtc", "--delays", "direct,200", "--timeout", "5", "--camera-rate", "10",
                        "--noise-scale", "0", "--checkpoint", str(ck),
                        "--out", str(out_dir)], cwd=REPO, capture_output=True, text=True,
                       timeout=190)
    wall = time.monotonic() - t0
    assert p.returncode == 0, f"exit {p.returncode}:\n{p.stdout[-2000:]}\n{p.stderr[-4000:]}"
    lines = p.stdout.strip().splitlines()
    out = json.loads(lines[-1])
    assert "95% CI" in lines[0]                      # the human table comes first
    _check_schema(out)
    direct, row = out["results"]
    assert (row["task"], row["method"], row["smoother_method"], row["delay_ms"], row["link"]) == \
        ("pick_cube", "rtc", "rtc_identity", 200.0, True)
    # the direct cell: same scene, no emulator, so no link report and a shorter delay
    assert (direct["delay_ms"], direct["link"], direct["seeds"]) == (0.0, False, [1000])
    assert direct["measured_delay_steps_p50"] < row["measured_delay_steps_p50"]
    assert direct["chunks_received_mean"] >= 1 and direct["link_one_way_ms_p50"] is None
    assert direct["limit_violations"] == 0
    assert direct["other_cpu_cores_max"] is not None and row["other_cpu_cores_max"] is not None
    assert not list((out_dir / "logs").glob("link-pick_cube-rtc_identity-direct-*"))
    assert row["episodes"] == 1 and row["seeds"] == [1000]
    assert row["limit_violations"] == 0
    # the episode ran through the link: the smoother received chunks, the requests (camera
    # JPEGs) crossed the emulator, which delayed them by ~100 ms each way
    (ep,) = [e for e in out["episodes"] if e["link"]]
    assert ep["chunks_received"] >= 1 and row["chunks_received_mean"] >= 1
    assert ep["link_up_bytes"] > 10_000
    assert 90.0 <= row["link_one_way_ms_p50"] <= 200.0
    # and the smoother measured at least the injected round trip (6 steps at 30 Hz, -10 %)
    assert row["measured_delay_steps_p50"] is not None and row["measured_delay_steps_p50"] >= 5
    # the smoother's log shows the chunks arriving: executed, or (when the loaded host makes
    # inference + link exceed H - s = 22 steps) dropped as stale; both came through the link
    (sm_log,) = (out_dir / "logs").glob("smoother-pick_cube-rtc_identity-200ms-1000.log")
    text = sm_log.read_text(errors="replace")
    assert "chunk available, running" in text or "stale chunk dropped" in text, text[-3000:]
    assert json.loads((out_dir / "results.json").read_text()) == out
    # --noise-scale reached the action expert (deterministic sampling)
    assert out["config"]["noise_scale"] == 0.0
    assert "noise scale 0," in (out_dir / "logs" / "action_expert.log").read_text(errors="replace")
    assert (out_dir / "closed_loop.png").read_bytes()[:4] == b"\x89PNG"
    assert "[2/2]" in p.stderr                        # progress
    print(f"smoke run: {wall:.0f} s wall\n" + "\n".join(lines))
