"""Embodiment codec: native robot joints <-> the canonical 80-dim state/action vector.

See docs/codec.md for the layout and conventions. The server builds one EmbodimentCodec per
robot from its EmbodimentDescription.
"""

from .codec import MODES, DecodeReport, EmbodimentCodec, pose_to_matrix
from .errors import CodecError
from .kinematics import IkSettings

__all__ = ["CodecError", "DecodeReport", "EmbodimentCodec", "IkSettings", "MODES",
           "pose_to_matrix"]
