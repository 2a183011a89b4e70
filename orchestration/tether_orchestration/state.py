"""The launcher's state file (one JSON per running `tether up`), read by `tether ps`."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path


def run_dir() -> Path:
    """$TETHER_RUN_DIR, else $XDG_RUNTIME_DIR/tether, else ./runs/tether."""
    if os.environ.get("TETHER_RUN_DIR"):
        return Path(os.environ["TETHER_RUN_DIR"])
    if os.environ.get("XDG_RUNTIME_DIR"):
        return Path(os.environ["XDG_RUNTIME_DIR"]) / "tether"
    return Path("runs") / "tether"


def state_path(base: Path, deployment: str, host: str) -> Path:
    return base / f"{deployment}-{host}.json"


def write_state(path: Path, state: dict) -> None:
    """Atomic replace so that `tether ps` never reads half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(state, indent=2))
    os.replace(tmp, path)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def read_states(base: Path) -> list[dict]:
    out = []
    for p in sorted(base.glob("*.json")):
        try:
            st = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            continue  # being replaced right now or not ours
        st["_path"] = str(p)
        st["_launcher_alive"] = _pid_alive(int(st.get("launcher_pid", 0)) or -1)
        out.append(st)
    return out


def format_table(states: list[dict]) -> str:
    rows = [("DEPLOYMENT", "HOST", "SERVICE", "STATE", "PID", "RESTARTS", "UPTIME", "LAST ERROR")]
    now = time.time()
    for st in states:
        stale = "" if st["_launcher_alive"] else " (launcher gone)"
        for name, s in st.get("services", {}).items():
            up = f"{now - s['started_at']:.0f}s" if s.get("started_at") and s.get("pid") else "-"
            rows.append((st.get("deployment", "?"), st.get("host", "?"), name,
                         s.get("state", "?") + stale, str(s.get("pid") or "-"),
                         str(s.get("restarts", 0)), up, (s.get("last_error") or "")[:60]))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)
