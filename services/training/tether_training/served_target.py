"""The VLM target the expert sampled each chunk with, against the sim's true target
(`tether eval --traces`).

The action expert writes one JSON line per chunk with `--target-log` (`ServiceConfig.
target_log`): wall time, robot, step and the target (x, y metres in the base frame, then the
quarter-turn yaw features). An episode's lines are those of its robot between its start and
end. Against the named object's true position this splits a miss into the target's error
(what the VLM told the expert) and the expert's (how it acted on it): session 17's policy
closed 2-10 cm short of the cube while its token was 2.5 cm off on held-out start views.
"""

from __future__ import annotations

import json
import statistics
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class ServedTargets:
    """Over one episode's chunks before the first close (all of them if it never closed)."""
    chunks: int                    # chunks served with a target before the first close
    error_first_m: float           # horizontal error of the first chunk's target
    error_median_m: float          # median horizontal error
    along_median_m: float | None   # median error along the tool's travel (< 0: short of it)
    # median error of the served quarter-turn yaw against the object's (0-45 deg; a guess
    # scores 22.5), when the true yaw is given
    yaw_median_deg: float | None = None


def yaw_error_deg(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """|quarter-turn yaw difference| in degrees (0-45) between rows of (cos 4y, sin 4y): the
    target's yaw features, which a cube's quarter-turn symmetry leaves defined modulo 90 deg
    (`demonstrator.grasp_yaw` wraps the same way)."""
    from tether_sim.demonstrator import grasp_yaw

    a = np.arctan2(pred[:, 1], pred[:, 0]) / 4
    b = np.arctan2(true[:, 1], true[:, 0]) / 4
    return np.degrees(np.abs(grasp_yaw(a - b)))


def read_lines(path: Path, robot: str, t0_wall: float, t1_wall: float) -> list[dict]:
    """The log's lines for `robot` served between the two wall times; malformed lines are
    skipped (a line cut off by a stopping service)."""
    out = []
    if not Path(path).exists():
        return out
    for raw in Path(path).read_text(encoding="utf-8").splitlines():
        try:
            line = json.loads(raw)
            t, target = float(line["t_wall"]), line["target"]
        except (ValueError, KeyError, TypeError):
            continue
        if line.get("robot") == robot and t0_wall <= t <= t1_wall and len(target) == 4:
            out.append(line)
    return out


def summarise(lines: list[dict], true_xy, travel_from_xy=None,
              first_close_wall: float | None = None,
              true_yaw: float | None = None) -> ServedTargets | None:
    """Errors of the lines' (x, y) against `true_xy`; `along` relative to the travel from
    `travel_from_xy` (the tool's start) to the target; the yaw features against `true_yaw`
    (rad). None without lines."""
    if first_close_wall is not None:
        lines = [ln for ln in lines if float(ln["t_wall"]) <= first_close_wall]
    if not lines:
        return None
    true_xy = np.asarray(true_xy, float)
    d = np.array([ln["target"][:2] for ln in lines], float) - true_xy
    err = np.hypot(d[:, 0], d[:, 1])
    along = None
    if travel_from_xy is not None:
        travel = true_xy - np.asarray(travel_from_xy, float)
        n = float(np.hypot(*travel))
        if n >= 0.01:
            along = float(statistics.median(d @ (travel / n)))
    yaw = None
    if true_yaw is not None:
        feats = np.array([ln["target"][2:] for ln in lines], float)
        true = np.tile([np.cos(4 * true_yaw), np.sin(4 * true_yaw)], (len(feats), 1))
        yaw = float(statistics.median(yaw_error_deg(feats, true)))
    return ServedTargets(len(lines), float(err[0]), float(statistics.median(err)), along, yaw)
