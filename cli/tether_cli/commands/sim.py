"""Run a MuJoCo sim gateway: `tether sim -- --embodiment aloha --robot-id aloha0 ...`.

Everything after `sim` is passed to `python -m tether_sim` (see `tether sim -- --help`).
"""

from __future__ import annotations

import os
import sys


def add_arguments(p) -> None:
    p.set_defaults(_passthrough=True)


def run(args) -> int:
    rest = [a for a in args._rest if a != "--"]
    os.execv(sys.executable, [sys.executable, "-m", "tether_sim", *rest])
