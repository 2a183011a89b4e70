"""Typed, frozen gateway configuration that fails loudly on unknown keys.

Every platform's config is a frozen dataclass deriving from `GatewayConfig`; `from_dict` is the
one way to build one from a file or CLI mapping, so a typo ("contol_rate_hz") is an error with a
"did you mean" hint instead of a silently ignored key.
"""

from __future__ import annotations

import dataclasses
import difflib
from dataclasses import dataclass
from typing import Any, Mapping, TypeVar

C = TypeVar("C", bound="GatewayConfig")


class ConfigError(ValueError):
    """A gateway configuration is invalid (unknown key, bad value)."""


@dataclass(frozen=True)
class GatewayConfig:
    """Settings shared by every robot gateway."""

    robot_id: str = "robot0"
    # Rate of JointState publishing and of the command zero-order hold (Hz).
    control_rate_hz: float = 500.0
    # Nominal camera rate (Hz); platforms with hardware-timed cameras may ignore it.
    camera_rate_hz: float = 30.0
    cameras: bool = True
    jpeg_quality: int = 90

    def __post_init__(self) -> None:
        if not self.robot_id or any(c in self.robot_id for c in "/*$?# "):
            raise ConfigError(f"robot_id {self.robot_id!r} must be one non-empty key chunk")
        if not 1.0 <= self.control_rate_hz <= 10_000.0:
            raise ConfigError(f"control_rate_hz={self.control_rate_hz} outside [1, 10000]")
        if not 0.1 <= self.camera_rate_hz <= 240.0:
            raise ConfigError(f"camera_rate_hz={self.camera_rate_hz} outside [0.1, 240]")
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError(f"jpeg_quality={self.jpeg_quality} outside [1, 100]")

    @classmethod
    def from_dict(cls: type[C], values: Mapping[str, Any]) -> C:
        """Build from a mapping; unknown keys raise ConfigError naming the closest field."""
        fields = {f.name for f in dataclasses.fields(cls)}
        for key in values:
            if key not in fields:
                close = difflib.get_close_matches(key, sorted(fields), n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise ConfigError(
                    f"{cls.__name__}: unknown key {key!r}{hint} (known: {sorted(fields)})")
        return cls(**values)

    def replace(self: C, **changes: Any) -> C:
        return self.from_dict({**dataclasses.asdict(self), **changes})
