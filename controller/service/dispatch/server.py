"""The dispatch OPC UA server: the controller service's face to the dispatch centre.

``DispatchServer(request, plant, config, static)`` runs in the dispatch
process (``controller.service.dispatch.process``), never in the cycle's::

    server = DispatchServer(request, plant, config, static)  # request: async (command) -> answer
    await server.start()                 # returns the endpoint URL
    await server.publish(snapshot)       # every snapshot from the cycle process
    await server.mark_stale()            # the cycle process is silent: every measurement Uncertain
    await server.stop()

``static`` is what the address space is built from (ranges, cycle time,
operating controller, PID tuning: ``OperatorDesk.static``); a snapshot is
``OperatorDesk.snapshot`` (values, operator state, alarm states).

``start`` builds the address space (``controller.service.dispatch.space``)
and the alarm conditions (``controller.service.dispatch.events``), closes
asyncua's open defaults (``controller.service.dispatch.access``), bounds
what clients may cost (``controller.service.dispatch.limits``), creates
the server certificate when missing (``controller.service.dispatch.security``),
fills in BuildInfo (the ``oilpipe`` package's name and version),
ServerProfileArray and HistoryServerCapabilities, historizes the key
variables (``controller.service.dispatch.history``) and listens.
``publish`` writes each snapshot's values (asyncua value callbacks would not
notify subscribers) and shows the alarms; it does not block on clients.
Operator writes and method calls go to the cycle process as commands
(``controller.service.dispatch.commands``). See ``docs/dispatch-opcua.md``.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from collections.abc import Awaitable, Callable
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

from asyncua import ua

from controller.modes import Mode
from controller.service.dispatch.access import (
    DispatchInternalServer,
    DispatchUserManager,
    RolePermissions,
)
from controller.service.dispatch.alarms import alarm_definitions
from controller.service.dispatch.commands import DispatchCommands
from controller.service.dispatch.config import NAMESPACE_URI, DispatchConfig
from controller.service.dispatch.events import AlarmConditions
from controller.service.dispatch.history import PrunedHistorySQLite
from controller.service.dispatch.limits import (
    HashPool,
    LimitedServer,
    LoginGuard,
    NetLimits,
    NetStats,
)
from controller.service.dispatch.security import ClientTrust, ensure_server_certificate
from controller.service.dispatch.space import (
    Space,
    build_space,
    pipeline_methods,
    pipeline_variables,
)
from controller.service.dispatch.users import UserStore
from controller.service.handle import AuditRecord
from controller.service.telemetry import package_version
from oilline.config import PlantConfig

__all__ = ["DispatchServer", "SharedValue", "SERVER_PROFILES", "HISTORY_MAX_VALUES", "build_info"]

log = logging.getLogger(__name__)

GOOD = ua.StatusCode(ua.StatusCodes.Good)
INITIAL = ua.StatusCode(ua.StatusCodes.UncertainInitialValue)
"""Before the first cycle: nothing measured yet (and no fake zero flow in the history)."""
STALE = ua.StatusCode(ua.StatusCodes.UncertainLastUsableValue)
"""A bad measurement or a missing estimate: the last value stays, marked Uncertain (a Bad status would null it)."""

HISTORY_MAX_VALUES = 10000
"""Most values one HistoryRead returns per node (a continuation point gives the rest)."""
SERVER_PROFILES = (
    "http://opcfoundation.org/UA-Profile/Server/EmbeddedDataChangeSubscription",
    "http://opcfoundation.org/UA-Profile/Server/DataAccess",
    "http://opcfoundation.org/UA-Profile/Server/Methods",
    "http://opcfoundation.org/UA-Profile/Server/StandardEventSubscription",
    "http://opcfoundation.org/UA-Profile/Server/AddressSpaceNotifier",
    "http://opcfoundation.org/UA-Profile/Server/ACAddressSpaceInstance",
    "http://opcfoundation.org/UA-Profile/Server/ACExclusiveAlarming",
    "http://opcfoundation.org/UA-Profile/Server/HistoricalRawData",
)
"""The facets the server implements (no full server profile is claimed: asyncua has no BrowseNext)."""

_OPERATION = {
    str(Mode.STARTING): "sequence",
    str(Mode.STOPPING): "sequence",
    str(Mode.MANUAL): "manual",
    str(Mode.STOPPED): "off",
}
_COUNTS = ("CycleCount", "CycleOverruns")
"""Counts are known before the first cycle (0): Good from the start."""


class SharedValue(ua.DataValue):
    """A DataValue that monitored items may share instead of deep-copying.

    asyncua deep-copies the value for every monitored item on every change
    (some 20 us each, the largest cost of a cycle with many subscribers).
    The values this server writes are scalars in a new DataValue each time,
    never changed afterwards, so one copy serves every monitored item.
    """

    __slots__ = ()

    def __deepcopy__(self, memo) -> SharedValue:
        return self


_INITIAL_VALUE = {ua.VariantType.Double: 0.0, ua.VariantType.Boolean: False, ua.VariantType.String: "",
                  ua.VariantType.UInt64: 0}


def build_info() -> dict[str, Any]:
    """BuildInfo from the installed ``oilpipe`` distribution's metadata."""
    from importlib.metadata import PackageNotFoundError, distribution

    version = package_version()
    built = datetime.now(UTC)
    name = "oilpipe"
    try:
        dist = distribution("oilpipe")
        name = dist.metadata["Name"] or name
        meta = [f for f in (dist.files or []) if f.name in ("METADATA", "PKG-INFO")]
        if meta:
            built = datetime.fromtimestamp(Path(str(dist.locate_file(meta[0]))).stat().st_mtime, UTC)
    except (PackageNotFoundError, OSError, KeyError):
        pass
    return {"product_uri": "urn:oilpipe", "manufacturer_name": "oilpipe", "product_name": name,
            "software_version": version, "build_number": version, "build_date": built}


async def _refuse_direct_call(parent: ua.NodeId, *args: Any) -> ua.StatusCode:
    """asyncua's method service never runs our methods: the session does, with the user."""
    return ua.StatusCode(ua.StatusCodes.BadUserAccessDenied)


Request = Callable[[dict[str, Any]], Awaitable[dict[str, Any]]]


class DispatchServer:
    def __init__(self, request: Request, plant: PlantConfig, config: DispatchConfig, static: dict[str, Any],
                 audit_size: int = 1000):
        self.plant = plant
        self.config = config
        self.static = static
        self.audit: deque[AuditRecord] = deque(maxlen=audit_size)
        """The operator requests this server decided itself (role, type, refusals while the controller is out)."""
        self.endpoint_url = config.endpoint
        self.server: LimitedServer | None = None
        self.space: Space | None = None
        self.history: PrunedHistorySQLite | None = None
        sec = config.security
        self.users = UserStore(sec.users_file, sec.max_failed_logins, sec.lockout_s)
        self.trust = ClientTrust(sec.trusted_dir, sec.crl_dir, sec.rejected_dir)
        self.stats = NetStats()
        self.guard = LoginGuard(sec.max_failed_logins_per_address, sec.address_window_s, sec.address_lockout_s)
        self.pool = HashPool(sec.hash_workers, sec.max_pending_logins)
        self.user_manager = DispatchUserManager(self.users, sec.anonymous_viewer, self.guard, self.pool, self.stats)
        self._audit_listeners: list = []
        self._request = request
        stations = [s.name for s in plant.pipeline.stations]
        self.commands = DispatchCommands(self._send, config.commands, self._record_own, stations)
        self.defs = {d.name: d for d in alarm_definitions(plant, config.alarms)}
        self.conditions: AlarmConditions | None = None
        self._last: dict[ua.NodeId, tuple[Any, int]] = {}
        self.snapshot: dict[str, Any] | None = None
        self.stale = False
        self.publish_ms = 0.0

    async def _send(self, doc: dict[str, Any]) -> dict[str, Any]:
        return await self._request(doc)

    def _record_own(self, rec: AuditRecord) -> None:
        """A request decided here (role, type checks, refusals while the controller cannot answer)."""
        self.audit.append(rec)
        for fn in list(self._audit_listeners):
            try:
                fn(rec)
            except Exception:  # a listener must never break a client's request
                log.exception("dispatch audit listener failed")

    def add_audit_listener(self, fn) -> Callable[[], None]:
        """Records of the requests the dispatch server refused itself; returns the unsubscribe callable."""
        self._audit_listeners.append(fn)
        return lambda: self._audit_listeners.remove(fn) if fn in self._audit_listeners else None

    @property
    def net_limits(self) -> NetLimits:
        lim = self.config.limits
        return NetLimits(max_connections=lim.max_connections,
                         max_connections_per_address=lim.max_connections_per_address,
                         max_message_bytes=lim.max_message_bytes, max_chunk_bytes=lim.max_chunk_bytes,
                         max_chunk_count=lim.max_chunk_count, hello_timeout_s=lim.hello_timeout_s,
                         presignin_timeout_s=lim.presignin_timeout_s, max_pending_messages=lim.max_pending_messages,
                         max_queued_bytes=lim.max_queued_bytes)

    # Life cycle ----------------------------------------------------------------
    async def build(self, listen: bool = True) -> None:
        """The server and its address space; ``listen=False`` builds it without a network (the exporter)."""
        cfg, sec = self.config, self.config.security
        self.users.reload()
        await self.trust.load()
        iserver = DispatchInternalServer(self.user_manager, self.commands, self.trust, sec.allow_none_endpoint,
                                         cfg.limits.max_sessions)
        iserver.bind_condition_methods = True  # ConditionRefresh
        iserver.max_subscriptions = cfg.limits.max_subscriptions
        iserver.max_session_timeout_ms = cfg.limits.max_session_timeout_s * 1e3
        server = LimitedServer(iserver=iserver)
        server.configure_limits(self.net_limits, self.stats, self.user_manager.verify)
        if cfg.history.enabled and listen:
            self.history = PrunedHistorySQLite(cfg.history.database, cfg.history.prune_interval_s,
                                               HISTORY_MAX_VALUES)
            iserver.history_manager.set_storage(self.history)
        await server.init()
        self.server = server
        await self._configure(server, certificates=listen)

    async def start(self) -> str:
        """Build, secure and open the server; returns the endpoint URL (the real port if 0 was asked)."""
        cfg, sec = self.config, self.config.security
        await self.build()
        server = self.server
        assert server is not None
        started = False
        try:
            await server.start()
            started = True
            if server.bserver is not None and urlparse(cfg.endpoint).port == 0:
                u = urlparse(cfg.endpoint)
                self.endpoint_url = f"opc.tcp://{u.hostname}:{server.bserver.port}{u.path}"
            await self._historize(server)
        except BaseException:
            self.server = None
            if started:
                await server.stop()
            else:  # asyncua stops its internal server itself when start() fails, not before
                await server.iserver.stop()
            self.pool.close()
            raise
        log.info("dispatch OPC UA server on %s (%s), users file %s", self.endpoint_url,
                 ", ".join(f"{p}/{m}" for p in sec.policies for m in sec.modes)
                 + (", None" if sec.allow_none_endpoint else ""), sec.users_file)
        return self.endpoint_url

    async def _configure(self, server: LimitedServer, certificates: bool = True) -> None:
        cfg, sec = self.config, self.config.security
        server.set_endpoint(cfg.endpoint)
        server.set_server_name(cfg.server_name)
        server.product_uri = "urn:oilpipe"
        server.manufacturer_name = "oilpipe"
        await server.set_application_uri(cfg.application_uri)
        info = build_info()
        await server.set_build_info(info["product_uri"], info["manufacturer_name"], info["product_name"],
                                    info["software_version"], info["build_number"], info["build_date"])
        if certificates:
            host = urlparse(cfg.endpoint).hostname
            await asyncio.to_thread(ensure_server_certificate, sec.certificate, sec.private_key,
                                    cfg.application_uri, host, sec.hostnames, sec.certificate_days)
            await server.load_certificate(str(sec.certificate))
            await server.load_private_key(str(sec.private_key))
        policies = [getattr(ua.SecurityPolicyType, f"{p}_{m}") for p in sec.policies for m in sec.modes]
        if sec.allow_none_endpoint:
            policies.append(ua.SecurityPolicyType.NoSecurity)
            log.warning("the unsecured None endpoint is enabled (allow_none_endpoint): for local work only")
        server.set_security_policy(policies, permission_ruleset=RolePermissions())
        tokens: list[type] = [ua.UserNameIdentityToken]
        if sec.anonymous_viewer:
            tokens.append(ua.AnonymousIdentityToken)
        server.set_identity_tokens(tokens)
        server.set_certificate_validator(self.trust.validate)
        await self._capabilities(server)
        idx = await server.register_namespace(NAMESPACE_URI)
        st = self.static
        ranges = {k: (float(v[0]), float(v[1])) for k, v in st["ranges"].items()}
        variables = pipeline_variables(self.plant, ranges, float(st["cycle_s"]))
        self.space = await build_space(server, idx, variables, pipeline_methods(), _refuse_direct_call)
        self.conditions = AlarmConditions(server, self.space, self.defs)
        await self.conditions.declare()
        self.commands.bind(server, self.space, self.conditions, self._show_alarms, self._show)
        await self._publish_static()

    async def _capabilities(self, server: LimitedServer) -> None:
        """ServerProfileArray, HistoryServerCapabilities and the operation limits the server keeps."""
        V = ua.VariantType
        O = ua.ObjectIds  # noqa: E741
        hist = self.config.history.enabled
        values = [
            (O.Server_ServerCapabilities_ServerProfileArray, list(SERVER_PROFILES), V.String),
            (O.HistoryServerCapabilities_AccessHistoryDataCapability, hist, V.Boolean),
            (O.HistoryServerCapabilities_AccessHistoryEventsCapability, False, V.Boolean),
            (O.HistoryServerCapabilities_MaxReturnDataValues, HISTORY_MAX_VALUES if hist else 0, V.UInt32),
            (O.HistoryServerCapabilities_MaxReturnEventValues, 0, V.UInt32),
            (O.HistoryServerCapabilities_InsertDataCapability, False, V.Boolean),
            (O.HistoryServerCapabilities_ReplaceDataCapability, False, V.Boolean),
            (O.HistoryServerCapabilities_UpdateDataCapability, False, V.Boolean),
            (O.HistoryServerCapabilities_DeleteRawCapability, False, V.Boolean),
            (O.HistoryServerCapabilities_DeleteAtTimeCapability, False, V.Boolean),
            (O.HistoryServerCapabilities_InsertEventCapability, False, V.Boolean),
            (O.HistoryServerCapabilities_ReplaceEventCapability, False, V.Boolean),
            (O.HistoryServerCapabilities_UpdateEventCapability, False, V.Boolean),
            (O.HistoryServerCapabilities_DeleteEventCapability, False, V.Boolean),
            (O.HistoryServerCapabilities_InsertAnnotationCapability, False, V.Boolean),
            (O.HistoryServerCapabilities_ServerTimestampSupported, True, V.Boolean),
        ]
        for ident, value, vtype in values:
            try:
                await server.write_attribute_value(ua.NodeId(ident), ua.DataValue(ua.Variant(value, vtype)))
            except Exception:  # a node this asyncua's standard address space does not have
                log.debug("capability node %s not in the address space", ident)

    async def _historize(self, server: LimitedServer) -> None:
        cfg = self.config
        assert self.space is not None
        if cfg.history.enabled:
            period = timedelta(hours=cfg.history.retention_h)
            for path in cfg.history.variables:
                if path not in self.space.nodes:
                    raise ValueError(f"history.variables: no variable Pipeline/{path}")
                await server.historize_node_data_change(server.get_node(self.space.id(path)), period=period)

    async def stop(self) -> None:
        if self.server is not None:
            server, self.server = self.server, None
            await server.stop()
        self.pool.close()

    # Publication -------------------------------------------------------------------
    async def _write(self, path: str, value: Any, status: ua.StatusCode = GOOD, now: datetime | None = None) -> None:
        """Write a value when it (or its status) changed; a stale value keeps the last one, Uncertain."""
        assert self.server is not None and self.space is not None
        nodeid = self.space.id(path)
        spec = self.space.specs[nodeid]
        prev = self._last.get(nodeid)
        if value is None or (isinstance(value, float) and not math.isfinite(value)):
            status = STALE
            value = prev[0] if prev is not None else spec.initial
            if value is None:
                value = _INITIAL_VALUE.get(spec.vtype, 0.0)
        key = (value, status.value)
        if prev == key:
            return
        self._last[nodeid] = key
        now = now or datetime.now(UTC)
        await self.server.write_attribute_value(
            nodeid, SharedValue(ua.Variant(value, spec.vtype), StatusCode=status, SourceTimestamp=now,
                                ServerTimestamp=now))

    async def _show(self, path: str, value: Any) -> None:
        """An accepted operator write, visible (and historized, with its timestamps) at once."""
        await self._write(path, value, GOOD)

    async def _show_alarms(self, alarms: dict[str, Any]) -> None:
        assert self.conditions is not None
        for name, s in alarms.items():
            if name in self.defs:
                await self.conditions.apply(name, s)

    async def _publish_static(self) -> None:
        assert self.space is not None
        for spec in self.space.specs.values():
            initial = spec.initial if spec.initial is not None else _INITIAL_VALUE.get(spec.vtype, 0.0)
            await self._write(spec.path, initial, GOOD if spec.path in _COUNTS else INITIAL)
        st = self.static
        await self._write("Tuning/OperatingController", str(st["operating"]))
        await self._write("Tuning/CycleTime", float(st["cycle_s"]))
        await self._write("Tuning/PidGain", float(st["pid_kc"]))
        await self._write("Tuning/PidIntegralTime", float(st["pid_ti_s"]))
        await self._write("Tuning/SetpointMinInterval", float(st["setpoint_min_interval_s"]))

    def _values(self, snap: dict[str, Any], link_ok: bool) -> list[tuple[str, Any, ua.StatusCode]]:
        target = snap.get("setpoint_target")
        out: list[tuple[str, Any, ua.StatusCode]] = [
            ("FlowSetpoint", float(target if target is not None else snap["setpoint"]), GOOD),
            ("CycleCount", int(snap["cycle_count"]), GOOD),
            ("CycleOverruns", int(snap["overruns"]), GOOD),
            ("Tuning/SetpointRampRate", float(snap["ramp_rate"]), GOOD),
        ]
        res = snap.get("res")
        if res is None:  # no cycle yet: the operator state only
            out.append(("ControlState", str(snap["mode"]), GOOD))
            return out
        pv, bad, d = res["pv"], res["bad"], res["diag"]

        def measured(tag: str, value: float | None) -> tuple[Any, ua.StatusCode]:
            # With the link down the service publishes its last result again: nothing in it is fresh.
            return value, (STALE if tag in bad or not link_ok else GOOD)

        mode = res["mode"]
        operation = _OPERATION.get(mode) or (str(self.static["operating"]) if mode == str(Mode.AUTO)
                                             else res["fallback_kind"] or "pid")
        unreachable = res["status"] == "setpoint_unreachable" or bool(d.get("setpoint_unreachable"))
        qp = d.get("qp_status")
        alarms = snap.get("alarms") or {}
        lost = bool(alarms.get("PlantLinkLost", {}).get("active"))
        out += [
            ("FlowSetpointActive", float(res["setpoint"]), GOOD),
            ("ControlState", mode, GOOD),
            ("OperationMode", operation, GOOD),
            ("ModeReason", res["reason"], GOOD),
            ("FallbackReason", res["reason"] if mode == str(Mode.FALLBACK) else "", GOOD),
            ("ControllerStatus", res["status"], GOOD),
            ("Flow", *measured("flow_m3_s", pv["flow"])),
            ("FlowEstimate", d.get("flow_estimate_m3_s"), GOOD),
            ("DisturbanceEstimate", d.get("disturbance_estimate_m3_s"), GOOD),
            ("ModelParameterA", d.get("a_hat"), GOOD),
            ("SetpointReachable", not unreachable, GOOD),
            ("PlantLinkOk", link_ok and not lost, GOOD),
            ("BadSignals", ", ".join(f"{t}:{r}" for t, r in sorted(bad.items())), GOOD),
            ("ControllerTime", float(res["t_s"]), GOOD),
            ("LastCycleMs", float(snap["last_cycle_ms"]), GOOD),
            ("SolverStatus", str(qp) if isinstance(qp, str) and qp else "none", GOOD),
            ("Lineup/Active", str(d.get("lineup") or ""), GOOD),
            ("Lineup/Advised", str(d.get("lineup_advice") or ""), GOOD),
            ("Lineup/Ranges", str(d.get("lineup_ranges") or ""), GOOD),
            ("Lineup/Change", str(d.get("lineup_change") or ""), GOOD),
        ]
        manual = snap.get("manual")
        for k, st in enumerate(self.plant.pipeline.stations[:2]):
            p, tag = f"Stations/{st.name}", st.name.lower()
            out += [
                (f"{p}/SpeedCommand", float(res["speeds"][k]), GOOD),
                (f"{p}/ManualSpeed", float(manual[k] if manual else res["speeds"][k]), GOOD),
                (f"{p}/ActualSpeed", *measured(f"{tag}_speed", pv["speeds"][k])),
                (f"{p}/SuctionPressure", *measured(f"{tag}_suction_pressure_bar", pv["suction"][k])),
                (f"{p}/DischargePressure", *measured(f"{tag}_discharge_pressure_bar", pv["discharge"][k])),
                (f"{p}/Running", bool(res["run"][k]), GOOD),
            ]
        return out

    async def publish(self, snapshot: dict[str, Any]) -> None:
        """One snapshot of the cycle process: values, then the alarms (an event for each new EventId)."""
        if self.server is None:
            return
        t0 = time.perf_counter()
        self.snapshot, self.stale = snapshot, False
        await self._publish_values(snapshot, bool(snapshot.get("link_up", True)))
        assert self.conditions is not None
        for name, s in (snapshot.get("alarms") or {}).items():
            if name in self.defs:
                await self.conditions.apply(name, s)
        self.publish_ms = (time.perf_counter() - t0) * 1e3

    async def _publish_values(self, snapshot: dict[str, Any], link_ok: bool) -> None:
        now = datetime.now(UTC)
        for path, value, status in self._values(snapshot, link_ok):
            await self._write(path, value, status, now)

    async def mark_stale(self) -> None:
        """The cycle process sends nothing (hung, restarting): the last values stay, Uncertain."""
        if self.server is None or self.snapshot is None or self.stale:
            return
        self.stale = True
        await self._publish_values(self.snapshot, False)

