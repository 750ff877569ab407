"""Alarms as OPC UA Alarms & Conditions events, emitted by the Server object.

Each alarm is a condition with its own node ``Pipeline/Alarms/<Name>`` (its
ConditionId) whose variables ``Active``, ``Acked``, ``Severity`` and
``Message`` mirror the state for clients that poll. Every change of state
fires one event: ``ExclusiveLimitAlarmType`` for the pressure limits (with
HighLimit/HighHighLimit or LowLimit/LowLowLimit), ``OffNormalAlarmType``
for the others, with ActiveState, AckedState, Retain, Severity, Message,
ConditionName, ConditionClass (process or system), SourceNode and
ClientUserId (who acknowledged). Clients subscribe to events on the Server
object (``i=2253``); ConditionRefresh replays the retained conditions.
Acknowledge is the standard method (``AcknowledgeableConditionType``
``Acknowledge``, ``i=9111``) called on the ConditionId with the EventId of
the condition's last event.
"""

from __future__ import annotations

import time
import uuid
from datetime import UTC, datetime

from asyncua import Server, ua
from asyncua.common import event_objects

from controller.service.dispatch_alarms import AlarmDef, AlarmState
from controller.service.dispatch_space import Space

__all__ = ["AlarmEvents"]

_CLASS = {
    "process": (ua.ObjectIds.ProcessConditionClassType, "Process"),
    "system": (ua.ObjectIds.SystemConditionClassType, "System"),
}


def _set(ev, name: str, value, vtype: ua.VariantType) -> None:
    # add_property also fixes the generated classes' NodeId "types" (UtcTime, Duration), which
    # a Variant cannot take.
    ev.add_property(name, value, vtype)


class AlarmEvents:
    def __init__(self, server: Server, space: Space, defs: dict[str, AlarmDef]):
        self.server, self.space, self.defs = server, space, defs
        self.fired = 0
        self._last_severity: dict[str, int] = {}

    async def declare(self) -> None:
        """Server GeneratesEvent the two alarm types, so clients can find what to subscribe to."""
        refs = []
        for etype in (ua.ObjectIds.ExclusiveLimitAlarmType, ua.ObjectIds.OffNormalAlarmType):
            ref = ua.AddReferencesItem()
            ref.IsForward = True
            ref.ReferenceTypeId = ua.NodeId(ua.ObjectIds.GeneratesEvent)
            ref.SourceNodeId = ua.NodeId(ua.ObjectIds.Server)
            ref.TargetNodeClass = ua.NodeClass.ObjectType
            ref.TargetNodeId = ua.NodeId(etype)
            refs.append(ref)
        for res in await self.server.iserver.isession.add_references(refs):
            res.check()

    def condition_id(self, name: str) -> ua.NodeId:
        return self.space.id(f"Alarms/{name}")

    def name_of(self, condition_id: ua.NodeId) -> str | None:
        for name in self.defs:
            if self.space.nodes.get(f"Alarms/{name}") == condition_id:
                return name
        return None

    def _event(self, d: AlarmDef, s: AlarmState):
        ev = event_objects.ExclusiveLimitAlarm() if d.kind == "limit" else event_objects.OffNormalAlarm()
        now = datetime.now(UTC)
        ev.emitting_node = ua.NodeId(ua.ObjectIds.Server)
        ev.EventId = uuid.uuid4().bytes
        ev.SourceNode = self.space.id(d.source)
        ev.SourceName = d.source
        ev.Time = ev.ReceiveTime = now
        tz = ua.TimeZoneDataType()
        lt = time.localtime()
        tz.Offset = lt.tm_gmtoff // 60
        tz.DaylightSavingInOffset = bool(lt.tm_isdst > 0)
        ev.LocalTime = tz
        ev.Message = ua.LocalizedText(s.message)
        ev.Severity = max(1, s.severity)
        class_id, class_name = _CLASS[d.condition_class]
        ev.ConditionClassId = ua.NodeId(class_id)
        ev.ConditionClassName = ua.LocalizedText(class_name)
        ev.ConditionName = d.name
        ev.BranchId = ua.NodeId()
        ev.Retain = s.retain
        _set(ev, "NodeId", self.condition_id(d.name), ua.VariantType.NodeId)
        _set(ev, "EnabledState", ua.LocalizedText("Enabled"), ua.VariantType.LocalizedText)
        _set(ev, "EnabledState/Id", True, ua.VariantType.Boolean)
        _set(ev, "ActiveState", ua.LocalizedText("Active" if s.active else "Inactive"), ua.VariantType.LocalizedText)
        _set(ev, "ActiveState/Id", s.active, ua.VariantType.Boolean)
        _set(ev, "ActiveState/TransitionTime", now, ua.VariantType.DateTime)
        _set(ev, "AckedState", ua.LocalizedText("Acknowledged" if s.acked else "Unacknowledged"),
             ua.VariantType.LocalizedText)
        _set(ev, "AckedState/Id", s.acked, ua.VariantType.Boolean)
        _set(ev, "Quality", ua.StatusCode(ua.StatusCodes.Good), ua.VariantType.StatusCode)
        _set(ev, "LastSeverity", self._last_severity.get(d.name, ev.Severity), ua.VariantType.UInt16)
        _set(ev, "Comment", ua.LocalizedText(s.comment), ua.VariantType.LocalizedText)
        _set(ev, "ClientUserId", s.acked_by, ua.VariantType.String)
        _set(ev, "InputNode", ev.SourceNode, ua.VariantType.NodeId)
        _set(ev, "SuppressedOrShelved", False, ua.VariantType.Boolean)
        for k, v in d.limits.items():
            _set(ev, k, float(v), ua.VariantType.Double)
        return ev

    async def fire(self, s: AlarmState) -> None:
        """One event for the alarm's current state; the alarm's variables follow."""
        d = self.defs[s.name]
        ev = self._event(d, s)
        s.event_id = ev.EventId
        self._last_severity[d.name] = ev.Severity
        await self.server.iserver.subscription_service.trigger_event(ev)
        self.fired += 1
        base = f"Alarms/{d.name}"
        for leaf, value, vtype in (
            ("Active", s.active, ua.VariantType.Boolean),
            ("Acked", s.acked, ua.VariantType.Boolean),
            ("Severity", ev.Severity, ua.VariantType.UInt16),
            ("Message", s.message, ua.VariantType.String),
        ):
            await self.server.write_attribute_value(
                self.space.id(f"{base}/{leaf}"),
                ua.DataValue(ua.Variant(value, vtype), SourceTimestamp=ev.Time, ServerTimestamp=ev.Time),
            )
