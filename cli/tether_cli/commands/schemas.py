"""Regenerate the code generated from schemas/proto and the golden vectors.

`--check` regenerates into a temporary directory and fails on any difference (CI does this).
"""

from __future__ import annotations

import subprocess
import sys

from tether_cli.paths import ROOT


def add_arguments(p) -> None:
    p.add_argument("--check", action="store_true", help="only check freshness")


def run(args) -> int:
    extra = ["--check"] if args.check else []
    rc = subprocess.run([sys.executable, "schemas/generate.py", *extra], cwd=ROOT).returncode
    rc |= subprocess.run([sys.executable, "schemas/golden.py", *extra], cwd=ROOT).returncode
    return rc
