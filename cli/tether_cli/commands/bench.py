"""Benchmarks: `tether bench <name> [args]`. Each prints a human table and, as its last
line, one JSON object. The benchmarks live in bench/<name>.py; a name is listed with
hyphens (`closed-loop` runs bench/closed_loop.py) and accepted with either.
"""

from __future__ import annotations

import argparse
import os
import sys

from tether_cli.paths import ROOT


def _names() -> list[str]:
    return sorted(p.stem.replace("_", "-") for p in (ROOT / "bench").glob("*.py")
                  if not p.stem.startswith("_"))


def add_arguments(p) -> None:
    p.add_argument("name", nargs="?", help="benchmark name (omit to list them)")
    # Everything after the name goes to the benchmark, --help included (its own options).
    p.add_argument("args", nargs=argparse.REMAINDER,
                   help="the benchmark's arguments (`tether bench NAME --help` lists them)")
    p.set_defaults(_passthrough=True)


def run(args) -> int:
    names = _names()
    if not args.name:
        print("benchmarks:", ", ".join(names) if names else "(none yet)")
        return 0
    name = args.name.replace("_", "-")
    if name not in names:
        import difflib

        near = difflib.get_close_matches(args.name, names, n=1)
        hint = f"; did you mean {near[0]!r}?" if near else ""
        print(f"tether bench: unknown benchmark {args.name!r}{hint} (known: {', '.join(names)})",
              file=sys.stderr)
        return 2
    script = str(ROOT / "bench" / f"{name.replace('-', '_')}.py")
    rest = [a for a in [*args.args, *args._rest] if a != "--"]
    env = dict(os.environ, PYTHONPATH=str(ROOT / "bench"))
    os.execve(sys.executable, [sys.executable, script, *rest], env)
