"""Benchmarks: `tether bench <name> [args]`. Each prints a human table and, as its last
line, one JSON object. The benchmarks live in bench/<name>.py.
"""

from __future__ import annotations

import os
import sys

from tether_cli.paths import ROOT


def _names() -> list[str]:
    return sorted(p.stem for p in (ROOT / "bench").glob("*.py") if not p.stem.startswith("_"))


def add_arguments(p) -> None:
    p.add_argument("name", nargs="?", help="benchmark name (omit to list them)")
    p.set_defaults(_passthrough=True)


def run(args) -> int:
    names = _names()
    if not args.name:
        print("benchmarks:", ", ".join(names) if names else "(none yet)")
        return 0
    if args.name not in names:
        import difflib

        near = difflib.get_close_matches(args.name, names, n=1)
        hint = f"; did you mean {near[0]!r}?" if near else ""
        print(f"tether bench: unknown benchmark {args.name!r}{hint} (known: {', '.join(names)})",
              file=sys.stderr)
        return 2
    script = str(ROOT / "bench" / f"{args.name}.py")
    rest = [a for a in args._rest if a != "--"]
    env = dict(os.environ, PYTHONPATH=str(ROOT / "bench"))
    os.execve(sys.executable, [sys.executable, script, *rest], env)
