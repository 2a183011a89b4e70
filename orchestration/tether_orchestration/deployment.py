"""Deployment files: typed, frozen models of hosts, services and profiles, loaded from YAML.

Every model rejects unknown keys (`extra="forbid"`); a validation error names the file and the
line of the offending key, found by walking the YAML node tree (`yaml.compose`) along the
pydantic error location. Cross-references (depends_on, host, profile service names) are checked
after the schema, and a dependency cycle is reported with its members in order.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Annotated, Literal, Union

import yaml
from pydantic import (
    BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator,
)

from tether_orchestration.errors import DeploymentError

# Known service kinds: the launcher knows their command and liveliness service name.
KINDS = ("gateway", "smoother", "scripted", "vlm_encoder", "action_expert", "router", "link",
         "recorder")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# -- Zenoh settings (a typed subset of zenoh-config 1.10 that tether writes) -----------------
class Tls(_Strict):
    """Files of `transport/link/tls/*` (paths relative to the deployment file)."""

    root_ca: str
    cert: str | None = None  # this side's certificate (listen_ and connect_certificate)
    key: str | None = None   # its private key (listen_ and connect_private_key)
    mtls: bool = True        # enable_mtls: a peer without a CA-signed certificate is refused
    verify_name_on_connect: bool = True


class UsrPwd(_Strict):
    """`transport/auth/usrpwd`: the user this side presents, or (router) the accepted users."""

    user: str | None = None
    password: str | None = None       # development only; prefer password_file
    password_file: str | None = None  # first line is the password
    dictionary_file: str | None = None  # router: lines of `<user>:<password>`


class AclRule(_Strict):
    id: str
    key_exprs: list[str] = Field(min_length=1)
    messages: list[Literal["put", "delete", "declare_subscriber", "query", "declare_queryable",
                           "reply", "liveliness_token", "declare_liveliness_subscriber",
                           "liveliness_query"]] = Field(min_length=1)
    flows: list[Literal["ingress", "egress"]] | None = None
    permission: Literal["allow", "deny"]


class AclSubject(_Strict):
    id: str
    interfaces: list[str] | None = None
    cert_common_names: list[str] | None = None
    usernames: list[str] | None = None
    link_protocols: list[Literal["tcp", "udp", "tls", "quic", "ws", "unixsock-stream"]] | None = None


class AclPolicy(_Strict):
    id: str | None = None
    rules: list[str] = Field(min_length=1)
    subjects: list[str] = Field(min_length=1)


class AccessControl(_Strict):
    """Zenoh `access_control` (checked where the session runs: normally the router)."""

    enabled: bool = True
    default_permission: Literal["allow", "deny"] = "deny"
    rules: list[AclRule] = []
    subjects: list[AclSubject] = []
    policies: list[AclPolicy] = []


class ZenohSettings(_Strict):
    """Transport of a host (defaults for its services) or of one service (overrides)."""

    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[str] = []
    connect: list[str] = []
    tls: Tls | None = None
    auth: UsrPwd | None = None
    access_control: AccessControl | None = None
    # Gossip lets peers and routers learn each other's locators and connect directly; turn it
    # off where traffic must take a given path (e.g. through a link emulator).
    gossip: bool = True

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        for ep in v:
            if not re.fullmatch(r"(tcp|tls|udp|quic)/[^/]+:\d+", ep):
                raise ValueError(f"endpoint {ep!r} is not '<tcp|tls|udp|quic>/<addr>:<port>'")
        return v


class Host(_Strict):
    address: str = "127.0.0.1"  # informative: where the host is reached
    zenoh: ZenohSettings = ZenohSettings()


# -- services --------------------------------------------------------------------------------
class LivelinessReady(_Strict):
    """Ready once a token `tether/alive/<liveliness>/**` exists."""

    liveliness: str
    timeout_s: float = Field(default=60.0, gt=0)


class StartedReady(_Strict):
    """Ready as soon as the process runs (for services without a liveliness token)."""

    started: Literal[True] = True
    delay_s: float = Field(default=0.0, ge=0)


Readiness = Union[LivelinessReady, StartedReady, Literal["started"]]


class Restart(_Strict):
    policy: Literal["no", "on-failure", "always"] = "on-failure"
    max_restarts: int = Field(default=5, ge=0)
    backoff_s: float = Field(default=1.0, ge=0)      # first delay; doubles per restart
    backoff_max_s: float = Field(default=10.0, ge=0)

    @field_validator("policy", mode="before")
    @classmethod
    def _yaml_no(cls, v):
        # YAML 1.1 reads a bare `no` as false; accept it as the policy name.
        return "no" if v is False else v


class Service(_Strict):
    host: str
    kind: Literal[KINDS] | None = None  # type: ignore[valid-type]
    command: list[str] | None = Field(default=None, min_length=1)
    args: list[str] = []
    env: dict[str, str] = {}
    depends_on: list[str] = []
    ready: Readiness | None = None  # default: the kind's liveliness token, else "started"
    restart: Restart = Restart()
    stop_timeout_s: float = Field(default=5.0, gt=0)
    zenoh: ZenohSettings | None = None  # fields given here replace the host's

    @model_validator(mode="after")
    def _kind_or_command(self) -> "Service":
        if (self.kind is None) == (self.command is None):
            raise ValueError("give exactly one of `kind` or `command`")
        return self


class ServiceOverride(_Strict):
    """What a profile may change on a service."""

    args: list[str] | None = None
    extra_args: list[str] = []
    depends_on: list[str] | None = None
    env: dict[str, str] = {}
    restart: Restart | None = None
    ready: Readiness | None = None


class Profile(_Strict):
    description: str = ""
    services: list[str] | None = None  # None: every service; dependencies are added
    overrides: dict[str, ServiceOverride] = {}


class DeploymentModel(_Strict):
    version: Literal[1] = 1
    name: str
    description: str = ""
    hosts: dict[str, Host] = Field(min_length=1)
    services: dict[str, Annotated[Service, Field()]] = Field(min_length=1)
    profiles: dict[str, Profile] = {}


# -- loading ---------------------------------------------------------------------------------
_ENV = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}")


def expand_env(text: str, env: dict[str, str] | None = None) -> str:
    """`${NAME}` / `${NAME:-default}`; an unset NAME without default is an error."""
    env = os.environ if env is None else env

    def sub(m: re.Match) -> str:
        if m.group(1) in env:
            return env[m.group(1)]
        if m.group(2) is not None:
            return m.group(2)
        raise DeploymentError(f"${{{m.group(1)}}} is not set and has no default")

    return _ENV.sub(sub, text)


def _line_of(root: yaml.Node | None, loc: tuple) -> int | None:
    """1-based line of the YAML node at a pydantic error location (key line for mappings)."""
    node, line = root, None
    for part in loc:
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                if k.value == str(part):
                    line, node = k.start_mark.line + 1, v
                    break
            else:
                return line if line is not None else (node.start_mark.line + 1)
        elif isinstance(node, yaml.SequenceNode) and isinstance(part, int):
            if part >= len(node.value):
                return line
            node = node.value[part]
            line = node.start_mark.line + 1
        else:
            # pydantic adds union-member tags (e.g. 'LivelinessReady') that are not YAML keys
            continue
    return line


def _format_errors(path: Path, root: yaml.Node | None, err: ValidationError) -> str:
    out, seen = [], set()
    for e in err.errors():
        loc = tuple(p for p in e["loc"])
        line = _line_of(root, loc)
        where = ".".join(str(p) for p in loc)
        msg = "unknown key" if e["type"] == "extra_forbidden" else e["msg"]
        text = f"{path}:{line or '?'}: {where}: {msg}"
        if text not in seen:
            seen.add(text)
            out.append(text)
    return "\n".join(out)


class Deployment:
    """A validated deployment file; `plan(host, profile)` gives the services to run in order."""

    def __init__(self, model: DeploymentModel, path: Path) -> None:
        self.model, self.path = model, path
        self.base_dir = path.parent

    @property
    def name(self) -> str:
        return self.model.name

    def resolve_path(self, p: str) -> str:
        q = Path(os.path.expanduser(p))
        return str(q if q.is_absolute() else (self.base_dir / q).resolve())

    def topo_order(self, names: list[str] | None = None, profile: str | None = None) -> list[str]:
        """Dependencies first; ties keep file order. Assumes no cycle (checked on load)."""
        svcs = {n: self.service(n, profile) for n in self.model.services}
        wanted = set(names if names is not None else svcs)
        order: list[str] = []
        done: set[str] = set()

        def visit(n: str) -> None:
            if n in done:
                return
            done.add(n)
            for d in svcs[n].depends_on:
                if d in wanted:
                    visit(d)
            order.append(n)

        for n in svcs:
            if n in wanted:
                visit(n)
        return order

    def profile_services(self, profile: str | None) -> list[str]:
        """Service names of a profile, with everything they depend on (transitively)."""
        if profile is None:
            return list(self.model.services)
        prof = self.model.profiles.get(profile)
        if prof is None:
            known = ", ".join(self.model.profiles) or "(none)"
            raise DeploymentError(f"{self.path}: no profile {profile!r}; profiles: {known}")
        if prof.services is None:
            return list(self.model.services)
        out: set[str] = set()
        stack = list(prof.services)
        while stack:
            n = stack.pop()
            if n not in out:
                out.add(n)
                stack.extend(self.service(n, profile).depends_on)
        return [n for n in self.model.services if n in out]

    def service(self, name: str, profile: str | None) -> Service:
        """The service with the profile's overrides applied."""
        svc = self.model.services[name]
        prof = self.model.profiles.get(profile) if profile else None
        ov = prof.overrides.get(name) if prof else None
        if ov is None:
            return svc
        upd: dict = {"args": [*(ov.args if ov.args is not None else svc.args), *ov.extra_args],
                     "env": {**svc.env, **ov.env}}
        if ov.restart is not None:
            upd["restart"] = ov.restart
        if ov.ready is not None:
            upd["ready"] = ov.ready
        if ov.depends_on is not None:
            upd["depends_on"] = ov.depends_on
        return svc.model_copy(update=upd)

    def zenoh_for(self, name: str) -> ZenohSettings:
        """The host's Zenoh settings with the service's explicitly given fields on top."""
        svc = self.model.services[name]
        base = self.model.hosts[svc.host].zenoh
        if svc.zenoh is None:
            return base
        upd = {f: getattr(svc.zenoh, f) for f in svc.zenoh.model_fields_set}
        return base.model_copy(update=upd)


def _check_refs(model: DeploymentModel, path: Path, root: yaml.Node) -> None:
    errors = []
    for name, svc in model.services.items():
        if svc.host not in model.hosts:
            line = _line_of(root, ("services", name, "host"))
            errors.append(f"{path}:{line}: services.{name}.host: unknown host {svc.host!r} "
                          f"(hosts: {', '.join(model.hosts)})")
        for i, dep in enumerate(svc.depends_on):
            if dep not in model.services:
                line = _line_of(root, ("services", name, "depends_on", i))
                errors.append(f"{path}:{line}: services.{name}.depends_on: unknown service "
                              f"{dep!r}")
            elif dep == name:
                line = _line_of(root, ("services", name, "depends_on", i))
                errors.append(f"{path}:{line}: services.{name} depends on itself")
    for pname, prof in model.profiles.items():
        for i, s in enumerate(prof.services or []):
            if s not in model.services:
                line = _line_of(root, ("profiles", pname, "services", i))
                errors.append(f"{path}:{line}: profiles.{pname}.services: unknown service {s!r}")
        for s, ov in prof.overrides.items():
            if s not in model.services:
                line = _line_of(root, ("profiles", pname, "overrides", s))
                errors.append(f"{path}:{line}: profiles.{pname}.overrides: unknown service {s!r}")
            for i, dep in enumerate(ov.depends_on or []):
                if dep not in model.services:
                    line = _line_of(root, ("profiles", pname, "overrides", s, "depends_on", i))
                    errors.append(f"{path}:{line}: profiles.{pname}.overrides.{s}.depends_on: "
                                  f"unknown service {dep!r}")
    if errors:
        raise DeploymentError("\n".join(errors))
    cycle = find_cycle({n: s.depends_on for n, s in model.services.items()})
    if cycle:
        line = _line_of(root, ("services", cycle[0], "depends_on"))
        raise DeploymentError(f"{path}:{line}: dependency cycle: {' -> '.join(cycle)}")
    for pname, prof in model.profiles.items():
        graph = {n: (prof.overrides[n].depends_on if n in prof.overrides
                     and prof.overrides[n].depends_on is not None else s.depends_on)
                 for n, s in model.services.items()}
        cycle = find_cycle(graph)
        if cycle:
            line = _line_of(root, ("profiles", pname))
            raise DeploymentError(f"{path}:{line}: profile {pname}: dependency cycle: "
                                  f"{' -> '.join(cycle)}")


def find_cycle(graph: dict[str, list[str]]) -> list[str] | None:
    """One cycle as [a, b, ..., a], or None (iterative DFS with colours)."""
    colour = {n: 0 for n in graph}  # 0 new, 1 on stack, 2 done
    for start in graph:
        if colour[start]:
            continue
        stack: list[tuple[str, int]] = [(start, 0)]
        path: list[str] = []
        while stack:
            n, i = stack.pop()
            if i == 0:
                colour[n] = 1
                path.append(n)
            deps = [d for d in graph[n] if d in graph]
            if i < len(deps):
                stack.append((n, i + 1))
                d = deps[i]
                if colour[d] == 1:
                    return path[path.index(d):] + [d]
                if colour[d] == 0:
                    stack.append((d, 0))
            else:
                colour[n] = 2
                path.pop()
    return None


def load(path: str | Path, env: dict[str, str] | None = None) -> Deployment:
    """Read, expand `${VAR:-default}`, validate; raise DeploymentError with file:line."""
    path = Path(path)
    try:
        text = expand_env(path.read_text(), env)
    except OSError as e:
        raise DeploymentError(f"{path}: {e.strerror}") from None
    try:
        root = yaml.compose(text)
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise DeploymentError(f"{path}: not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise DeploymentError(f"{path}: a deployment file is a mapping (hosts, services, ...)")
    try:
        model = DeploymentModel.model_validate(data)
    except ValidationError as e:
        raise DeploymentError(_format_errors(path, root, e)) from None
    _check_refs(model, path, root)
    return Deployment(model, path)
