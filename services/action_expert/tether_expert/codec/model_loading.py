"""Robot model file -> Pinocchio kinematic model.

The GPU host only gets a model URI from the robot's EmbodimentDescription, so this module
resolves it (`pkg://<python package>/<path>` or an absolute path) and builds a Pinocchio model.

MJCF needs a workaround: Pinocchio's MJCF parser only follows the *first* body under
<worldbody> (gym-aloha's first body is the table, so both arms would be lost), and it does not
expand <include>. We therefore let MuJoCo flatten the file (MjSpec resolves includes, defaults
and angle conventions), keep only the top-level bodies the description refers to (free-floating
task objects such as the cube are not part of the robot), and wrap them in one root body.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Iterable

import pinocchio as pin

from tether_schemas.v1 import robot_pb2

from .errors import CodecError

logger = logging.getLogger(__name__)

PKG_SCHEME = "pkg://"
FILE_SCHEME = "file://"
# Name of the body that wraps several top-level MJCF bodies; chosen not to collide with real names.
WRAPPER_BODY = "tether_model_root"


def resolve_model_uri(uri: str) -> str:
    """`pkg://pkg/path` -> <package dir>/path without importing the package (robot-asset wheels
    such as robosuite pull heavy dependencies on import that the server does not install)."""
    if not uri:
        raise CodecError("EmbodimentDescription.model_uri is empty")
    if uri.startswith(PKG_SCHEME):
        rest = uri[len(PKG_SCHEME):]
        package, _, inner = rest.partition("/")
        if not package or not inner:
            raise CodecError(f"model_uri {uri!r}: expected pkg://<package>/<path inside it>")
        try:
            spec = importlib.util.find_spec(package)
        except (ImportError, ValueError) as exc:
            raise CodecError(f"model_uri {uri!r}: cannot look up package {package!r}: {exc}") from exc
        if spec is None or not spec.submodule_search_locations:
            raise CodecError(f"model_uri {uri!r}: package {package!r} is not installed on this host")
        path = os.path.join(list(spec.submodule_search_locations)[0], inner)
    elif uri.startswith(FILE_SCHEME):
        path = uri[len(FILE_SCHEME):]
    else:
        path = uri
    if not os.path.isabs(path):
        raise CodecError(f"model_uri {uri!r}: a plain path must be absolute (or use pkg://)")
    if not os.path.isfile(path):
        raise CodecError(f"model_uri {uri!r}: no such file {path!r} on this host")
    return path


def infer_format(path: str, declared: int) -> int:
    if declared != robot_pb2.MODEL_FORMAT_UNSPECIFIED:
        return declared
    ext = os.path.splitext(path)[1].lower()
    if ext == ".urdf":
        return robot_pb2.MODEL_FORMAT_URDF
    if ext == ".xml":
        return robot_pb2.MODEL_FORMAT_MJCF
    raise CodecError(f"model file {path!r}: model_format unspecified and extension {ext!r} unknown")


def load_pinocchio_model(path: str, fmt: int, referenced_names: Iterable[str]) -> pin.Model:
    """Build the kinematic model. `referenced_names` (joints, frames, links of the description)
    decide which top-level MJCF bodies belong to the robot."""
    if fmt == robot_pb2.MODEL_FORMAT_URDF:
        try:
            return pin.buildModelFromUrdf(path)
        except Exception as exc:  # Pinocchio raises plain RuntimeError/ValueError
            raise CodecError(f"Pinocchio cannot parse URDF {path!r}: {exc}") from exc
    if fmt != robot_pb2.MODEL_FORMAT_MJCF:
        raise CodecError(f"model file {path!r}: unsupported model_format {fmt}")
    xml = flatten_mjcf_for_pinocchio(path, set(referenced_names))
    # Pinocchio reads MJCF from a file; the temporary copy lives only for this call.
    with tempfile.TemporaryDirectory(prefix="tether_codec_") as tmp:
        flat = os.path.join(tmp, "model.xml")
        with open(flat, "w", encoding="utf-8") as f:
            f.write(xml)
        try:
            model = pin.buildModelFromMJCF(flat)
        except Exception as exc:
            raise CodecError(f"Pinocchio cannot parse flattened MJCF of {path!r}: {exc}") from exc
    logger.info("loaded %s: nq=%d, %d joints, %d frames", path, model.nq, model.njoints - 1,
                model.nframes)
    return model


def _subtree_names(body: ET.Element) -> set[str]:
    return {el.get("name") for el in body.iter() if el.get("name")}


def _has_free_joint(body: ET.Element) -> bool:
    if body.find("freejoint") is not None:
        return True
    return any(j.get("type") == "free" for j in body.findall("joint"))


def flatten_mjcf_for_pinocchio(path: str, referenced: set[str]) -> str:
    """Flattened MJCF text with exactly one top-level body that holds the robot."""
    import mujoco  # server-side only; imported lazily so URDF robots do not need it

    try:
        spec = mujoco.MjSpec.from_file(path)
        spec.compile()  # validates the file and fills compiler-derived fields for to_xml
        text = spec.to_xml()
    except Exception as exc:  # mujoco raises ValueError with its own parser message
        raise CodecError(f"MuJoCo cannot load MJCF {path!r}: {exc}") from exc
    root = ET.fromstring(text)
    world = root.find("worldbody")
    if world is None:
        raise CodecError(f"MJCF {path!r} has no <worldbody>")
    bodies = [b for b in world.findall("body")]
    kept = [b for b in bodies if _subtree_names(b) & referenced]
    if not kept:
        raise CodecError(
            f"MJCF {path!r}: no top-level body contains any joint/frame of the description "
            f"(top-level bodies: {[b.get('name') for b in bodies]})")
    for b in kept:
        if _has_free_joint(b):
            raise CodecError(f"MJCF {path!r}: robot body {b.get('name')!r} is free-floating; "
                             "floating bases are not supported by the codec")
    dropped = [b.get("name") for b in bodies if b not in kept]
    for b in bodies:
        world.remove(b)
    if len(kept) == 1:
        world.append(kept[0])
    else:
        wrapper = ET.SubElement(world, "body", {"name": WRAPPER_BODY, "pos": "0 0 0"})
        wrapper.extend(kept)
    if dropped:
        logger.debug("MJCF %s: dropped top-level bodies not in the description: %s", path, dropped)
    # Asset paths in the flattened text are relative to the original file; make them absolute so
    # the temporary copy resolves them too.
    compiler = root.find("compiler")
    if compiler is None:
        compiler = ET.SubElement(root, "compiler")
    base = os.path.dirname(os.path.abspath(path))
    for attr in ("meshdir", "texturedir", "assetdir"):
        sub = compiler.get(attr)
        if sub is not None:
            compiler.set(attr, os.path.join(base, sub))
    if compiler.get("meshdir") is None:
        compiler.set("meshdir", os.path.join(base, compiler.get("assetdir", "")))
    return ET.tostring(root, encoding="unicode")
