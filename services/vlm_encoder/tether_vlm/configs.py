"""Frozen-dataclass configuration helpers shared by tether's model packages.

A config file with a misspelt key must fail loudly, not silently fall back to a default:
`from_dict` rejects unknown keys and suggests the closest known one.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from typing import Any, TypeVar

C = TypeVar("C")


class ConfigError(ValueError):
    """A configuration dict or preset name is invalid."""


def _suggest(name: str, known: typing.Iterable[str]) -> str:
    close = difflib.get_close_matches(name, list(known), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def from_dict(cls: type[C], data: dict[str, Any], *, where: str = "") -> C:
    """Build the frozen dataclass `cls` from `data`; unknown keys raise ConfigError."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where or cls.__name__}: expected an object, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in fields:
            raise ConfigError(f"{where or cls.__name__}: unknown key {key!r}{_suggest(key, fields)}")
        hint = hints[key]
        # `Config | None`: the dataclass inside the Optional
        inner = [a for a in typing.get_args(hint) if a is not type(None)]
        if typing.get_origin(hint) in (typing.Union, types.UnionType) and len(inner) == 1:
            hint = inner[0]
        if dataclasses.is_dataclass(hint) and isinstance(value, dict):
            value = from_dict(hint, value, where=f"{where or cls.__name__}.{key}")
        elif typing.get_origin(hint) is tuple and isinstance(value, list):
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise ConfigError(f"{where or cls.__name__}: {e}") from None


def to_dict(cfg: Any) -> dict[str, Any]:
    """JSON-ready dict of a (nested) config dataclass; tuples become lists."""
    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        return v
    return conv(cfg)


def preset(presets: dict[str, C], name: str, kind: str) -> C:
    """Look up a named preset; a typo gets a suggestion."""
    try:
        return presets[name]
    except KeyError:
        raise ConfigError(f"unknown {kind} preset {name!r}{_suggest(name, presets)}; "
                          f"known: {', '.join(sorted(presets))}") from None
