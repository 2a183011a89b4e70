"""Where things are: the repo root and the Rust binaries (set by ./tether)."""

from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(os.environ.get("TETHER_ROOT", Path(__file__).resolve().parents[2]))


def bin_dir() -> Path:
    d = os.environ.get("TETHER_BIN_DIR")
    if d:
        return Path(d)
    target = os.environ.get("CARGO_TARGET_DIR",
                            Path.home() / ".cache" / "tether" / "cargo-target")
    return Path(target) / "release"


def rust_bin(name: str) -> Path:
    p = bin_dir() / name
    if not p.exists():
        raise FileNotFoundError(f"{p} not built; run ./tether (it builds the Rust workspace)")
    return p
