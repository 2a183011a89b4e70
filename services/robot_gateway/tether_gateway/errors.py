"""Typed errors of robot gateways."""

from __future__ import annotations


class GatewayError(Exception):
    """Base of robot-gateway errors."""


class NotStartedError(GatewayError):
    """An operation needs `start()` first (or came after `stop()`)."""

    def __init__(self, gateway: str, operation: str) -> None:
        super().__init__(f"{gateway}: {operation} needs a started gateway; call start() first")


class CommandRejected(GatewayError):
    """A joint command was refused (never applied); `reason` says why."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


class UnknownTaskError(GatewayError):
    """An episode reset named a task the gateway does not have."""

    def __init__(self, task: str, known: list[str]) -> None:
        self.task = task
        self.known = known
        super().__init__(f"unknown task {task!r}; known tasks: {known}")
