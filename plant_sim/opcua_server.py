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
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping

from asyncua import Server, ua
from asyncua.server.address_space import AttributeService
from asyncua.server.user_managers import User, UserRole

from oilpipe.tagcodec import CodecError, Reading, TagCodec, validate_command
from oilpipe.tags import Tag
from plant_sim.modbus_server import CommandHandler, CommandRefused

__all__ = ["OpcuaPlcServer", "variant_type"]

log = logging.getLogger("plant_sim.opcua")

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
        return float(value)  # type: ignore[arg-type]
    return int(value)  # type: ignore[call-overload]


class _ValidatingAttributeService(AttributeService):
    """Client writes to the plant's nodes are checked against the tag table first."""

    def __init__(self, aspace, owner: OpcuaPlcServer):
        super().__init__(aspace)
        self._owner = owner

    async def write(self, params: ua.WriteParameters, user: User | None = None) -> list[ua.StatusCode]:
        user = user if user is not None else User(role=UserRole.Admin)  # the base class's default
        results: list[ua.StatusCode] = []
        for wv in params.NodesToWrite:
            tag = self._owner.tag_by_node.get(wv.NodeId)
            if tag is None:
                results.extend(await super().write(ua.WriteParameters(NodesToWrite=[wv]), user))
                continue
            code = await self._owner.client_write(tag, wv)
            if code is not None:
                results.append(ua.StatusCode(code))
                continue
            results.extend(await super().write(ua.WriteParameters(NodesToWrite=[wv]), user))
        return results


class OpcuaPlcServer:
    """OPC UA server of the station PLCs (``--opcua``)."""

    def __init__(
        self,
        codec: TagCodec,
        on_commands: CommandHandler,
        command_image: Mapping[str, object],
        endpoint: str | None = None,
    ):
        self.codec = codec
        self.on_commands = on_commands
        self.command_image = command_image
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
        folders: dict[str, object] = {}
        objects = server.nodes.objects
        for tag in self.codec.table.tags:
            *path, leaf = tag.opcua.split(".")
            parent = objects
            for depth in range(len(path)):
                key = ".".join(path[: depth + 1])
                if key not in folders:
                    folders[key] = await parent.add_folder(ua.NodeId(key, idx), ua.QualifiedName(path[depth], idx))
                parent = folders[key]  # type: ignore[assignment]
            nodeid = ua.NodeId(tag.opcua, idx)
            initial = self.command_image.get(tag.name, False if tag.type == "bool" else 0)
            var = await parent.add_variable(  # type: ignore[attr-defined]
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
        await server.start()
        port = server.bserver.port if server.bserver is not None else None
        if port is not None and self.endpoint.rsplit(":", 1)[-1].split("/", 1)[0] == "0":
            head, tail = self.endpoint.split("://", 1)
            hostport, _, path = tail.partition("/")
            self.endpoint = f"{head}://{hostport.rsplit(':', 1)[0]}:{port}/{path}"
        self._server = server
        log.info("OPC UA server on %s (namespace %s, index %d)", self.endpoint, self.codec.table.opcua.namespace_uri, idx)
        return self.endpoint

    async def stop(self) -> None:
        if self._server is not None:
            await self._server.stop()
            self._server = None

    # ---------------------------------------------------------------- client writes
    async def client_write(self, tag: Tag, wv: ua.WriteValue) -> int | None:
        """None when the write may proceed, else the status code that refuses it."""
        if wv.AttributeId != ua.AttributeIds.Value or not tag.writable:
            self.refused_writes += 1
            log.warning("refused OPC UA write to read-only %s", tag.name)
            return ua.StatusCodes.BadNotWritable
        variant = wv.Value.Value if wv.Value is not None else None
        value = None if variant is None else variant.Value
        if variant is not None and variant.VariantType != variant_type(tag):
            self.refused_writes += 1
            log.warning("refused OPC UA write %s: variant %s, expected %s", tag.name, variant.VariantType.name,
                        variant_type(tag).name)
            return ua.StatusCodes.BadTypeMismatch
        try:
            checked = validate_command(tag, value)
        except CodecError as exc:
            self.refused_writes += 1
            log.warning("refused OPC UA write: %s", exc)
            return ua.StatusCodes.BadOutOfRange
        try:
            await self.on_commands({tag.name: checked}, "opcua")
        except CommandRefused as exc:
            self.refused_writes += 1
            log.warning("refused OPC UA write %s = %r: %s", tag.name, value, exc)
            return ua.StatusCodes.BadOutOfRange
        return None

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
