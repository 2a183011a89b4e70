"""Typed errors of the bus helpers."""

from __future__ import annotations


class BusError(Exception):
    """Base of tether bus errors."""


class PayloadError(BusError):
    """A received payload was rejected (wrong/missing schema tag or undecodable bytes)."""

    def __init__(self, key_expr: str, expected: str, reason: str) -> None:
        self.key_expr = key_expr
        self.expected = expected
        self.reason = reason
        super().__init__(f"rejected payload on {key_expr!r}: expected {expected}: {reason}")


class QueryTimeout(BusError):
    def __init__(self, key_expr: str, timeout_s: float) -> None:
        self.key_expr = key_expr
        super().__init__(f"no reply on {key_expr!r} within {timeout_s:.3f} s")


class RemoteError(BusError):
    """The queryable answered with a tether.v1.Error."""

    def __init__(self, key_expr: str, error) -> None:  # error: tether.v1.Error
        from tether_schemas import ErrorCode

        self.key_expr = key_expr
        self.error = error
        super().__init__(f"{key_expr}: {ErrorCode.Name(error.code)}: {error.message}")
