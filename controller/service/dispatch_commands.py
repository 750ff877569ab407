"""Operator writes and method calls, checked and handed to the controller handle.

This is the :class:`~controller.service.dispatch_access.Gate` of the
dispatch sessions: the session gives it the signed-in user with every write
and call on our nodes. Each request is checked in this order, and the first
failure is the status code the client gets (nothing is changed then):

1. the node: a variable we declared writable, Value attribute only, no
   IndexRange (``BadNotWritable``, ``BadWriteNotSupported``)
2. the user's role (``BadUserAccessDenied``)
3. the variant type, exactly the node's DataType (``BadTypeMismatch``)
4. the state: ManualSpeed only in Manual, mode commands only where the mode
   machine allows them (``BadInvalidState``); setpoint writes no closer
   together than ``setpoint_min_interval_s`` (``BadTooManyOperations``)
5. the range (``BadOutOfRange``), by the handle

The handle audits what it accepts or refuses; refusals decided here are
audited here, with the user, in the same :class:`AuditRecord` form.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from asyncua import Server, ua

from controller.modes import Mode
from controller.service.dispatch_access import DispatchUser, may
from controller.service.dispatch_alarms import AlarmBook
from controller.service.dispatch_config import CommandConfig
from controller.service.dispatch_events import AlarmEvents
from controller.service.dispatch_space import Space
from controller.service.handle import AuditRecord, ControllerHandle, RequestRefused

__all__ = ["DispatchCommands", "MODE_COMMANDS"]

audit_log = logging.getLogger("controller.service.dispatch.audit")

MODE_COMMANDS = {"auto": "auto", "manual": "manual", "fallback": "fallback"}
ACKNOWLEDGE = ua.NodeId(ua.ObjectIds.AcknowledgeableConditionType_Acknowledge)

S = ua.StatusCodes


def _code(name: str) -> ua.StatusCode:
    return ua.StatusCode(getattr(S, name, S.BadInternalError))


def _result(code: int | ua.StatusCode, outputs: list[ua.Variant] | None = None, n_in: int = 0,
            arg_codes: list[ua.StatusCode] | None = None) -> ua.CallMethodResult:
    sc = code if isinstance(code, ua.StatusCode) else ua.StatusCode(code)
    return ua.CallMethodResult(
        StatusCode=sc,
        InputArgumentResults=arg_codes if arg_codes is not None else [ua.StatusCode() for _ in range(n_in)],
        OutputArguments=outputs or [],
    )


class DispatchCommands:
    def __init__(
        self,
        handle: ControllerHandle,
        cfg: CommandConfig,
        audit: Callable[[AuditRecord], None],
    ):
        self.handle = handle
        self.cfg = cfg
        self._audit = audit
        self.server: Server | None = None
        self.space: Space | None = None
        self.book: AlarmBook | None = None
        self.events: AlarmEvents | None = None
        self.setpoint_target: float | None = None
        self._last_setpoint_write = -float("inf")
        self.refusals = 0

    def bind(self, server: Server, space: Space, book: AlarmBook, events: AlarmEvents) -> None:
        self.server, self.space, self.book, self.events = server, space, book, events

    # Audit -----------------------------------------------------------------------
    def refused(self, user: DispatchUser, action: str, value: Any, code: str, detail: str) -> None:
        self.refusals += 1
        audit_log.warning("refused %s by %s: %r -> %s (%s)", action, user.label, value, code, detail)
        self._audit(AuditRecord(time.time(), user.label, action, repr(value), False, f"{code}: {detail}"))

    def accepted(self, user: DispatchUser, action: str, value: Any, detail: str = "") -> None:
        audit_log.info("accepted %s by %s: %r %s", action, user.label, value, detail)
        self._audit(AuditRecord(time.time(), user.label, action, repr(value), True, detail))

    # Gate ------------------------------------------------------------------------
    def owns(self, nodeid: ua.NodeId) -> bool:
        return self.space is not None and self.space.owns(nodeid)

    def user_access_level(self, user: DispatchUser, nodeid: ua.NodeId) -> int | None:
        spec = self.space.specs.get(nodeid) if self.space else None
        if spec is None or self.server is None:
            return None
        dv = self.server.read_attribute_value(nodeid, ua.AttributeIds.AccessLevel)
        level = int(dv.Value.Value) if dv.Value is not None and dv.Value.Value is not None else 0
        if not (spec.write and may(user, spec.write)):
            level &= ~ua.AccessLevel.CurrentWrite.mask
        return level

    def user_executable(self, user: DispatchUser, nodeid: ua.NodeId) -> bool | None:
        m = self.space.methods.get(nodeid) if self.space else None
        return None if m is None else may(user, m.permission)

    async def _show(self, path: str, value: Any, vtype: ua.VariantType) -> None:
        """An accepted write is visible at once in the node (the next cycle confirms it)."""
        assert self.server is not None and self.space is not None
        await self.server.write_attribute_value(self.space.id(path), ua.DataValue(ua.Variant(value, vtype)))

    async def write(self, user: DispatchUser, wv: ua.WriteValue) -> ua.StatusCode:
        assert self.space is not None
        spec = self.space.specs.get(wv.NodeId)
        target = wv.NodeId.to_string()
        variant = wv.Value.Value if wv.Value is not None else None
        value = variant.Value if variant is not None else None
        if spec is None or spec.write is None or wv.AttributeId != ua.AttributeIds.Value:
            what = spec.path if spec else target
            self.refused(user, f"write {what}", value, "BadNotWritable", "not a writable value")
            return ua.StatusCode(S.BadNotWritable)
        action = f"write {spec.path}"
        if not may(user, spec.write):
            self.refused(user, action, value, "BadUserAccessDenied", f"role {user.dispatch_role} may not {spec.write}")
            return ua.StatusCode(S.BadUserAccessDenied)
        if wv.IndexRange:
            self.refused(user, action, value, "BadWriteNotSupported", "index range")
            return ua.StatusCode(S.BadWriteNotSupported)
        if variant is None or variant.VariantType != spec.vtype or isinstance(value, list):
            got = variant.VariantType.name if variant is not None else "nothing"
            self.refused(user, action, value, "BadTypeMismatch", f"{got} written, {spec.vtype.name} expected")
            return ua.StatusCode(S.BadTypeMismatch)
        try:
            return await self._apply_write(user, spec.path, value)
        except RequestRefused as exc:  # the handle audited it
            return _code(exc.code)

    async def _apply_write(self, user: DispatchUser, path: str, value: Any) -> ua.StatusCode:
        h = self.handle
        if path == "FlowSetpoint":
            now = time.monotonic()
            wait = self.cfg.setpoint_min_interval_s - (now - self._last_setpoint_write)
            if wait > 0:
                self.refused(user, "write FlowSetpoint", value, "BadTooManyOperations",
                             f"setpoint changes are rate-limited: next in {wait:.1f} s")
                return ua.StatusCode(S.BadTooManyOperations)
            h.set_setpoint(value, user.label)
            self._last_setpoint_write = now
            self.setpoint_target = float(value)
            await self._show(path, float(value), ua.VariantType.Double)
            return ua.StatusCode(S.Good)
        if path.startswith("Stations/") and path.endswith("/ManualSpeed"):
            station = path.split("/")[1]
            k = [s.name for s in h.core.plant.pipeline.stations].index(station)
            if h.mode != Mode.MANUAL:
                self.refused(user, f"write {path}", value, "BadInvalidState", f"manual speeds only in Manual, not {h.mode}")
                return ua.StatusCode(S.BadInvalidState)
            h.set_manual_speed(k, value, user.label)
            await self._show(path, float(value), ua.VariantType.Double)
            return ua.StatusCode(S.Good)
        if path == "Tuning/SetpointRampRate":
            hi = self.cfg.ramp_rate_max_m3_s_per_min
            if not (0.0 < value <= hi):
                self.refused(user, f"write {path}", value, "BadOutOfRange", f"ramp rate outside (0, {hi}] m3/s/min")
                return ua.StatusCode(S.BadOutOfRange)
            old = h.setpoint_rate_m3_s_per_min
            h.setpoint_rate_m3_s_per_min = float(value)
            self.accepted(user, f"write {path}", value, f"was {old}")
            await self._show(path, float(value), ua.VariantType.Double)
            return ua.StatusCode(S.Good)
        self.refused(user, f"write {path}", value, "BadNotWritable", "no handler")
        return ua.StatusCode(S.BadNotWritable)

    async def call(self, user: DispatchUser, req: ua.CallMethodRequest) -> ua.CallMethodResult | None:
        assert self.space is not None
        args = list(req.InputArguments or [])
        if req.MethodId == ACKNOWLEDGE and self.events is not None and self.events.name_of(req.ObjectId):
            return await self._acknowledge(user, req.ObjectId, args)
        m = self.space.methods.get(req.MethodId)
        if m is None:
            if self.space.owns(req.MethodId):
                self.refused(user, f"call {req.MethodId.to_string()}", None, "BadMethodInvalid", "not a method")
                return _result(S.BadMethodInvalid)
            return None
        action = f"call {m.path}"
        parent = self.space.id(m.path.rsplit("/", 1)[0] if "/" in m.path else "")
        if req.ObjectId != parent:
            self.refused(user, action, None, "BadMethodInvalid", f"not a method of {req.ObjectId.to_string()}")
            return _result(S.BadMethodInvalid)
        if not may(user, m.permission):
            self.refused(user, action, None, "BadUserAccessDenied", f"role {user.dispatch_role} may not {m.permission}")
            return _result(S.BadUserAccessDenied)
        if len(args) < len(m.inputs):
            self.refused(user, action, None, "BadArgumentsMissing", f"{len(args)} of {len(m.inputs)} arguments")
            return _result(S.BadArgumentsMissing)
        if len(args) > len(m.inputs):
            self.refused(user, action, None, "BadTooManyArguments", f"{len(args)} arguments, {len(m.inputs)} expected")
            return _result(S.BadTooManyArguments)
        codes = [ua.StatusCode() if a.VariantType.value == spec.DataType.Identifier else ua.StatusCode(S.BadTypeMismatch)
                 for a, spec in zip(args, m.inputs, strict=True)]
        if any(not c.is_good() for c in codes):
            self.refused(user, action, [a.Value for a in args], "BadTypeMismatch", "argument type")
            return _result(S.BadTypeMismatch, arg_codes=codes)
        try:
            if m.path in ("Start", "Stop"):
                self.handle.request(m.path.lower(), user.label)
                return _result(S.Good)
            if m.path == "SetMode":
                wanted = str(args[0].Value)
                command = MODE_COMMANDS.get(wanted.strip().lower())
                if command is None:
                    self.refused(user, action, wanted, "BadInvalidArgument", "modes are Auto, Manual, Fallback")
                    return _result(S.BadInvalidArgument, n_in=1,
                                   arg_codes=[ua.StatusCode(S.BadInvalidArgument)])
                self.handle.request(command, user.label)
                if command == "manual":
                    self._seed_manual_speeds(user)
                return _result(S.Good, n_in=1)
            if m.path == "AcknowledgeAll":
                n = await self.acknowledge_all(user)
                return _result(S.Good, outputs=[ua.Variant(n, ua.VariantType.UInt32)])
        except RequestRefused as exc:  # the handle audited it
            return _result(_code(exc.code), n_in=len(args))
        self.refused(user, action, None, "BadMethodInvalid", "no handler")
        return _result(S.BadMethodInvalid)

    def _seed_manual_speeds(self, user: DispatchUser) -> None:
        """Enter Manual at the speeds running now.

        The core keeps the manual speeds of an earlier Manual period and only
        seeds them from the applied speeds the first time; queueing the
        current speeds after the mode request makes every entry bumpless.
        """
        core = self.handle.core
        for k, speed in enumerate(core.applied):
            st = core.plant.pipeline.stations[k]
            if st.speed_min <= speed <= st.speed_max:
                self.handle.set_manual_speed(k, speed, user.label)

    async def _acknowledge(self, user: DispatchUser, condition: ua.NodeId, args: list[ua.Variant]) -> ua.CallMethodResult:
        assert self.events is not None and self.book is not None
        name = self.events.name_of(condition)
        action = f"acknowledge {name}"
        if not may(user, "operate"):
            self.refused(user, action, None, "BadUserAccessDenied", f"role {user.dispatch_role} may not acknowledge")
            return _result(S.BadUserAccessDenied)
        if len(args) != 2:
            self.refused(user, action, None, "BadArgumentsMissing", "Acknowledge(EventId, Comment)")
            return _result(S.BadArgumentsMissing if len(args) < 2 else S.BadTooManyArguments)
        ev_id, comment = args
        if ev_id.VariantType != ua.VariantType.ByteString or comment.VariantType != ua.VariantType.LocalizedText:
            self.refused(user, action, None, "BadTypeMismatch", "EventId: ByteString, Comment: LocalizedText")
            return _result(S.BadTypeMismatch, n_in=2)
        text = comment.Value.Text if comment.Value is not None and comment.Value.Text else ""
        outcome = self.book.acknowledge(name, ev_id.Value, user.label, text)
        code = {"ok": "Good", "event_id": "BadEventIdUnknown", "already": "BadConditionBranchAlreadyAcked",
                "unknown": "BadNodeIdUnknown"}[outcome]
        if outcome != "ok":
            self.refused(user, action, ev_id.Value.hex() if ev_id.Value else None, code, outcome)
            return _result(_code(code), n_in=2)
        self.accepted(user, action, text)
        await self.events.fire(self.book.states[name])
        return _result(S.Good, n_in=2)

    async def acknowledge_all(self, user: DispatchUser) -> int:
        assert self.events is not None and self.book is not None
        names = self.book.unacknowledged()
        for name in names:
            self.book.acknowledge(name, None, user.label, "AcknowledgeAll")
            self.accepted(user, f"acknowledge {name}", "AcknowledgeAll")
            await self.events.fire(self.book.states[name])
        if not names:
            self.accepted(user, "acknowledge all", 0, "nothing to acknowledge")
        return len(names)
