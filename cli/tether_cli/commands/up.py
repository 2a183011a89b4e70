"""Start the services of one host of a deployment file, supervise them, stop them safely.

Services start in dependency order and each must become ready (its Zenoh liveliness token
`tether/alive/<service>/**`, or just "started") before the next one starts. Logs are
multiplexed with a per-service prefix. A crashed service is restarted per its restart policy.
Ctrl-C / SIGTERM stops everything in reverse dependency order (the smoother first, so the
robot holds before the policy goes away). `tether ps` shows the state.
"""

from __future__ import annotations

import socket
import sys
from pathlib import Path


def add_arguments(p) -> None:
    p.add_argument("file", type=Path, help="deployment file (orchestration/deployments/*.yaml)")
    p.add_argument("--host", default=None,
                   help="host of the file to run (default: the only host, or this machine's "
                        "hostname)")
    p.add_argument("--profile", default=None, help="profile of the file (default: 'default' "
                   "if the file has one, else every service)")
    p.add_argument("--run-dir", type=Path, default=None,
                   help="state + logs directory (default: $TETHER_RUN_DIR, "
                        "$XDG_RUNTIME_DIR/tether or ./runs/tether)")
    p.add_argument("--check", action="store_true",
                   help="validate the file and print the start order, start nothing")
    p.add_argument("--color", choices=["auto", "always", "never"], default="auto",
                   help="colour the log prefixes")


def run(args) -> int:
    from tether_orchestration import DeploymentError, LaunchError, load
    from tether_orchestration.state import run_dir
    from tether_orchestration.supervisor import Supervisor

    try:
        dep = load(args.file)
    except DeploymentError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    hosts = list(dep.model.hosts)
    host = args.host or (hosts[0] if len(hosts) == 1 else socket.gethostname())
    profile = args.profile or ("default" if "default" in dep.model.profiles else None)
    colour = {"auto": None, "always": True, "never": False}[args.color]
    try:
        sup = Supervisor(dep, host, profile, args.run_dir or run_dir(), colour=colour)
    except (LaunchError, DeploymentError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.check:
        print(f"{dep.path}: valid; host {host}, profile {profile or '(all)'}; start order:")
        for n in sup.order:
            p = sup.procs[n]
            print(f"  {n}: {' '.join(p.argv)}  [ready: {sup._ready_text(p)}]")
        return 0
    sup.install_signal_handlers()
    return sup.run()
