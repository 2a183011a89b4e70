"""Scripted chunk source (sinusoid or scripted pick): feeds the smoother without a policy.

Everything after `chunks` is passed to `python -m tether_sim.scripted` (`-- --help`).
"""

from __future__ import annotations

import os
import sys


def add_arguments(p) -> None:
    p.set_defaults(_passthrough=True)


def run(args) -> int:
    rest = [a for a in args._rest if a != "--"]
    os.execv(sys.executable, [sys.executable, "-m", "tether_sim.scripted", *rest])
