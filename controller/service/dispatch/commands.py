"""Operator writes and method calls: the request's own checks here, the rest in the cycle process.

This is the :class:`~controller.service.dispatch.access.Gate` of the
dispatch sessions: the session gives it the signed-in user with every write
and call on our nodes. Each request is checked in this order, and the first
failure is the status code the client gets (nothing is changed then):

1. the node: a variable we declared writable, Value attribute only, no
   IndexRange (``BadNotWritable``, ``BadWriteNotSupported``)
2. the user's role (``BadUserAccessDenied``)
3. the variant type, exactly the node's DataType (``BadTypeMismatch``)

then the command goes over the channel to the cycle process
(:class:`~controller.service.dispatch.desk.OperatorDesk`), which answers:

4. the state: ManualSpeed only in Manual, a mode command only where the
   mode machine allows it and none while another waits for the next cycle
   (``BadInvalidState``)
5. the range (``BadOutOfRange``)
6. the rate: setpoint writes no closer together than
   ``setpoint_min_interval_s`` of model time (``BadTooManyOperations``)

A command the cycle process cannot answer now is ``BadCommunicationError``
(no channel), ``BadTimeout`` (no answer within ``COMMAND_TIMEOUT_S``) or
``BadTooManyOperations`` (too many waiting). Refusals decided here are
audited here, with the user, and sent to the service's historian.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Awaitable, Callable
from typing import Any

from asyncua import Server, ua

from controller.service.dispatch.access import DispatchUser, may
from controller.service.dispatch.config import CommandConfig
from controller.service.dispatch.events import CONDITION_METHODS, AlarmConditions
from controller.service.dispatch.space import Space
from controller.service.handle import AuditRecord

__all__ = ["DispatchCommands", "MODE_COMMANDS", "COMMAND_TIMEOUT_S"]

audit_log = logging.getLogger("controller.service.dispatch.audit")

MODE_COMMANDS = {"auto": "auto", "manual": "manual", "fallback": "fallback"}
COMMAND_TIMEOUT_S = 2.0
"""Longest wait for the cycle process's answer to one command. [s]"""

S = ua.StatusCodes

Request = Callable[[dict[str, Any]], Awaitable[dict[str, Any]]]


def _code(name: str) -> ua.StatusCode:
    return ua.StatusCode(getattr(S, str(name), S.BadInternalError))


def _result(code: int | ua.StatusCode, outputs: list[ua.Variant] | None = None, n_in: int = 0,
            arg_codes: list[ua.StatusCode] | None = None) -> ua.CallMethodResult:
    sc = code if isinstance(code, ua.StatusCode) else ua.StatusCode(code)
    return ua.CallMethodResult(
        StatusCode=sc,
        InputArgumentResults=arg_codes if arg_codes is not None else [ua.StatusCode() for _ in range(n_in)],
        OutputArguments=outputs or [],
    )


class DispatchCommands:
    def __init__(self, request: Request, cfg: CommandConfig, audit: Callable[[AuditRecord], None],
                 stations: list[str]):
        self.request = request
        """Sends one command to the cycle process and returns its answer (``{"code": ..., ...}``)."""
        self.cfg = cfg
        self._audit = audit
        self.stations = stations
        self.server: Server | None = None
        self.space: Space | None = None
        self.conditions: AlarmConditions | None = None
        self.on_alarms: Callable[[dict[str, Any]], Awaitable[None]] | None = None
        """Shows alarm states an answer carries (an acknowledgement) at once."""
        self.refusals = 0

    def bind(self, server: Server, space: Space, conditions: AlarmConditions,
             on_alarms: Callable[[dict[str, Any]], Awaitable[None]],
             write: Callable[[str, Any], Awaitable[None]]) -> None:
        self.server, self.space, self.conditions, self.on_alarms = server, space, conditions, on_alarms
        self._show = write

    # Audit -----------------------------------------------------------------------
    def refused(self, user: DispatchUser, action: str, value: Any, code: str, detail: str) -> None:
        self.refusals += 1
        audit_log.warning("refused %s by %s: %r -> %s (%s)", action, user.label, value, code, detail)
        self._audit(AuditRecord(time.time(), user.label, action, repr(value), False, f"{code}: {detail}"))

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
        if m is not None:
            return may(user, m.permission)
        if self.conditions is not None and nodeid in self.conditions.methods:
            return self.conditions.methods[nodeid][1] == "Acknowledge" and may(user, "operate")
        return None

    async def _command(self, user: DispatchUser, doc: dict[str, Any]) -> dict[str, Any]:
        out = await self.request({**doc, "user": user.label})
        code = str(out.get("code", "BadInternalError"))
        if out.get("local"):  # not decided by the cycle process (no channel, no answer): audited here
            self.refused(user, f"{doc.get('op')}", doc.get("value", doc.get("command")), code,
                         str(out.get("message", "")))
        return out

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
        path = spec.path
        if path == "FlowSetpoint":
            doc: dict[str, Any] = {"op": "setpoint", "value": float(value)}
        elif path.startswith("Stations/") and path.endswith("/ManualSpeed"):
            doc = {"op": "manual_speed", "station": self.stations.index(path.split("/")[1]), "value": float(value)}
        elif path == "Tuning/SetpointRampRate":
            doc = {"op": "ramp_rate", "value": float(value)}
        else:
            self.refused(user, action, value, "BadNotWritable", "no handler")
            return ua.StatusCode(S.BadNotWritable)
        out = await self._command(user, doc)
        if out.get("code") == "Good":
            # The accepted value at once, with its timestamps (the history keeps every accepted write).
            await self._show(path, float(value))
        return _code(out.get("code", "BadInternalError"))

    async def call(self, user: DispatchUser, req: ua.CallMethodRequest) -> ua.CallMethodResult | None:
        assert self.space is not None
        args = list(req.InputArguments or [])
        cond = self.conditions
        if cond is not None:
            if req.MethodId in CONDITION_METHODS and cond.name_of(req.ObjectId):
                return await self._condition_method(user, cond.name_of(req.ObjectId), CONDITION_METHODS[req.MethodId],
                                                    args)
            if req.MethodId in cond.methods:
                name, method = cond.methods[req.MethodId]
                if req.ObjectId != cond.conditions[name]:
                    self.refused(user, f"call {method}", None, "BadMethodInvalid", f"not a method of "
                                 f"{req.ObjectId.to_string()}")
                    return _result(S.BadMethodInvalid)
                return await self._condition_method(user, name, method, args)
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
        if m.path in ("Start", "Stop"):
            out = await self._command(user, {"op": "command", "command": m.path.lower()})
            return _result(_code(out["code"]))
        if m.path == "SetMode":
            wanted = str(args[0].Value)
            command = MODE_COMMANDS.get(wanted.strip().lower())
            if command is None:
                self.refused(user, action, wanted, "BadInvalidArgument", "modes are Auto, Manual, Fallback")
                return _result(S.BadInvalidArgument, n_in=1, arg_codes=[ua.StatusCode(S.BadInvalidArgument)])
            out = await self._command(user, {"op": "command", "command": command})
            return _result(_code(out["code"]), n_in=1)
        if m.path == "ApplyLineup":
            text = str(args[0].Value or "")
            names = [n.strip() for n in text.replace(",", "+").split("+") if n.strip()]
            out = await self._command(user, {"op": "lineup", "stations": names})
            outputs = [ua.Variant(str(out.get("change", "")), ua.VariantType.String)] if out.get("code") == "Good" else []
            return _result(_code(out["code"]), outputs=outputs, n_in=1)
        if m.path == "AcknowledgeAll":
            out = await self._command(user, {"op": "ack_all"})
            if out.get("code") != "Good":
                return _result(_code(out["code"]))
            if self.on_alarms is not None:
                await self.on_alarms(out.get("alarms") or {})
            return _result(S.Good, outputs=[ua.Variant(int(out.get("count", 0)), ua.VariantType.UInt32)])
        self.refused(user, action, None, "BadMethodInvalid", "no handler")
        return _result(S.BadMethodInvalid)

    async def _condition_method(self, user: DispatchUser, name: str, method: str,
                                args: list[ua.Variant]) -> ua.CallMethodResult:
        action = f"{method.lower()} {name}"
        if not may(user, "operate"):
            self.refused(user, action, None, "BadUserAccessDenied", f"role {user.dispatch_role} may not {method}")
            return _result(S.BadUserAccessDenied)
        if method != "Acknowledge":
            # The alarms are the controller's own and always enabled; comments go with an acknowledgement.
            self.refused(user, action, None, "BadNotSupported", f"{method} is not supported on the alarms")
            return _result(S.BadNotSupported)
        if len(args) != 2:
            self.refused(user, action, None, "BadArgumentsMissing", "Acknowledge(EventId, Comment)")
            return _result(S.BadArgumentsMissing if len(args) < 2 else S.BadTooManyArguments)
        ev_id, comment = args
        if ev_id.VariantType != ua.VariantType.ByteString or comment.VariantType != ua.VariantType.LocalizedText:
            self.refused(user, action, None, "BadTypeMismatch", "EventId: ByteString, Comment: LocalizedText")
            return _result(S.BadTypeMismatch, n_in=2)
        text = comment.Value.Text if comment.Value is not None and comment.Value.Text else ""
        out = await self._command(user, {"op": "ack", "name": name, "event_id": (ev_id.Value or b"").hex(),
                                         "comment": text})
        if out.get("code") == "Good" and self.on_alarms is not None:
            await self.on_alarms(out.get("alarms") or {})
        return _result(_code(out["code"]), n_in=2)

