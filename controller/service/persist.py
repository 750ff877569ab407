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

:func:`load_state` is the one place a saved file is judged, as a whole,
before anything of it reaches the core: readable (a regular file, UTF-8,
JSON, every number finite), the shape of :class:`SavedState` (every key,
its type) and consistent (a :class:`~controller.modes.Mode`, one speed and
run command per station of the line, speeds within ``[0, speed_max]``, the
setpoint within the plant's flow limits, ``saved_wall`` not in the future).
A file that fails is **bad**: one log line, moved aside
(``<name>.<UTC stamp>.bad``, never over an earlier one) and ignored (cold
start). A valid state that is only too old or written for another
controller is ignored and left where it is.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, model_validator

from controller.modes import Mode
from oilline.config import PlantConfig

if TYPE_CHECKING:
    from controller.core import ControlCore

__all__ = [
    "STATE_VERSION",
    "SavedState",
    "capture_state",
    "save_state",
    "load_state",
    "restore_operating",
    "move_aside",
]

log = logging.getLogger("controller.service.persist")

STATE_VERSION = 1
MAX_STATE_BYTES = 1 << 20
"""A state file is a few hundred bytes (a few kB with the MPC's state); anything near this is not one."""
CLOCK_SKEW_S = 60.0
"""A ``saved_wall`` this far ahead of the clock is accepted as just written (clock steps); further is bad. [s]"""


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
    """Write ``state`` atomically (temporary file + rename); raises ``OSError`` or ``ValueError``.

    A non-finite number is refused here (``ValueError``) rather than written:
    :func:`load_state` would refuse the file. On failure the previous file is
    left as it was and the temporary file is removed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    text = json.dumps(state, default=_plain, allow_nan=False)
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise


# ---------------------------------------------------------------- the saved state, validated


def _finite_float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):
        raise ValueError(f"number {text} is not finite")
    return v


def _no_constant(name: str) -> float:
    raise ValueError(f"non-finite number {name}")


Speeds = list[Annotated[float, Field(ge=0.0, le=10.0)]]


class SavedState(BaseModel):
    """A warm-restart state file, checked as a whole (strict types, finite numbers, consistent values).

    Keys a newer version adds are ignored. Validate with
    ``SavedState.model_validate(data, context={"plant": plant, "now_wall": t})``:
    with a plant, the lengths, speeds and setpoint are checked against its
    stations and limits; with ``now_wall``, ``saved_wall`` must not be ahead
    of it by more than :data:`CLOCK_SKEW_S`.
    """

    model_config = ConfigDict(frozen=True, extra="ignore", strict=True, allow_inf_nan=False)

    version: Literal[1]
    saved_wall: float = Field(gt=0.0)
    t_s: float
    plant_time_s: float | None
    mode: Annotated[Mode, Field(strict=False)]
    fallback_kind: Literal["", "pid", "hold"]
    fallback_by_operator: bool
    reason: str
    setpoint_m3_s: float = Field(gt=0.0)
    manual_speeds: Speeds | None
    applied: Speeds
    run: list[bool]
    heartbeat: int = Field(ge=0, le=0xFFFF)
    operating: str
    operating_state: dict[str, Any] | None

    def __getitem__(self, key: str) -> Any:
        """Mapping-style access (``state["mode"]``), as the plain dict of earlier versions offered."""
        return getattr(self, key)

    @model_validator(mode="after")
    def _consistent(self, info: ValidationInfo) -> SavedState:
        ctx = info.context or {}
        plant: PlantConfig | None = ctx.get("plant")
        now_wall = ctx.get("now_wall")
        n = len(plant.pipeline.stations) if plant is not None else len(self.applied)
        for key in ("applied", "run", "manual_speeds"):
            v = getattr(self, key)
            if v is not None and len(v) != n:
                raise ValueError(f"{key} has {len(v)} values for {n} stations")
        if plant is not None:
            for key in ("applied", "manual_speeds"):
                for k, (v, st) in enumerate(zip(getattr(self, key) or [], plant.pipeline.stations, strict=False)):
                    if v > st.speed_max + 1e-9:
                        raise ValueError(f"{key}[{k}] = {v} above {st.name}'s speed_max {st.speed_max}")
            lim = plant.limits
            if not lim.flow_min_m3_s <= self.setpoint_m3_s <= lim.flow_max_m3_s:
                raise ValueError(f"setpoint_m3_s = {self.setpoint_m3_s} outside the plant's flow limits "
                                 f"[{lim.flow_min_m3_s}, {lim.flow_max_m3_s}] m3/s")
        if now_wall is not None and self.saved_wall > now_wall + CLOCK_SKEW_S:
            raise ValueError(f"saved_wall {self.saved_wall:.0f} is {self.saved_wall - now_wall:.0f} s in the future")
        return self


def _errors(exc: ValidationError, limit: int = 3) -> str:
    parts = []
    for e in exc.errors()[:limit]:
        loc = ".".join(str(p) for p in e["loc"])
        msg = e["msg"].removeprefix("Value error, ")
        parts.append(f"{loc}: {msg}" if loc else msg)
    more = exc.error_count() - limit
    return "; ".join(parts) + (f"; and {more} more" if more > 0 else "")


def move_aside(path: Path | str, companions: tuple[str, ...] = ()) -> Path:
    """Rename ``path`` (a file or a directory) to ``<name>.<UTC stamp>.bad``, never over an earlier one.

    ``companions``: suffixes of files that belong to it (SQLite's ``-wal``,
    ``-shm``), renamed along to ``<new name><suffix>``. Returns the new path;
    raises ``OSError`` when the rename fails.
    """
    path = Path(path)
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    n = 0
    while True:
        dest = path.with_name(f"{path.name}.{stamp}{f'-{n}' if n else ''}.bad")
        if not any(os.path.lexists(f"{dest}{s}") for s in ("", *companions)):
            break
        n += 1
    os.rename(path, dest)
    for s in companions:
        if os.path.lexists(f"{path}{s}"):
            os.rename(f"{path}{s}", f"{dest}{s}")
    return dest


class _Bad(Exception):
    """The file is bad (unreadable, malformed, inconsistent): moved aside."""


def _parse(path: Path, plant: PlantConfig | None, now_wall: float) -> SavedState | str:
    """The validated state, or why it is ignored (not bad); raises :class:`_Bad`."""
    if not path.is_file():
        raise _Bad("saved state unreadable: not a regular file")
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_STATE_BYTES + 1)
    except OSError as exc:
        raise _Bad(f"saved state unreadable: {exc.strerror or exc}") from None
    if len(raw) > MAX_STATE_BYTES:
        raise _Bad(f"saved state unreadable: larger than {MAX_STATE_BYTES} bytes")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _Bad(f"saved state unreadable: not UTF-8 ({exc.reason} at byte {exc.start})") from None
    try:
        data = json.loads(text, parse_float=_finite_float, parse_constant=_no_constant)
    except (json.JSONDecodeError, ValueError, RecursionError) as exc:
        raise _Bad(f"saved state unreadable: not JSON ({exc})") from None
    if not isinstance(data, dict):
        raise _Bad(f"saved state invalid: a JSON {type(data).__name__}, not an object")
    version = data.get("version")
    if type(version) is not int:
        raise _Bad(f"saved state invalid: version {version!r} is not an integer")
    if version != STATE_VERSION:
        return f"saved state has version {version}; this controller reads version {STATE_VERSION}"
    try:
        return SavedState.model_validate(data, context={"plant": plant, "now_wall": now_wall})
    except ValidationError as exc:
        raise _Bad(f"saved state invalid: {_errors(exc)}") from None


def load_state(
    path: Path | str,
    max_age_s: float,
    operating: str,
    plant: PlantConfig | None = None,
    now_wall: float | None = None,
) -> tuple[SavedState | None, str]:
    """The saved state if it is usable, and why (or why not). Never raises.

    A bad file (see the module docstring) is logged in one line and moved
    aside; ``plant`` enables the checks against the line's stations and
    limits (the service always passes it).
    """
    path = Path(path)
    now = time.time() if now_wall is None else now_wall
    if not os.path.lexists(path):
        return None, "no saved state"
    try:
        state = _parse(path, plant, now)
    except _Bad as bad:
        why = str(bad)
        try:
            dest = move_aside(path)
            why += f"; moved aside to {dest}"
        except OSError as exc:
            why += f"; could not move it aside ({exc.strerror or exc})"
        log.error("warm-restart state %s ignored, cold start: %s", path, why,
                  extra={"state_file": str(path), "bad_state": True})
        return None, why
    if isinstance(state, str):
        return None, state
    age = now - state.saved_wall
    if age > max_age_s:
        return None, f"saved state is {age:.0f} s old (limit {max_age_s:g} s)"
    if state.operating != operating:
        return None, f"saved state is for controller {state.operating!r}, not {operating!r}"
    return state, f"saved state is {max(age, 0.0):.1f} s old"


def restore_operating(core: ControlCore, state: SavedState) -> bool:
    """Give the operating controller its saved internal state; True when it took it."""
    restore = getattr(core.operating, "restore_state", None)
    saved = state.operating_state
    if not callable(restore) or saved is None:
        return False
    try:
        restore(dict(saved))
    except Exception as exc:  # a state the controller cannot take: start it cold
        log.warning("operating controller's restore_state refused the saved state, it starts cold: %s: %s",
                    type(exc).__name__, exc)
        return False
    return True
