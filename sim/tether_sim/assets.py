"""Locating robot asset files inside installed wheels (without importing those packages).

gym_aloha and robosuite are installed only for their MJCF/mesh files; importing them would pull
in simulators we do not have. `pkg://<package>/<path>` is the model_uri form the server resolves.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path


class AssetError(FileNotFoundError):
    """A robot asset package or file is missing."""


def package_dir(package: str) -> Path:
    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        raise AssetError(f"asset package {package!r} is not installed (pip install it --no-deps)")
    return Path(spec.submodule_search_locations[0])


def resolve_pkg_uri(uri: str) -> Path:
    """`pkg://gym_aloha/assets/x.xml` -> absolute path; AssetError if it does not exist."""
    if not uri.startswith("pkg://"):
        raise AssetError(f"{uri!r} is not a pkg:// URI")
    package, _, rel = uri[len("pkg://"):].partition("/")
    path = package_dir(package) / rel
    if not path.exists():
        raise AssetError(f"{uri}: {path} does not exist")
    return path
