"""`python -m tether_sim`: run the MuJoCo robot gateway as a process."""

from __future__ import annotations

import argparse
import logging
import sys

import tether_sim  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from tether_bus import TransportConfig, TransportConfigError, add_transport_args
from tether_gateway import ConfigError, GatewayError, serve, setup_logging

from tether_sim.config import EMBODIMENTS, TASKS, SimConfig

log = logging.getLogger("tether.sim")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    tasks = "; ".join(f"{e}: {', '.join(t)}" for e, t in TASKS.items())
    p = argparse.ArgumentParser(
        prog="python -m tether_sim",
        description="MuJoCo robot gateway: joint state, commands, cameras, describe and "
                    "episode control over Zenoh.")
    p.add_argument("--robot-id", required=True, help="robot id in key expressions (aloha0)")
    p.add_argument("--embodiment", required=True, choices=EMBODIMENTS)
    p.add_argument("--task", default="", help=f"scene task (default per embodiment): {tasks}")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode's reset")
    p.add_argument("--no-cameras", action="store_true", help="do not render or publish frames")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: run until SIGTERM/SIGINT)")
    p.add_argument("--control-rate", type=float, default=500.0, metavar="HZ")
    p.add_argument("--camera-rate", type=float, default=30.0, metavar="HZ")
    add_transport_args(p)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    setup_logging()
    try:
        cfg = SimConfig(robot_id=args.robot_id, embodiment=args.embodiment, task=args.task,
                        seed=args.seed, cameras=not args.no_cameras,
                        control_rate_hz=args.control_rate, camera_rate_hz=args.camera_rate)
        transport = TransportConfig.from_args(args)
    except (ConfigError, TransportConfigError) as e:
        log.error("bad configuration: %s", e)
        return 2
    from tether_sim.gateway import MujocoGateway   # after MUJOCO_GL is set

    try:
        serve(MujocoGateway(cfg), transport, duration_s=args.duration)
    except GatewayError as e:
        log.error("gateway %s failed: %s", cfg.robot_id, e)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
