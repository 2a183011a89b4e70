"""The key-expression catalogue (schemas/topics.yaml), shared with the Rust side."""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import yaml

_PLACEHOLDER = re.compile(r"\{(\w+)\}")


@dataclass(frozen=True)
class Topic:
    name: str
    key: str                  # template, e.g. "tether/{robot}/state"
    kind: str                 # publish | queryable | liveliness
    type: str                 # schema name of the payload (request, for queryables)
    reply_type: str
    rate_hz: float
    reliability: str
    congestion: str
    priority: str
    express: bool
    doc: str

    def placeholders(self) -> list[str]:
        return _PLACEHOLDER.findall(self.key)

    def format(self, **values: str) -> str:
        """Concrete key expression; every placeholder must be given and be one chunk."""
        missing = [p for p in self.placeholders() if p not in values]
        if missing:
            raise KeyError(f"topic {self.name!r} ({self.key}) needs {missing}")
        for p, v in values.items():
            if not v or any(c in str(v) for c in "/*$?#"):
                raise ValueError(f"topic {self.name!r}: {p}={v!r} is not a single key chunk")
        return self.key.format(**values)


def _catalogue_path() -> Path:
    here = Path(__file__).resolve().parent
    for p in (here / "topics.yaml", here.parent.parent / "topics.yaml"):
        if p.exists():
            return p
    raise FileNotFoundError("schemas/topics.yaml not found next to tether_schemas")


@cache
def catalogue() -> dict[str, Topic]:
    raw = yaml.safe_load(_catalogue_path().read_text())
    fields = set(Topic.__dataclass_fields__) - {"name"}
    out = {}
    for name, spec in raw["keys"].items():
        unknown = set(spec) - fields
        if unknown:
            raise ValueError(f"topics.yaml: key {name!r} has unknown fields {sorted(unknown)}")
        spec = {"reply_type": "", **spec}
        out[name] = Topic(name=name, **spec)
    return out


def topic(name: str) -> Topic:
    try:
        return catalogue()[name]
    except KeyError:
        raise KeyError(f"no topic {name!r} in topics.yaml; known: {sorted(catalogue())}") from None


def key(name: str, **values: str) -> str:
    """Shorthand: key("state", robot="aloha0") -> "tether/aloha0/state"."""
    return topic(name).format(**values)
