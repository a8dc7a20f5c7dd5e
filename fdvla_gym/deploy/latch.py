"""Latched stops that outlive the process: a small JSON state file, per robot.

A run that ends latched (force/torque limit, watchdog, robot fault, e-stop) writes the latch
here; ``fdvla-gym deploy`` refuses to move that robot again (exit 3) until a person runs
``fdvla-gym deploy --rearm --robot <robot>``. The file is ``$FDVLA_GYM_DEPLOY_STATE`` when set
(tests), else ``$XDG_STATE_HOME/fdvla-gym/deploy-latch.json`` (``~/.local/state`` by default).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

STATE_ENV = "FDVLA_GYM_DEPLOY_STATE"


def state_path() -> Path:
    """Where the latch state lives (see the module docstring)."""
    if os.environ.get(STATE_ENV):
        return Path(os.environ[STATE_ENV])
    base = os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state"
    return Path(base) / "fdvla-gym" / "deploy-latch.json"


def load() -> dict[str, dict[str, Any]]:
    """``{robot: {kind, detail, time}}`` of the latches in force (empty without a file). A file
    that cannot be read counts as a latch: a broken state never silently re-arms a robot."""
    path = state_path()
    if not path.is_file():
        return {}
    try:
        latches = json.loads(path.read_text()).get("latches", {})
        if not isinstance(latches, dict):
            raise ValueError("'latches' is not a map")
        return latches
    except (OSError, ValueError, AttributeError) as err:
        return {"*": {"kind": "unreadable_state", "detail": f"{path}: {err}", "time": ""}}


def latch_for(robot: str) -> dict[str, Any] | None:
    """The latch in force for ``robot`` (``--robot`` as given), if any."""
    latches = load()
    return latches.get(robot) or latches.get("*")


def persist(robot: str, kind: str, detail: str) -> None:
    """Record a latch for ``robot`` (atomically: temp file, then rename)."""
    latches = {k: v for k, v in load().items() if k != "*"}
    latches[robot] = {"kind": kind, "detail": detail, "time": time.strftime("%Y-%m-%d %H:%M:%S")}
    _write(latches)


def rearm(robot: str | None = None) -> list[str]:
    """Clear the latch of ``robot`` (every latch when None); returns the robots cleared."""
    latches = load()
    cleared = sorted(latches) if robot is None else [r for r in (robot, "*") if r in latches]
    _write({k: v for k, v in latches.items() if k not in cleared})
    return cleared


def _write(latches: dict[str, Any]) -> None:
    path = state_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"latches": latches}, indent=2) + "\n")
    os.replace(tmp, path)
