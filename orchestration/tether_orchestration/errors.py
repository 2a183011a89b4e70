"""Typed errors of the orchestration library (binaries add context and exit codes)."""

from __future__ import annotations


class OrchestrationError(Exception):
    """Base of tether orchestration errors."""


class DeploymentError(OrchestrationError):
    """A deployment file is invalid; the message names the file and line."""


class LaunchError(OrchestrationError):
    """A service could not be started or did not become ready."""
