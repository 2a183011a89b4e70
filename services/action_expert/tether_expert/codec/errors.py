"""Typed errors of the embodiment codec."""

from __future__ import annotations


class CodecError(ValueError):
    """An EmbodimentDescription, robot model, state or chunk does not fit the codec.

    The message always names what was wrong and where (field, joint, frame, shape), because the
    description comes over the network from a robot gateway whose author has to fix it.
    """
