"""What one closed-loop episode did, for a person to look at (`tether eval --traces`).

`EpisodeTrace` collects the gateway's joint states (thinned to `rate_hz`) and the objects'
poses at every status poll. `write` saves `<name>-trace.json` and `<name>.png`: the gripper
path seen from above among the objects' start positions, and heights and the gripper opening
over time. Why: a success rate and a closest distance say that an episode failed, not where
the arm went instead (the wrong cube, the average of the cubes, short of the bin).

Sim-only: the object poses are privileged `EpisodeStatus` fields and the tool point comes
from `tether_sim.ik.Kinematics`.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np

# Matplotlib colours for the scenes' objects; anything else is grey.
OBJECT_COLOURS = {"red_cube": "tab:red", "green_cube": "tab:green", "blue_cube": "tab:blue",
                  "bin": "dimgrey", "target_zone": "dimgrey"}


def _xyz(pose) -> list[float]:
    t = pose.translation
    return [float(t.x), float(t.y), float(t.z)]


class EpisodeTrace:
    """Thread-safe: `on_state` runs on the bus's callback thread, `on_status` on the poller."""

    def __init__(self, kin, status, rate_hz: float = 20.0, asked: str | None = None) -> None:
        self.kin = kin
        self.instruction = status.instruction
        self.asked = asked or status.instruction     # the wording the policy was given
        self.start = {o.name: {"pos": _xyz(o.pose), "half": [float(o.half_extents.x),
                                                              float(o.half_extents.y),
                                                              float(o.half_extents.z)]}
                      for o in status.objects}
        self.period = 1.0 / rate_hz
        self.t0 = time.monotonic()
        self.lock = threading.Lock()
        self.states: list[tuple[float, list[float]]] = []
        self.objects: list[tuple[float, dict[str, list[float]]]] = []

    def on_state(self, q) -> None:
        t = time.monotonic() - self.t0
        with self.lock:
            if not self.states or t - self.states[-1][0] >= self.period:
                self.states.append((t, [float(v) for v in q]))

    def on_status(self, status) -> None:
        t = time.monotonic() - self.t0
        with self.lock:
            self.objects.append((t, {o.name: _xyz(o.pose) for o in status.objects}))

    def to_dict(self) -> dict:
        with self.lock:
            states, objects = list(self.states), list(self.objects)
        tcp: dict[str, list[list[float]]] = {}
        grip: dict[str, list[float]] = {}
        if self.kin is not None:
            for i, arm in self.kin.arms.items():
                tcp[str(i)] = [[round(float(v), 4) for v in self.kin.fk(i, np.array(q))[0]]
                               for _, q in states]
                grip[str(i)] = [round(q[arm.gripper], 4) for _, q in states]
        return {"instruction": self.instruction, "asked": self.asked,
                "objects_start": self.start,
                "t": [round(t, 3) for t, _ in states], "q": [q for _, q in states],
                "tcp": tcp, "gripper": grip,
                "objects_t": [round(t, 3) for t, _ in objects],
                "objects": [o for _, o in objects]}

    def write(self, directory: Path, name: str, title: str) -> Path:
        """`<name>-trace.json` and `<name>.png` in `directory`; returns the PNG's path."""
        d = self.to_dict()
        directory.mkdir(parents=True, exist_ok=True)
        (directory / f"{name}-trace.json").write_text(json.dumps(d))
        png = directory / f"{name}.png"
        plot(d, png, title)
        return png


def plot(d: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.patches as patches
    import matplotlib.pyplot as plt

    fig, (top, side) = plt.subplots(1, 2, figsize=(11, 4.8))
    for name, o in d["objects_start"].items():
        (x, y, _), (hx, hy, _) = o["pos"], o["half"]
        top.add_patch(patches.Rectangle((x - hx, y - hy), 2 * hx, 2 * hy, fill=False,
                                        lw=1.5, color=OBJECT_COLOURS.get(name, "grey")))
        top.annotate(name, (x, y + hy), fontsize=7, ha="center", va="bottom")
    for arm, path_xyz in d["tcp"].items():
        p = np.array(path_xyz).reshape(-1, 3)
        if len(p):
            top.plot(p[:, 0], p[:, 1], lw=1, label=f"gripper {arm}")
            top.plot(p[0, 0], p[0, 1], "k^", ms=5)
            side.plot(d["t"], p[:, 2], label=f"gripper {arm} z")
    if d["objects"]:
        for name in d["objects"][0]:
            z = [o[name][2] for o in d["objects"] if name in o]
            if name.endswith("_cube"):
                side.plot(d["objects_t"][:len(z)], z, "--", lw=1,
                          color=OBJECT_COLOURS.get(name, "grey"), label=f"{name} z")
    twin = side.twinx()
    for arm, g in d["gripper"].items():
        twin.plot(d["t"], g, ":", lw=1, color="grey")
    twin.set_ylabel("gripper joint (dotted)")
    top.set_aspect("equal", adjustable="datalim")
    top.set_xlabel("x (m, robot base)")
    top.set_ylabel("y (m)")
    top.set_title("from above: gripper path, objects at the start")
    top.legend(fontsize=7, loc="best")
    side.set_xlabel("time since the smoother started (s)")
    side.set_ylabel("height (m)")
    side.legend(fontsize=7, loc="upper left")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
