"""Configuration of the MuJoCo gateway (frozen, strict, with named presets)."""

from __future__ import annotations

import difflib
from dataclasses import dataclass

from tether_gateway import ConfigError, GatewayConfig

EMBODIMENTS = ("aloha", "ur5e")
# Task names per embodiment, known without compiling a scene (config validation is cheap).
TASKS = {"aloha": ("transfer_cube",),
         "ur5e": ("pick_cube", "pick_blue_cube", "pick_green_cube", "pick_red_cube")}


@dataclass(frozen=True)
class SimConfig(GatewayConfig):
    embodiment: str = "aloha"
    task: str = ""            # empty: the embodiment's default task
    seed: int = 0
    image_width: int = 224
    image_height: int = 224
    policy_rate_hz: float = 30.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.embodiment not in EMBODIMENTS:
            close = difflib.get_close_matches(self.embodiment, EMBODIMENTS, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ConfigError(f"unknown embodiment {self.embodiment!r}{hint} "
                              f"(known: {list(EMBODIMENTS)})")
        if self.task and self.task not in TASKS[self.embodiment]:
            close = difflib.get_close_matches(self.task, TASKS[self.embodiment], n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ConfigError(f"{self.embodiment} has no task {self.task!r}{hint} "
                              f"(known: {list(TASKS[self.embodiment])})")
        if not 250.0 <= self.control_rate_hz <= 2000.0:
            # The physics step is 1/control_rate; the servo gains are stable in this range.
            raise ConfigError(f"control_rate_hz={self.control_rate_hz} outside [250, 2000] "
                              "for the simulator")
        if self.seed < 0:
            raise ConfigError(f"seed={self.seed} must be >= 0")
        for name in ("image_width", "image_height"):
            if not 16 <= getattr(self, name) <= 1024:
                raise ConfigError(f"{name}={getattr(self, name)} outside [16, 1024]")


PRESETS = {
    "aloha": SimConfig(robot_id="aloha0", embodiment="aloha"),
    "ur5e": SimConfig(robot_id="ur5e0", embodiment="ur5e"),
}


def preset(name: str) -> SimConfig:
    try:
        return PRESETS[name]
    except KeyError:
        close = difflib.get_close_matches(name, PRESETS, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ConfigError(f"no preset {name!r}{hint} (known: {sorted(PRESETS)})") from None
