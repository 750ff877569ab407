"""The same tags over OPC UA: an asyncua server whose address space is built from the tag table.

Each tag is a variable with the string node id of its ``opcua`` entry in
the table's namespace (``ns=<index of urn:oilpipe:plant>;s=Plant.Measurements.flow_m3_s``),
under folders that follow the dotted path. Values are engineering values:

========================  ===========================================
tag type                  OPC UA variant
========================  ===========================================
float32                   Float (the same float32 as on Modbus)
uint16, uint32 unscaled   UInt16, UInt32
uint32 with a scale       Double (``sim_time_s`` in seconds)
bool                      Boolean
========================  ===========================================

Ranged tags carry ``EURange`` and ``EngineeringUnits`` properties. A
measurement's quality is its status code: Good; BadSensorFailure (NaN);
BadOutOfRange (out-of-range code); UncertainLastUsableValue (no reading,
last value kept). OPC UA nulls the value of a Bad status.

Writes: the attribute service is replaced by one that refuses writes to
read-only tags (BadNotWritable) and values the tag table refuses
(BadOutOfRange) before anything reaches the plant; good writes go to the
plant process exactly as Modbus writes do, so a lockstep step requested over
OPC UA also completes before the write's answer.

Who may write: the same :class:`plant_sim.guard.WriteGuard` as the Modbus
face. asyncua 2.1 names each external session after its connection's
peer address (``UaProcessor`` creates it with ``transport.get_extra_info("peername")``)
but hands the attribute service only the user; so the server's
``create_session`` is replaced by one that makes peer-aware sessions,
which set the peer in a context variable around their ``write``, and report
their end (``close_session``) to the guard. One write request is one frame:
from an address outside the allowed writers, or carrying a heartbeat that is
not newer than the last accepted one, or from a session other than the active
controller without a newer heartbeat, every plant node in it is refused with
BadUserAccessDenied and nothing is applied. In-process writes (no session
peer) are not checked.
"""

from __future__ import annotations

import contextvars
import logging
import math
from collections.abc import Mapping

from asyncua import Node, Server, ua
from asyncua.server.address_space import AttributeService
from asyncua.server.internal_session import InternalSession
from asyncua.server.user_managers import User, UserRole

from oilline.tagcodec import CodecError, Reading, TagCodec, validate_command
from oilline.tags import Tag
from plant_sim.guard import Peer, WriteGuard
from plant_sim.modbus_server import CommandHandler, CommandRefused

__all__ = ["OpcuaPlcServer", "variant_type"]

log = logging.getLogger("plant_sim.opcua")

_SESSION_PEER: contextvars.ContextVar[Peer | None] = contextvars.ContextVar("opcua_session_peer", default=None)

_STATUS = {
    "good": ua.StatusCodes.Good,
    "nan": ua.StatusCodes.BadSensorFailure,
    "out_of_range": ua.StatusCodes.BadOutOfRange,
    "no_reading": ua.StatusCodes.UncertainLastUsableValue,
}


def variant_type(tag: Tag) -> ua.VariantType:
    if tag.type == "bool":
        return ua.VariantType.Boolean
    if tag.type == "float32":
        return ua.VariantType.Float
    if tag.scale != 1.0:
        return ua.VariantType.Double
    return ua.VariantType.UInt16 if tag.type == "uint16" else ua.VariantType.UInt32


def _python_value(tag: Tag, value: object) -> object:
    vt = variant_type(tag)
    if vt == ua.VariantType.Boolean:
        return bool(value)
    if vt in (ua.VariantType.Float, ua.VariantType.Double):
        return float(value)
    return int(value)  # type: ignore[call-overload]


class _PeerSession(InternalSession):
    """An external session that knows its client's address and reports its end."""

    owner: OpcuaPlcServer | None = None

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        name = self.name  # the connection's peername (host, port, ...) for external sessions
        self.peer: Peer | None = None  # internal sessions: in-process writes
        if isinstance(name, tuple) and len(name) >= 2:
            self.peer = Peer("opcua", str(name[0]), int(name[1]))
        elif self.external:
            self.peer = Peer("opcua", "?", 0)  # an unknown address is no allowed writer

    async def write(self, params: ua.WriteParameters) -> list[ua.StatusCode]:
        token = _SESSION_PEER.set(self.peer)
        try:
            return await super().write(params)
        finally:
            _SESSION_PEER.reset(token)

    async def close_session(self, delete_subs: bool = True) -> None:
        await super().close_session(delete_subs)
        if self.peer is not None and self.owner is not None:
            self.owner.guard.clear_active("its OPC UA session closed", self.peer)


class _ValidatingAttributeService(AttributeService):
    """Client writes to the plant's nodes are checked against the tag table and the guard first."""

    def __init__(self, aspace, owner: OpcuaPlcServer):
        super().__init__(aspace)
        self._owner = owner

    async def write(self, params: ua.WriteParameters, user: User | None = None) -> list[ua.StatusCode]:
        user = user if user is not None else User(role=UserRole.Admin)  # the base class's default
        owner = self._owner
        peer = _SESSION_PEER.get()
        plant_nodes = [i for i, wv in enumerate(params.NodesToWrite) if wv.NodeId in owner.tag_by_node]
        denied = ua.StatusCode(ua.StatusCodes.BadUserAccessDenied)
        results: list[ua.StatusCode | None] = [None] * len(params.NodesToWrite)
        checked: dict[int, tuple[Tag, object]] = {}
        # 1. the writer's address, before anything is decoded
        if plant_nodes and peer is not None and not owner.guard.writer_allowed(peer):
            owner.refuse_request(peer, "writer_not_allowed", [owner.tag_by_node[params.NodesToWrite[i].NodeId].name
                                                              for i in plant_nodes],
                                 f"address not among the allowed writers {list(owner.guard.allowed_writers)}")
            for i in plant_nodes:
                results[i] = denied
            plant_nodes = []
        # 2. each plant node on its own: writable, variant type, range
        for i in plant_nodes:
            wv = params.NodesToWrite[i]
            tag = owner.tag_by_node[wv.NodeId]
            code, value = owner.check_write(tag, wv, peer)
            if code is not None:
                results[i] = ua.StatusCode(code)
            else:
                checked[i] = (tag, value)
        # 3. the request as one frame: heartbeat freshness, active controller
        changes = {tag.name: value for tag, value in checked.values()}
        if checked and peer is not None:
            refusal = owner.guard.check(peer, changes)
            if refusal is not None:
                owner.refuse_request(peer, refusal[0], sorted(changes), refusal[1])
                for i in checked:
                    results[i] = denied
                checked = {}
        # 4. apply: plant nodes through the plant process, then the node values
        accepted: dict[str, object] = {}
        for i, wv in enumerate(params.NodesToWrite):
            if i in checked:
                tag, value = checked[i]
                code = await owner.apply_write(tag, value, wv, peer)
                if code is not None:
                    results[i] = ua.StatusCode(code)
                    continue
                accepted[tag.name] = value
            if results[i] is None:
                results[i] = (await super().write(ua.WriteParameters(NodesToWrite=[wv]), user))[0]
        if accepted and peer is not None:
            owner.guard.accept(peer, accepted)
        return results  # type: ignore[return-value]


class OpcuaPlcServer:
    """OPC UA server of the station PLCs (``--opcua``)."""

    def __init__(
        self,
        codec: TagCodec,
        on_commands: CommandHandler,
        command_image: Mapping[str, object],
        guard: WriteGuard,
        endpoint: str | None = None,
    ):
        self.codec = codec
        self.on_commands = on_commands
        self.command_image = command_image
        self.guard = guard
        self.endpoint = endpoint or codec.table.opcua.endpoint
        self.refused_writes = 0
        self.tag_by_node: dict[ua.NodeId, Tag] = {}
        self.node_of: dict[str, ua.NodeId] = {}
        self._server: Server | None = None

    async def start(self) -> str:
        """Build the address space and listen; returns the endpoint URL."""
        server = Server()
        await server.init()
        server.set_endpoint(self.endpoint)
        server.set_server_name("oilpipe plant simulator (station PLCs)")
        server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
        idx = await server.register_namespace(self.codec.table.opcua.namespace_uri)
        folders: dict[str, Node] = {}
        objects = server.nodes.objects
        for tag in self.codec.table.tags:
            *path, leaf = tag.opcua.split(".")
            parent = objects
            for depth in range(len(path)):
                key = ".".join(path[: depth + 1])
                if key not in folders:
                    folders[key] = await parent.add_folder(ua.NodeId(key, idx), ua.QualifiedName(path[depth], idx))
                parent = folders[key]
            nodeid = ua.NodeId(tag.opcua, idx)
            initial = self.command_image.get(tag.name, False if tag.type == "bool" else 0)
            var = await parent.add_variable(
                nodeid, ua.QualifiedName(leaf, idx), _python_value(tag, initial), variant_type(tag)
            )
            await var.write_attribute(
                ua.AttributeIds.Description, ua.DataValue(ua.Variant(ua.LocalizedText(tag.description)))
            )
            if tag.writable:
                await var.set_writable()
            if tag.range is not None:
                await var.add_property(idx, "EURange", ua.Range(Low=tag.range[0], High=tag.range[1]))
                await var.add_property(
                    idx, "EngineeringUnits", ua.EUInformation(DisplayName=ua.LocalizedText(tag.unit))
                )
            self.tag_by_node[nodeid] = tag
            self.node_of[tag.name] = nodeid
        server.iserver.attribute_service = _ValidatingAttributeService(server.iserver.aspace, self)
        iserver = server.iserver

        def create_session(name, user=User(role=UserRole.Anonymous), external=False):  # noqa: B008 - asyncua's
            session = _PeerSession(iserver, iserver.aspace, iserver.subscription_service, name, user=user,
                                   external=external)
            session.owner = self
            return session

        iserver.create_session = create_session  # type: ignore[method-assign]
        await server.start()
        port = server.bserver.port if server.bserver is not None else None
        if port is not None and self.endpoint.rsplit(":", 1)[-1].split("/", 1)[0] == "0":
            head, tail = self.endpoint.split("://", 1)
            hostport, _, rest = tail.partition("/")
            self.endpoint = f"{head}://{hostport.rsplit(':', 1)[0]}:{port}/{rest}"
        self._server = server
        log.info("OPC UA server on %s (namespace %s, index %d)", self.endpoint, self.codec.table.opcua.namespace_uri, idx)
        return self.endpoint

    async def stop(self) -> None:
        if self._server is not None:
            await self._server.stop()
            self._server = None

    # ---------------------------------------------------------------- client writes
    def check_write(self, tag: Tag, wv: ua.WriteValue, peer: Peer | None) -> tuple[int | None, object]:
        """(None, the validated value) when a write to a plant node may proceed, else (its refusal code, None)."""
        if wv.AttributeId != ua.AttributeIds.Value or not tag.writable:
            self._refused(peer, "invalid_value", f"{tag.name} is read-only")
            return ua.StatusCodes.BadNotWritable, None
        variant = wv.Value.Value if wv.Value is not None else None
        value = None if variant is None else variant.Value
        if variant is not None and variant.VariantType != variant_type(tag):
            self._refused(peer, "invalid_value", f"{tag.name}: variant {variant.VariantType.name}, expected "
                          f"{variant_type(tag).name}")
            return ua.StatusCodes.BadTypeMismatch, None
        try:
            return None, validate_command(tag, value)
        except CodecError as exc:
            self._refused(peer, "invalid_value", str(exc))
            return ua.StatusCodes.BadOutOfRange, None

    def refuse_request(self, peer: Peer, reason, tags: list[str], message: str) -> None:
        """The guard refused a whole write request: count and log it once."""
        self._refused(peer, reason, f"{tags}: {message} (BadUserAccessDenied)")

    async def apply_write(self, tag: Tag, value: object, wv: ua.WriteValue, peer: Peer | None) -> int | None:
        """Hand a checked write to the plant; None when it went through, else the refusal code."""
        try:
            await self.on_commands({tag.name: value}, "opcua")
        except CommandRefused as exc:
            self._refused(peer, "command_refused", f"{tag.name} = {value!r}: {exc}")
            return ua.StatusCodes.BadOutOfRange
        return None

    def _refused(self, peer: Peer | None, reason, message: str) -> None:
        self.refused_writes += 1
        self.guard.refuse(peer, reason, f"OPC UA write {message}", protocol="opcua")

    # ---------------------------------------------------------------- publication
    async def _write(self, name: str, value: object, status: int = ua.StatusCodes.Good) -> None:
        assert self._server is not None
        tag = self.codec.tag(name)
        dv = ua.DataValue(ua.Variant(_python_value(tag, value), variant_type(tag)), StatusCode=ua.StatusCode(status))
        await self._server.write_attribute_value(self.node_of[name], dv)

    async def publish_commands(self, values: Mapping[str, object]) -> None:
        for name, v in values.items():
            await self._write(name, v)

    async def publish_readings(self, readings: Mapping[str, Reading], bits: Mapping[str, bool]) -> None:
        """Input-register tags (with measurement quality) and discrete inputs of one cycle."""
        for name, r in readings.items():
            value = r.value
            if isinstance(value, float) and not math.isfinite(value):
                value = 0.0  # a Bad status nulls the value anyway
            await self._write(name, value, _STATUS[r.status])
        for name, b in bits.items():
            await self._write(name, b)
