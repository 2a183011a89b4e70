"""tether message schemas: generated tether.v1 protobuf classes, tensors, key catalogue.

The .proto files in schemas/proto are the single source of truth; `v1/` is generated.
"""

from __future__ import annotations

from functools import cache

from google.protobuf import descriptor_pb2
from google.protobuf.message import Message

from tether_schemas.v1 import (  # noqa: F401  (re-exported)
    common_pb2,
    episode_pb2,
    policy_pb2,
    robot_pb2,
    smoother_pb2,
)

PACKAGE = "tether.v1"
_MODULES = (common_pb2, robot_pb2, policy_pb2, smoother_pb2, episode_pb2)


@cache
def messages() -> dict[str, type[Message]]:
    """Every top-level message class by full schema name ("tether.v1.JointState")."""
    out: dict[str, type[Message]] = {}
    for mod in _MODULES:
        for name in mod.DESCRIPTOR.message_types_by_name:
            cls = getattr(mod, name)
            out[cls.DESCRIPTOR.full_name] = cls
    return out


def schema_name(msg: Message | type[Message]) -> str:
    """Full protobuf name of a message instance or class."""
    return msg.DESCRIPTOR.full_name


def message_class(name: str) -> type[Message]:
    """Class for a full schema name; KeyError with the known names if unknown."""
    try:
        return messages()[name]
    except KeyError:
        raise KeyError(f"unknown schema {name!r}; known: {sorted(messages())}") from None


def file_descriptor_set(msg_cls: type[Message]) -> bytes:
    """Serialized FileDescriptorSet holding msg_cls's file and all its imports (for MCAP)."""
    fds = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(fd) -> None:
        if fd.name in seen:
            return
        for dep in fd.dependencies:
            add(dep)
        seen.add(fd.name)
        proto = descriptor_pb2.FileDescriptorProto()
        fd.CopyToProto(proto)
        fds.file.append(proto)

    add(msg_cls.DESCRIPTOR.file)
    return fds.SerializeToString()


from tether_schemas.v1.common_pb2 import (  # noqa: E402
    DType, Error, ErrorCode, Header, Pose, Quaternion, Tensor, Vec3,
)
from tether_schemas.v1.episode_pb2 import EpisodeStatus, ObjectPose, ResetRequest  # noqa: E402
from tether_schemas.v1.policy_pb2 import (  # noqa: E402
    ActionChunk, ActionMode, HistoryEntry, InferenceRequest, Observation, PromptFields,
    RtcFields, RtcMethod, RtcSchedule, StageTimings, VlmEncodeRequest, VlmFeatures,
)
from tether_schemas.v1.robot_pb2 import (  # noqa: E402
    ArmSlot, CameraInfo, CameraIntrinsics, CameraMount, EmbodimentDescription, EndEffectorType,
    Image, ImageEncoding, JointCommand, JointLimit, JointState, LinkMount, ModelFormat,
)
from tether_schemas.v1.smoother_pb2 import LoopStats, SmootherState, SmootherStatus  # noqa: E402

__all__ = [
    "ActionChunk", "ActionMode", "ArmSlot", "CameraInfo", "CameraIntrinsics", "CameraMount",
    "DType", "EmbodimentDescription", "EndEffectorType", "EpisodeStatus", "Error", "ErrorCode",
    "Header", "HistoryEntry", "Image", "ImageEncoding", "InferenceRequest", "JointCommand",
    "JointLimit", "JointState", "LinkMount", "LoopStats", "ModelFormat", "ObjectPose", "Observation", "Pose",
    "PromptFields", "Quaternion", "ResetRequest", "RtcFields", "RtcMethod", "RtcSchedule",
    "SmootherState", "SmootherStatus", "StageTimings", "Tensor", "Vec3", "VlmEncodeRequest",
    "VlmFeatures", "file_descriptor_set", "message_class", "messages", "schema_name",
]
