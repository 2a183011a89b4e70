"""Run the Rust trajectory smoother: `tether smoother -- --robot-id aloha0 ...`.

Everything after `smoother` is passed to the `tether-smoother` binary (`-- --help`).
"""

from __future__ import annotations

import os

from tether_cli.paths import rust_bin


def add_arguments(p) -> None:
    p.set_defaults(_passthrough=True)


def run(args) -> int:
    exe = str(rust_bin("tether-smoother"))
    os.execv(exe, [exe, *[a for a in args._rest if a != "--"]])
