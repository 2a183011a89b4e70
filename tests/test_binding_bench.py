"""`tether bench binding` (bench/binding.py): both layouts train from the same start on real
rendered scene views, are scored on held-out scenes, and the run ends with the table, the plot
and a last-line JSON whose numbers are consistent; bad arguments and files are refused."""

from __future__ import annotations

import json
import subprocess
import sys

from conftest import REPO


def _bench(*args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "bench" / "binding.py"), *args],
                          capture_output=True, text=True, timeout=timeout, cwd=REPO)


def test_binding_bench_quick_run(tmp_path) -> None:
    views = tmp_path / "views.npz"
    r = subprocess.run([sys.executable, "-m", "tether_cli", "scene-views", "--scenes", "10",
                        "--seed", "70", "--out", str(views), "--no-progress"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "bench"
    r = _bench("--views", str(views), "--quick", "--batch", "4", "--image-size", "96",
               "--no-progress", "--out", str(out))
    assert r.returncode == 0, r.stderr[-3000:]
    last = json.loads(r.stdout.strip().splitlines()[-1])
    assert last["bench"] == "binding" and last["steps"] == 6
    assert [x["layout"] for x in last["results"]] == ["images_first", "text_first"]
    for res in last["results"]:
        assert [c["step"] for c in res["curve"]] == [0, 3, 6]
        f = res["final"]
        assert f["rows"] == 3, "1 held-out scene x 3 cubes"
        assert 0 <= f["named_point_acc"] <= f["named_point_on_a_cube"] <= 1
        assert 0 < f["named_cm_median"] < 100 and 0 < f["cubes_cm_median"] < 100
    assert "named_point_acc_ratio_text_first_over_images_first" in last or \
        last["results"][0]["final"]["named_point_acc"] == 0
    assert "| text_first | 6 |" in r.stdout
    assert (out / "binding.png").stat().st_size > 1000
    assert json.loads((out / "results.json").read_text()) == last


def test_binding_bench_refuses_bad_arguments_and_files(tmp_path) -> None:
    r = _bench("--layouts", "sideways", "--views", str(tmp_path / "x.npz"))
    assert r.returncode == 2 and "sideways" in r.stderr
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not an npz")
    r = _bench("--views", str(bad), "--quick")
    assert r.returncode == 2 and "bad.npz" in r.stderr
