"""tether-gateway: the contract every robot platform implements, served over Zenoh.

`RobotGateway` (lifecycle + safety clamping), optional `EpisodeControl`, `GatewayNode` (the
Zenoh side), `serve` (a process's main loop), `GatewayConfig` (typed, frozen, strict).
"""

from tether_gateway.config import ConfigError, GatewayConfig
from tether_gateway.description import DescriptionError, check_description, description_problems
from tether_gateway.errors import CommandRejected, GatewayError, NotStartedError, UnknownTaskError
from tether_gateway.gateway import CameraFrame, EpisodeControl, JointSample, RobotGateway
from tether_gateway.node import GatewayNode, NodeStats, encode_jpeg
from tether_gateway.observation import ObservationCollector, ObservationTimeout
from tether_gateway.runner import serve, setup_logging

__all__ = [
    "ObservationCollector", "ObservationTimeout",
    "CameraFrame", "CommandRejected", "ConfigError", "DescriptionError", "EpisodeControl",
    "GatewayConfig", "GatewayError", "GatewayNode", "JointSample", "NodeStats",
    "NotStartedError", "RobotGateway", "UnknownTaskError", "check_description",
    "description_problems", "encode_jpeg", "serve", "setup_logging",
]
