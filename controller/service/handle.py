"""The operator-facing handle on a running control core.

The cycle owns the :class:`~controller.core.ControlCore`; everything else
(the dispatch OPC UA server, the health endpoint, tests) talks to it through
a :class:`ControllerHandle`. Requests are checked at once (so a client gets
its Bad status code synchronously) and applied at the start of the next
cycle, never while the numerics run. Every accepted or refused request is
audited with the user.
"""

from __future__ import annotations

import functools
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the dispatch process imports this module without the numerics
    from controller.core import ControlCore, CycleResult
from controller.modes import Mode

__all__ = ["AuditRecord", "ControllerHandle", "RequestRefused"]

log = logging.getLogger(__name__)


class RequestRefused(Exception):
    """An operator request that must not be applied; ``code`` names the OPC UA status to return."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code  # BadOutOfRange, BadInvalidState, BadTypeMismatch, BadUserAccessDenied, ...


@dataclass(frozen=True)
class AuditRecord:
    wall_time: float
    user: str
    action: str
    value: str
    accepted: bool
    detail: str


Listener = Callable[["CycleResult"], None]


class ControllerHandle:
    def __init__(self, core: ControlCore, setpoint_rate_m3_s_per_min: float = 0.05,
                 setpoint_min_interval_s: float = 0.0, clock: Callable[[], float] | None = None):
        self.core = core
        self.latest: CycleResult | None = None
        self.cycle_count = 0
        self.overruns = 0
        self.last_cycle_ms = 0.0
        self.setpoint_rate_m3_s_per_min = setpoint_rate_m3_s_per_min
        self.setpoint_min_interval_s = setpoint_min_interval_s
        """Least model time between two accepted setpoint requests (0: no limit). [s]"""
        self.clock = clock or (lambda: 0.0)
        """The controller's clock (model time) between cycles; the rate limit is judged on it. [s]"""
        self._pending: list[Callable[[float], None]] = []
        self._pending_command: tuple[str, str] | None = None
        self._listeners: list[Listener] = []
        self._audit_listeners: list[Callable[[AuditRecord], None]] = []
        self._setpoint_target: float | None = None
        self._last_setpoint_t = -math.inf

    # Subscriptions ---------------------------------------------------------
    def add_listener(self, fn: Listener) -> Callable[[], None]:
        """Called after every cycle with its result; returns the unsubscribe callable."""
        self._listeners.append(fn)
        return lambda: self._listeners.remove(fn) if fn in self._listeners else None

    def add_audit_listener(self, fn: Callable[[AuditRecord], None]) -> Callable[[], None]:
        self._audit_listeners.append(fn)
        return lambda: self._audit_listeners.remove(fn) if fn in self._audit_listeners else None

    def _audit(self, user: str, action: str, value, accepted: bool, detail: str = "") -> None:
        rec = AuditRecord(time.time(), user, action, repr(value), accepted, detail)
        (log.info if accepted else log.warning)(
            "operator write %s by %s: %s = %r (%s)", "accepted" if accepted else "refused", user, action, value, detail
        )
        for fn in list(self._audit_listeners):
            fn(rec)

    def audit(self, user: str, action: str, value, accepted: bool, detail: str = "") -> None:
        """Audit a request decided outside the handle's own checks (the desk: acknowledgements, ramp rate)."""
        self._audit(user, action, value, accepted, detail)

    # Requests --------------------------------------------------------------
    def request(self, command: str, user: str) -> None:
        """start, stop, auto, manual, fallback. Raises RequestRefused(BadInvalidState) if not allowed now."""
        if self._pending_command is not None:
            # The mode machine moves at the next cycle; a second command before it would be judged
            # against a state that is about to change (and dropped at apply): refuse it now.
            first, by = self._pending_command
            msg = f"'{first}' by {by} is waiting for the next cycle; '{command}' refused"
            self._audit(user, "command", command, False, msg)
            raise RequestRefused("BadInvalidState", msg)
        if not self.core.modes.allowed(command):
            msg = f"'{command}' not allowed in state {self.core.modes.mode}"
            self._audit(user, "command", command, False, msg)
            raise RequestRefused("BadInvalidState", msg)
        self._audit(user, "command", command, True)
        self._pending_command = (command, user)
        self._pending.append(functools.partial(self._apply_command, command, user))

    def _apply_command(self, command: str, user: str, t_s: float) -> None:
        try:
            self.core.command(command, t_s, user=user)
        except PermissionError as exc:  # the state moved on between the request and the cycle
            self._audit(user, "command", command, False, f"at apply: {exc}")

    def set_setpoint(self, flow_m3_s: float, user: str) -> None:
        """New flow setpoint, approached at the configured rate.

        Checked in this order: BadTypeMismatch (not a number), BadOutOfRange
        (outside the operating band, NaN), BadTooManyOperations (sooner than
        ``setpoint_min_interval_s`` of model time after the last accepted one).
        """
        if isinstance(flow_m3_s, bool) or not isinstance(flow_m3_s, int | float):
            self._audit(user, "setpoint", flow_m3_s, False, "not a number")
            raise RequestRefused("BadTypeMismatch", "setpoint must be a number [m3/s]")
        lim = self.core.plant.limits
        if not (math.isfinite(flow_m3_s) and lim.flow_min_m3_s <= flow_m3_s <= lim.flow_max_m3_s):
            msg = f"setpoint {flow_m3_s} outside [{lim.flow_min_m3_s}, {lim.flow_max_m3_s}] m3/s"
            self._audit(user, "setpoint", flow_m3_s, False, msg)
            raise RequestRefused("BadOutOfRange", msg)
        now = self.clock()
        wait = self.setpoint_min_interval_s - (now - self._last_setpoint_t)
        if wait > 1e-9:
            msg = f"setpoint changes are rate-limited: next in {wait:.1f} s (model time)"
            self._audit(user, "setpoint", flow_m3_s, False, msg)
            raise RequestRefused("BadTooManyOperations", msg)
        self._audit(user, "setpoint", flow_m3_s, True)
        self._last_setpoint_t = now
        self._setpoint_target = float(flow_m3_s)

    def set_manual_speed(self, station: int, speed: float, user: str) -> None:
        if isinstance(speed, bool) or not isinstance(speed, int | float):
            self._audit(user, f"manual_speed[{station}]", speed, False, "not a number")
            raise RequestRefused("BadTypeMismatch", "speed must be a number")
        st = self.core.plant.pipeline.stations[station]
        if not (math.isfinite(speed) and st.speed_min <= speed <= st.speed_max):
            msg = f"speed {speed} for {st.name} outside [{st.speed_min}, {st.speed_max}]"
            self._audit(user, f"manual_speed[{station}]", speed, False, msg)
            raise RequestRefused("BadOutOfRange", msg)
        self._audit(user, f"manual_speed[{station}]", speed, True)
        k, v = station, float(speed)
        self._pending.append(lambda _t: self.core.set_manual_speed(k, v))

    # Called by the cycle -----------------------------------------------------
    def apply_pending(self, t_s: float, cycle_s: float) -> None:
        """Apply queued requests and move the setpoint one rate-limited step toward its target."""
        pending, self._pending = self._pending, []
        self._pending_command = None
        for fn in pending:
            fn(t_s)
        if self._setpoint_target is not None:
            cur = self.core.op.setpoint_m3_s
            step = self.setpoint_rate_m3_s_per_min * cycle_s / 60.0
            new = cur + max(-step, min(step, self._setpoint_target - cur))
            self.core.set_setpoint(new)
            if new == self._setpoint_target:
                self._setpoint_target = None

    def publish(self, result: CycleResult, overrun: bool) -> None:
        self.latest = result
        self.cycle_count += 1
        self.overruns += int(overrun)
        self.last_cycle_ms = result.compute_ms
        for fn in list(self._listeners):
            try:
                fn(result)
            except Exception:  # a listener must never break the cycle
                log.exception("cycle listener failed")

    @property
    def setpoint_target(self) -> float | None:
        """The operator's setpoint the active one still ramps to (None once reached)."""
        return self._setpoint_target

    @property
    def pending_command(self) -> str | None:
        return self._pending_command[0] if self._pending_command else None

    @property
    def mode(self) -> Mode:
        return self.core.modes.mode
