"""Zenoh JSON5 configs from deployment settings (keys as in zenoh-config 1.10.2).

Keys written (checked against zenoh-config 1.10.2 `src/lib.rs`, whose structs deny unknown
fields): `mode`, `listen/endpoints`, `connect/endpoints`, `scouting/multicast/enabled`, `scouting/gossip/enabled`,
`transport/link/tls/{root_ca_certificate, listen_private_key, listen_certificate, enable_mtls,
connect_private_key, connect_certificate, verify_name_on_connect}`,
`transport/auth/usrpwd/{user, password, dictionary_file}`, and `access_control/{enabled,
default_permission, rules, subjects, policies}`. Multicast scouting is written as disabled in
every file: tether only talks to endpoints it is given.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable

from tether_orchestration.deployment import ZenohSettings
from tether_orchestration.errors import DeploymentError


def build(z: ZenohSettings, resolve: Callable[[str], str] = str) -> dict:
    """The config as a dict; `resolve` turns deployment-relative paths into absolute ones."""
    conf: dict = {
        "mode": z.mode,
        "listen": {"endpoints": list(z.listen)},
        "connect": {"endpoints": list(z.connect)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": z.gossip}},
    }
    if z.tls is not None:
        t = z.tls
        tls: dict = {"root_ca_certificate": resolve(t.root_ca),
                     "verify_name_on_connect": t.verify_name_on_connect}
        if t.cert and t.key:
            # The same identity serves both directions: as a listener and when connecting.
            tls.update(listen_certificate=resolve(t.cert), listen_private_key=resolve(t.key),
                       connect_certificate=resolve(t.cert), connect_private_key=resolve(t.key))
        elif t.mtls:
            raise DeploymentError("tls.mtls needs this side's cert and key")
        tls["enable_mtls"] = t.mtls
        conf["transport"] = {"link": {"tls": tls}}
    if z.auth is not None:
        a = z.auth
        usrpwd: dict = {}
        if a.user:
            usrpwd["user"] = a.user
            if a.password_file:
                try:
                    usrpwd["password"] = Path(resolve(a.password_file)).read_text().splitlines()[0]
                except (OSError, IndexError) as e:
                    raise DeploymentError(f"auth.password_file {a.password_file}: {e}") from None
            elif a.password is not None:
                usrpwd["password"] = a.password
            else:
                raise DeploymentError(f"auth.user {a.user!r} needs password_file or password")
        if a.dictionary_file:
            usrpwd["dictionary_file"] = resolve(a.dictionary_file)
        conf.setdefault("transport", {})["auth"] = {"usrpwd": usrpwd}
    if z.access_control is not None:
        conf["access_control"] = z.access_control.model_dump(exclude_none=True)
    return conf


def write(conf: dict, path: Path) -> Path:
    """Write as JSON (valid JSON5), owner-only: it may hold a password."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        json.dump(conf, f, indent=2)
    os.replace(tmp, path)
    return path


def transport_env(z: ZenohSettings, config_path: Path) -> dict[str, str]:
    """The TETHER_ZENOH_* variables every tether process (Python and Rust) reads as defaults."""
    return {
        "TETHER_ZENOH_MODE": z.mode,
        "TETHER_ZENOH_CONNECT": ",".join(z.connect),
        "TETHER_ZENOH_LISTEN": ",".join(z.listen),
        "TETHER_ZENOH_CONFIG": str(config_path),
    }
