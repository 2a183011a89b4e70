"""tether-orchestration: deployment files, the launcher, certificates, the link emulator."""

from tether_orchestration.deployment import Deployment, find_cycle, load
from tether_orchestration.errors import DeploymentError, LaunchError, OrchestrationError

__all__ = ["Deployment", "DeploymentError", "LaunchError", "OrchestrationError", "find_cycle",
           "load"]
