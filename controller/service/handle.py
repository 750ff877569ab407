"""The operator-facing handle on a running control core.

The cycle owns the :class:`~controller.core.ControlCore`; everything else
(the dispatch OPC UA server, the health endpoint, tests) talks to it through
a :class:`ControllerHandle`. Requests are checked at once (so a client gets
its Bad status code synchronously) and applied at the start of the next
cycle, never while the numerics run. Every accepted or refused request is
audited with the user.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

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


Listener = Callable[[CycleResult], None]


class ControllerHandle:
    def __init__(self, core: ControlCore, setpoint_rate_m3_s_per_min: float = 0.05):
        self.core = core
        self.latest: CycleResult | None = None
        self.cycle_count = 0
        self.overruns = 0
        self.last_cycle_ms = 0.0
        self.setpoint_rate_m3_s_per_min = setpoint_rate_m3_s_per_min
        self._pending: list[Callable[[float], None]] = []
        self._listeners: list[Listener] = []
        self._audit_listeners: list[Callable[[AuditRecord], None]] = []
        self._setpoint_target: float | None = None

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

    # Requests --------------------------------------------------------------
    def request(self, command: str, user: str) -> None:
        """start, stop, auto, manual, fallback. Raises RequestRefused(BadInvalidState) if not allowed now."""
        if not self.core.modes.allowed(command):
            msg = f"'{command}' not allowed in state {self.core.modes.mode}"
            self._audit(user, "command", command, False, msg)
            raise RequestRefused("BadInvalidState", msg)
        self._audit(user, "command", command, True)
        self._pending.append(lambda t, c=command, u=user: self._apply_command(c, u, t))

    def _apply_command(self, command: str, user: str, t_s: float) -> None:
        try:
            self.core.command(command, t_s, user=user)
        except PermissionError as exc:  # the state moved on between the request and the cycle
            self._audit(user, "command", command, False, f"at apply: {exc}")

    def set_setpoint(self, flow_m3_s: float, user: str) -> None:
        """New flow setpoint, approached at the configured rate. BadOutOfRange / BadTypeMismatch."""
        if isinstance(flow_m3_s, bool) or not isinstance(flow_m3_s, int | float):
            self._audit(user, "setpoint", flow_m3_s, False, "not a number")
            raise RequestRefused("BadTypeMismatch", "setpoint must be a number [m3/s]")
        lim = self.core.plant.limits
        if not (math.isfinite(flow_m3_s) and lim.flow_min_m3_s <= flow_m3_s <= lim.flow_max_m3_s):
            msg = f"setpoint {flow_m3_s} outside [{lim.flow_min_m3_s}, {lim.flow_max_m3_s}] m3/s"
            self._audit(user, "setpoint", flow_m3_s, False, msg)
            raise RequestRefused("BadOutOfRange", msg)
        self._audit(user, "setpoint", flow_m3_s, True)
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
        self._pending.append(lambda t, k=station, v=float(speed): self.core.set_manual_speed(k, v))

    # Called by the cycle -----------------------------------------------------
    def apply_pending(self, t_s: float, cycle_s: float) -> None:
        """Apply queued requests and move the setpoint one rate-limited step toward its target."""
        pending, self._pending = self._pending, []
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
    def mode(self) -> Mode:
        return self.core.modes.mode
