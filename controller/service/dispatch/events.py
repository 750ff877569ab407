"""The dispatch alarms as OPC UA condition instances and Alarms & Conditions events.

Each alarm is a real condition object ``Pipeline/Alarms/<Name>``: an
instance of ``ExclusiveLimitAlarmType`` (the pressure limits, with
HighLimit/HighHighLimit or LowLimit/LowLowLimit and the LimitState machine)
or ``OffNormalAlarmType`` (the others), with the type's mandatory
components: EnabledState, ActiveState, AckedState (each with its ``Id``),
Retain, Severity, LastSeverity, Message, Quality, Comment, ClientUserId,
ConditionName, ConditionClassId/Name, SourceNode, InputNode, BranchId and
the Acknowledge, Enable, Disable and AddComment methods. ``Pipeline`` has a
``HasCondition`` reference to each, is an event notifier
(``EventNotifier`` SubscribeToEvents) and is below ``Server`` in the
notifier tree (``HasNotifier``): every alarm event is delivered to event
monitored items on ``Server`` (``i=2253``) and on ``Pipeline``.
ConfirmedState and Confirm are not used (the alarms need no confirmation
step; the optional components are not instantiated).

The alarm state itself is the cycle process's (:mod:`.desk`); this
module shows it: :meth:`AlarmConditions.apply` takes an alarm's state from
a snapshot and, when its EventId is new, writes the condition's variables
and fires one event with that EventId. ConditionRefresh(2) replays the
retained conditions, between RefreshStart and RefreshEnd, for the
monitored items of the subscription asked for.
"""

from __future__ import annotations

import contextlib
import copy
import time
import uuid
from datetime import UTC, datetime
from typing import Any

from asyncua import Node, Server, ua
from asyncua.common import event_objects
from asyncua.common.events import get_event_obj_from_type_node
from asyncua.common.methods import uamethod

from controller.service.dispatch.alarms import AlarmDef
from controller.service.dispatch.space import Space

__all__ = ["AlarmConditions", "ACKNOWLEDGE_TYPE_METHOD", "CONDITION_METHODS"]

_CLASS = {
    "process": (ua.ObjectIds.ProcessConditionClassType, "Process"),
    "system": (ua.ObjectIds.SystemConditionClassType, "System"),
}
ACKNOWLEDGE_TYPE_METHOD = ua.NodeId(ua.ObjectIds.AcknowledgeableConditionType_Acknowledge)
CONDITION_METHODS = {
    ua.NodeId(ua.ObjectIds.AcknowledgeableConditionType_Acknowledge): "Acknowledge",
    ua.NodeId(ua.ObjectIds.ConditionType_Enable): "Enable",
    ua.NodeId(ua.ObjectIds.ConditionType_Disable): "Disable",
    ua.NodeId(ua.ObjectIds.ConditionType_AddComment): "AddComment",
}
"""The type's methods a client may call on a condition (by the type's NodeId or the instance's)."""
_LIMIT_STATE = {
    "HighHigh": ua.ObjectIds.ExclusiveLimitStateMachineType_HighHigh,
    "High": ua.ObjectIds.ExclusiveLimitStateMachineType_High,
    "Low": ua.ObjectIds.ExclusiveLimitStateMachineType_Low,
    "LowLow": ua.ObjectIds.ExclusiveLimitStateMachineType_LowLow,
}


def _set(ev: Any, name: str, value: Any, vtype: ua.VariantType) -> None:
    # add_property also fixes the generated classes' NodeId "types" (UtcTime, Duration), which
    # a Variant cannot take.
    ev.add_property(name, value, vtype)


def _fresh(value: Any) -> Any:
    """A copy of a cached answer the caller may change: a list of fresh items. A Node is a handle on the
    server (it holds its queues and cannot be deep-copied): a shallow copy of it is a fresh handle."""
    if isinstance(value, list):
        return [_fresh(v) for v in value]
    if isinstance(value, Node):
        return copy.copy(value)
    return copy.deepcopy(value)


@contextlib.contextmanager
def _type_browsing_cached():
    """While conditions are instantiated: what asyncua reads of the standard types (namespace 0, which
    does not change) is read once, not once per condition (some 400 browses each)."""
    import asyncua.common.instantiate_util as iu
    from asyncua.common.node import Node as _Node

    cache: dict = {}
    originals = {"get_children_descriptions": _Node.get_children_descriptions,
                 "get_referenced_nodes": _Node.get_referenced_nodes, "read_attributes": _Node.read_attributes}
    orig_super = iu.get_node_supertypes

    def cached(name: str):
        fn = originals[name]

        async def wrapper(self, *args, **kw):
            if self.nodeid.NamespaceIndex != 0:
                return await fn(self, *args, **kw)
            key = (name, self.nodeid, repr(args), repr(sorted(kw.items())))
            if key not in cache:
                cache[key] = await fn(self, *args, **kw)
            return _fresh(cache[key])
        return wrapper

    async def supertypes(node, includeitself: bool = False, skipbase: bool = True):
        key = ("supertypes", node.nodeid, includeitself, skipbase)
        if node.nodeid.NamespaceIndex != 0:
            return await orig_super(node, includeitself, skipbase)
        if key not in cache:
            cache[key] = await orig_super(node, includeitself, skipbase)
        return list(cache[key])

    try:
        for name in originals:
            setattr(_Node, name, cached(name))
        iu.get_node_supertypes = supertypes
        yield
    finally:
        for name, fn in originals.items():
            setattr(_Node, name, fn)
        iu.get_node_supertypes = orig_super


class AlarmConditions:
    def __init__(self, server: Server, space: Space, defs: dict[str, AlarmDef]):
        self.server, self.space, self.defs = server, space, defs
        self.fired = 0
        self.conditions: dict[str, ua.NodeId] = {}
        self.methods: dict[ua.NodeId, tuple[str, str]] = {}
        """Instance method node -> (alarm, method name)."""
        self._children: dict[str, set[ua.NodeId]] = {}
        self._applied: dict[str, str] = {}
        self._retained: dict[str, Any] = {}
        self._refresh_events: dict[int, Any] = {}
        self.emitters: tuple[ua.NodeId, ...] = ()

    # ------------------------------------------------------------------ the address space
    async def declare(self) -> None:
        """Create the condition objects, their references, and make Pipeline an event notifier."""
        server, space = self.server, self.space
        idx = space.idx
        pipeline = server.get_node(space.id(""))
        alarms = await pipeline.add_folder(ua.NodeId("Pipeline.Alarms", idx), ua.QualifiedName("Alarms", idx))
        space.nodes["Alarms"] = alarms.nodeid
        refs: list[ua.AddReferencesItem] = []

        def ref(source: ua.NodeId, rtype: int, target: ua.NodeId, cls: ua.NodeClass, both: bool = False) -> None:
            # asyncua keeps a reference on its source only: ``both`` adds the inverse on the target (browsing
            # up, and an exported NodeSet that restores the reference from our nodes alone).
            for src, tgt, forward, tcls in ((source, target, True, cls),) + (
                    ((target, source, False, ua.NodeClass.Object),) if both else ()):
                r = ua.AddReferencesItem()
                r.IsForward, r.ReferenceTypeId, r.SourceNodeId = forward, ua.NodeId(rtype), src
                r.TargetNodeClass, r.TargetNodeId = tcls, tgt
                refs.append(r)

        for etype in (ua.ObjectIds.ExclusiveLimitAlarmType, ua.ObjectIds.OffNormalAlarmType):
            for source in (ua.NodeId(ua.ObjectIds.Server), pipeline.nodeid):
                ref(source, ua.ObjectIds.GeneratesEvent, ua.NodeId(etype), ua.NodeClass.ObjectType)
        ref(ua.NodeId(ua.ObjectIds.Server), ua.ObjectIds.HasNotifier, pipeline.nodeid, ua.NodeClass.Object, both=True)
        for d in self.defs.values():
            etype = ua.ObjectIds.ExclusiveLimitAlarmType if d.kind == "limit" else ua.ObjectIds.OffNormalAlarmType
            nodeid = ua.NodeId(f"Pipeline.Alarms.{d.name}", idx)
            with _type_browsing_cached():
                cond = await alarms.add_object(nodeid, ua.QualifiedName(d.name, idx), objecttype=etype,
                                               instantiate_optional=False)
            for k, v in d.limits.items():
                await cond.add_property(ua.NodeId(f"Pipeline.Alarms.{d.name}.{k}", idx), ua.QualifiedName(k, 0),
                                        ua.Variant(float(v), ua.VariantType.Double))
            await cond.write_attribute(ua.AttributeIds.Description, ua.DataValue(ua.Variant(
                ua.LocalizedText(d.description))))
            self.conditions[d.name] = cond.nodeid
            space.nodes[f"Alarms/{d.name}"] = cond.nodeid
            ref(pipeline.nodeid, ua.ObjectIds.HasCondition, cond.nodeid, ua.NodeClass.Object, both=True)
            self._children[d.name] = await self._descendants(cond)
            for method_name in CONDITION_METHODS.values():
                mid = ua.NodeId(f"Pipeline.Alarms.{d.name}.{method_name}", idx)
                if mid in self._children[d.name]:
                    self.methods[mid] = (d.name, method_name)
            await self._write_static(d)
        for res in await server.iserver.isession.add_references(refs):
            res.check()
        await pipeline.set_event_notifier([ua.EventNotifier.SubscribeToEvents])
        self.emitters = (ua.NodeId(ua.ObjectIds.Server), pipeline.nodeid)
        for etype in (ua.ObjectIds.RefreshStartEventType, ua.ObjectIds.RefreshEndEventType):
            self._refresh_events[etype] = await get_event_obj_from_type_node(
                Node(server.iserver.isession, ua.NodeId(etype)))
        # ConditionRefresh(2): ours replays every retained condition to both notifiers.
        for mid in (ua.ObjectIds.ConditionType_ConditionRefresh, ua.ObjectIds.ConditionType_ConditionRefresh2):
            server.iserver.isession.add_method_callback(ua.NodeId(mid), self._condition_refresh)

    @staticmethod
    async def _descendants(node: Node) -> set[ua.NodeId]:
        out: set[ua.NodeId] = set()
        todo = [node]
        while todo:
            n = todo.pop()
            for child in await n.get_children():
                if child.nodeid not in out:
                    out.add(child.nodeid)
                    todo.append(child)
        return out

    async def _write(self, name: str, leaf: str, value: Any, vtype: ua.VariantType, when: datetime) -> None:
        nodeid = ua.NodeId(f"Pipeline.Alarms.{name}.{leaf}", self.space.idx)
        if nodeid in self._children[name]:
            await self.server.write_attribute_value(
                nodeid, ua.DataValue(ua.Variant(value, vtype), SourceTimestamp=when, ServerTimestamp=when))

    async def _write_static(self, d: AlarmDef) -> None:
        now = datetime.now(UTC)
        class_id, class_name = _CLASS[d.condition_class]
        source = self.space.id(d.source)
        V = ua.VariantType
        for leaf, value, vtype in (
            ("EventType", ua.NodeId(ua.ObjectIds.ExclusiveLimitAlarmType if d.kind == "limit"
                                    else ua.ObjectIds.OffNormalAlarmType), V.NodeId),
            ("SourceNode", source, V.NodeId), ("SourceName", d.source, V.String),
            ("ConditionName", d.name, V.String), ("ConditionClassId", ua.NodeId(class_id), V.NodeId),
            ("ConditionClassName", ua.LocalizedText(class_name), V.LocalizedText),
            ("BranchId", ua.NodeId(), V.NodeId), ("InputNode", source, V.NodeId),
            ("EnabledState", ua.LocalizedText("Enabled"), V.LocalizedText), ("EnabledState.Id", True, V.Boolean),
            ("ActiveState", ua.LocalizedText("Inactive"), V.LocalizedText), ("ActiveState.Id", False, V.Boolean),
            ("AckedState", ua.LocalizedText("Acknowledged"), V.LocalizedText), ("AckedState.Id", True, V.Boolean),
            ("Retain", False, V.Boolean), ("Severity", 1, V.UInt16), ("LastSeverity", 1, V.UInt16),
            ("Quality", ua.StatusCode(ua.StatusCodes.Good), V.StatusCode),
            ("Message", ua.LocalizedText(f"{d.name}: {d.description}"), V.LocalizedText),
            ("Comment", ua.LocalizedText(""), V.LocalizedText), ("ClientUserId", "", V.String),
            ("SuppressedOrShelved", False, V.Boolean), ("NormalState", source, V.NodeId),
        ):
            await self._write(d.name, leaf, value, vtype, now)

    def name_of(self, nodeid: ua.NodeId) -> str | None:
        for name, cid in self.conditions.items():
            if cid == nodeid:
                return name
        return None

    # ------------------------------------------------------------------ state from the cycle process
    async def apply(self, name: str, s: dict[str, Any], link_ok: bool = True) -> bool:
        """Show an alarm's state; fire its event when the EventId is new. True when an event was fired."""
        eid = s.get("event_id") or ""
        if not eid or self._applied.get(name) == eid:
            return False
        self._applied[name] = eid
        d = self.defs[name]
        ev = self._event(d, s)
        when = ev.Time
        V = ua.VariantType
        for leaf, value, vtype in (
            ("EventId", ev.EventId, V.ByteString), ("Time", when, V.DateTime), ("ReceiveTime", when, V.DateTime),
            ("Message", ev.Message, V.LocalizedText), ("Severity", ev.Severity, V.UInt16),
            ("LastSeverity", int(s.get("last_severity") or ev.Severity), V.UInt16), ("Retain", ev.Retain, V.Boolean),
            ("ActiveState", ev.ActiveState, V.LocalizedText), ("ActiveState.Id", s["active"], V.Boolean),
            ("AckedState", ev.AckedState, V.LocalizedText), ("AckedState.Id", s["acked"], V.Boolean),
            ("Comment", ua.LocalizedText(s.get("comment", "")), V.LocalizedText),
            ("ClientUserId", s.get("acked_by", ""), V.String),
        ):
            await self._write(name, leaf, value, vtype, when)
        if d.kind == "limit":
            level = s.get("level", "")
            await self._write(name, "LimitState.CurrentState", ua.LocalizedText(level), V.LocalizedText, when)
            await self._write(name, "LimitState.CurrentState.Id",
                              ua.NodeId(_LIMIT_STATE[level]) if level in _LIMIT_STATE else ua.NodeId(), V.NodeId, when)
        if ev.Retain:
            self._retained[name] = ev
        else:
            self._retained.pop(name, None)
        await self._trigger(ev)
        self.fired += 1
        return True

    def _event(self, d: AlarmDef, s: dict[str, Any]):
        ev = event_objects.ExclusiveLimitAlarm() if d.kind == "limit" else event_objects.OffNormalAlarm()
        now = datetime.now(UTC)
        ev.emitting_node = ua.NodeId(ua.ObjectIds.Server)
        ev.EventId = bytes.fromhex(s["event_id"])
        ev.SourceNode = self.space.id(d.source)
        ev.SourceName = d.source
        ev.Time = ev.ReceiveTime = now
        tz = ua.TimeZoneDataType()
        lt = time.localtime()
        tz.Offset = lt.tm_gmtoff // 60
        tz.DaylightSavingInOffset = bool(lt.tm_isdst > 0)
        ev.LocalTime = tz
        ev.Message = ua.LocalizedText(s.get("message", ""))
        ev.Severity = max(1, int(s.get("severity") or 1))
        class_id, class_name = _CLASS[d.condition_class]
        ev.ConditionClassId = ua.NodeId(class_id)
        ev.ConditionClassName = ua.LocalizedText(class_name)
        ev.ConditionName = d.name
        ev.BranchId = ua.NodeId()
        ev.Retain = bool(s.get("retain", s["active"] or not s["acked"]))
        active, acked = bool(s["active"]), bool(s["acked"])
        _set(ev, "NodeId", self.conditions[d.name], ua.VariantType.NodeId)
        _set(ev, "EnabledState", ua.LocalizedText("Enabled"), ua.VariantType.LocalizedText)
        _set(ev, "EnabledState/Id", True, ua.VariantType.Boolean)
        _set(ev, "ActiveState", ua.LocalizedText("Active" if active else "Inactive"), ua.VariantType.LocalizedText)
        _set(ev, "ActiveState/Id", active, ua.VariantType.Boolean)
        _set(ev, "ActiveState/TransitionTime", now, ua.VariantType.DateTime)
        _set(ev, "AckedState", ua.LocalizedText("Acknowledged" if acked else "Unacknowledged"),
             ua.VariantType.LocalizedText)
        _set(ev, "AckedState/Id", acked, ua.VariantType.Boolean)
        _set(ev, "Quality", ua.StatusCode(ua.StatusCodes.Good), ua.VariantType.StatusCode)
        _set(ev, "LastSeverity", int(s.get("last_severity") or ev.Severity), ua.VariantType.UInt16)
        _set(ev, "Comment", ua.LocalizedText(s.get("comment", "")), ua.VariantType.LocalizedText)
        _set(ev, "ClientUserId", s.get("acked_by", ""), ua.VariantType.String)
        _set(ev, "InputNode", ev.SourceNode, ua.VariantType.NodeId)
        _set(ev, "SuppressedOrShelved", False, ua.VariantType.Boolean)
        if d.kind == "limit":
            _set(ev, "LimitState/CurrentState", ua.LocalizedText(s.get("level", "")), ua.VariantType.LocalizedText)
        for k, v in d.limits.items():
            _set(ev, k, float(v), ua.VariantType.Double)
        return ev

    async def _trigger(self, ev: Any, subscription_id: int | None = None, mid: int | None = None) -> None:
        """Deliver one event to every event monitored item on Server and on Pipeline."""
        subs = self.server.iserver.subscription_service.subscriptions
        targets = [subs[subscription_id]] if subscription_id is not None and subscription_id in subs else (
            list(subs.values()) if subscription_id is None else [])
        for emitter in self.emitters:
            one = copy.copy(ev)
            one.emitting_node = emitter
            for sub in targets:
                await sub.monitored_item_srv.trigger_event(one, mid)

    @uamethod
    async def _condition_refresh(self, parent: Any, subscription_id: int, mid: int | None = None):
        subs = self.server.iserver.subscription_service.subscriptions
        if subscription_id not in subs:
            return ua.StatusCode(ua.StatusCodes.BadSubscriptionIdInvalid)
        if mid is not None and mid not in subs[subscription_id].monitored_item_srv._monitored_items:
            return ua.StatusCode(ua.StatusCodes.BadMonitoredItemIdInvalid)
        for etype in (ua.ObjectIds.RefreshStartEventType, None, ua.ObjectIds.RefreshEndEventType):
            if etype is None:
                for ev in list(self._retained.values()):
                    await self._trigger(ev, subscription_id, mid)
                continue
            ev = copy.copy(self._refresh_events[etype])
            ev.EventId = uuid.uuid4().bytes
            ev.Time = ev.ReceiveTime = datetime.now(UTC)
            ev.SourceNode = ua.NodeId(ua.ObjectIds.Server)
            ev.Severity = 1
            await self._trigger(ev, subscription_id, mid)
        return None
