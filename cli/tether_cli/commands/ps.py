"""Show the services started by `tether up`: state, pid, restarts, uptime, last error."""

from __future__ import annotations

import json
from pathlib import Path


def add_arguments(p) -> None:
    p.add_argument("--run-dir", type=Path, default=None,
                   help="where `tether up` writes its state (default: $TETHER_RUN_DIR, "
                        "$XDG_RUNTIME_DIR/tether or ./runs/tether)")
    p.add_argument("--json", action="store_true", help="print the state files as JSON")


def run(args) -> int:
    from tether_orchestration.state import format_table, read_states, run_dir

    states = read_states(args.run_dir or run_dir())
    if args.json:
        print(json.dumps(states, indent=2))
    elif not states:
        print("no tether up state found")
    else:
        print(format_table(states))
    return 0
