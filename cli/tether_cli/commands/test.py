"""Run every test: generated-schema freshness, golden vectors, Rust tests, Python tests.

Extra arguments after `--` go to pytest (e.g. `./tether test -- -k gateway -x`).
"""

from __future__ import annotations

import subprocess
import sys
import time

from tether_cli.paths import ROOT


def add_arguments(p) -> None:
    p.add_argument("--no-rust", action="store_true", help="skip cargo test")
    p.add_argument("--no-python", action="store_true", help="skip pytest")
    p.add_argument("pytest_args", nargs="*", help="arguments passed to pytest")


def _step(name: str, cmd: list[str]) -> bool:
    print(f"\n=== {name}: {' '.join(cmd)}", flush=True)
    t = time.monotonic()
    rc = subprocess.run(cmd, cwd=ROOT).returncode
    print(f"=== {name}: {'ok' if rc == 0 else f'FAILED (exit {rc})'} in "
          f"{time.monotonic() - t:.1f} s", flush=True)
    return rc == 0


def run(args) -> int:
    py = sys.executable
    ok = _step("schemas fresh", [py, "schemas/generate.py", "--check"])
    ok &= _step("golden vectors fresh", [py, "schemas/golden.py", "--check"])
    if not args.no_rust:
        ok &= _step("rust tests", ["cargo", "test", "--release", "--workspace"])
    if not args.no_python:
        # last, so that pytest's summary is the closing line of the run
        ok &= _step("python tests", [py, "-m", "pytest", *args.pytest_args])
    return 0 if ok else 1
