"""Create a development CA, the Zenoh router's TLS certificate and client certificates.

Writes ca.pem/ca.key, router.pem/router.key (SANs: --router-ip, --router-dns), one
<stem>.pem/.key/.password per client identity (default robot-aloha0 -> robot, gpu -> gpu) and
users.txt (the router's usrpwd dictionary). Private keys and passwords are owner-only files.
See docs/deployment.md for the remote set-up.
"""

from __future__ import annotations

from pathlib import Path


def add_arguments(p) -> None:
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--router-ip", action="append", default=None, metavar="IP",
                   help="IP address of the router in its certificate, repeatable "
                        "(default 127.0.0.1)")
    p.add_argument("--router-dns", action="append", default=None, metavar="NAME",
                   help="DNS name of the router in its certificate (default localhost)")
    p.add_argument("--client", action="append", default=None, metavar="CN=STEM",
                   help="client identity and file stem, repeatable "
                        "(default robot-aloha0=robot gpu=gpu)")
    p.add_argument("--days", type=int, default=365, help="validity in days")


def run(args) -> int:
    from tether_orchestration.certs import CertSpec, create

    clients = args.client or ["robot-aloha0=robot", "gpu=gpu"]
    pairs = [c.split("=", 1) if "=" in c else (c, c) for c in clients]
    spec = CertSpec(out=args.out, router_ips=tuple(args.router_ip or ["127.0.0.1"]),
                    router_dns=tuple(args.router_dns or ["localhost"]),
                    clients=tuple(cn for cn, _ in pairs), stems=tuple(s for _, s in pairs),
                    days=args.days)
    for path in create(spec):
        print(path)
    return 0
