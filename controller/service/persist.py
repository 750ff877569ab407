"""Warm-restart state: what a restarted controller needs to take over without a bump.

Saved as JSON (never pickle), written to a temporary file and renamed over
the old one, so a process killed mid-write leaves the previous state intact.
The state holds the mode, the setpoint, the operator's manual speeds, the
applied speeds and run commands, the heartbeat counter and, when the
operating controller offers it (``export_state() -> dict`` /
``restore_state(dict)``, the adaptive MPC's estimator and identifier), its
internal state.

On restart the *plant* is the authority for speeds and run states (read
from its tags); the file only supplies what the plant cannot know, and only
when it is recent (``max_age_s`` of wall time) and was written for the same
operating controller.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from pathlib import Path
from typing import Any

from controller.core import ControlCore

__all__ = ["STATE_VERSION", "capture_state", "save_state", "load_state", "restore_operating"]

log = logging.getLogger("controller.service.persist")

STATE_VERSION = 1


def _plain(obj: Any) -> Any:
    """numpy arrays and scalars as lists and floats, for JSON."""
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if hasattr(obj, "item"):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def capture_state(core: ControlCore, t_s: float, heartbeat: int, plant_time_s: float | None = None) -> dict[str, Any]:
    """The warm-restart state of ``core`` now."""
    export = getattr(core.operating, "export_state", None)
    operating_state = None
    if callable(export):
        try:
            operating_state = export()
        except Exception:  # a broken export must not stop the cycle; the restart is then cold
            log.exception("operating controller's export_state failed")
    return {
        "version": STATE_VERSION,
        "saved_wall": time.time(),
        "t_s": t_s,
        "plant_time_s": plant_time_s,
        "mode": str(core.modes.mode),
        "fallback_kind": core.modes.fallback_kind,
        "fallback_by_operator": core.modes.fallback_by_operator,
        "reason": core.modes.reason,
        "setpoint_m3_s": core.op.setpoint_m3_s,
        "manual_speeds": list(core.op.manual_speeds) if core.op.manual_speeds is not None else None,
        "applied": list(core.applied),
        "run": list(core.run),
        "heartbeat": int(heartbeat),
        "operating": core.operating_name,
        "operating_state": operating_state,
    }


def save_state(path: Path | str, state: dict[str, Any]) -> None:
    """Write ``state`` atomically (temporary file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(state, fh, default=_plain, allow_nan=True)
    os.replace(tmp, path)


def load_state(path: Path | str, max_age_s: float, operating: str, now_wall: float | None = None) -> tuple[dict | None, str]:
    """The saved state if it is usable, and why (or why not)."""
    path = Path(path)
    if not path.exists():
        return None, "no saved state"
    try:
        state = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        return None, f"saved state unreadable: {exc}"
    if not isinstance(state, dict) or state.get("version") != STATE_VERSION:
        return None, "saved state has another version"
    age = (time.time() if now_wall is None else now_wall) - float(state.get("saved_wall", 0.0))
    if not (math.isfinite(age) and 0.0 <= age <= max_age_s):
        return None, f"saved state is {age:.0f} s old (limit {max_age_s:g} s)"
    if state.get("operating") != operating:
        return None, f"saved state is for controller {state.get('operating')!r}, not {operating!r}"
    return state, f"saved state is {age:.1f} s old"


def restore_operating(core: ControlCore, state: dict[str, Any]) -> bool:
    """Give the operating controller its saved internal state; True when it took it."""
    restore = getattr(core.operating, "restore_state", None)
    saved = state.get("operating_state")
    if not callable(restore) or saved is None:
        return False
    try:
        restore(saved)
    except Exception:  # a state the controller cannot take: start it cold
        log.exception("operating controller's restore_state refused the saved state")
        return False
    return True
