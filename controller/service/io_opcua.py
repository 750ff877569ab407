"""OPC UA driver of the tag interface: an asyncua client to the plant's OPC UA server.

The plant serves every tag of the tag table as a variable with the string
node id of its ``opcua`` entry, in the table's namespace; values are
engineering values and a measurement's quality is its status code (Good,
BadSensorFailure for NaN, BadOutOfRange, UncertainLastUsableValue for no
reading). One Read service call reads every input tag; one Write service
call writes a cycle's commands in order (coils, then holding registers by
address), so in lockstep the step request is applied last and the plant
answers the Write once the step is done.

asyncua's own reconnection is off; the request timeout is the configured
one (asyncua's default is 4 s); the tag interface reconnects with back-off.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Mapping

from asyncua import Client, ua

from controller.service.tagio import LinkError
from oilline.tagcodec import CodecError, Reading, TagCodec, validate_command
from oilline.tags import Tag

__all__ = ["OpcuaDriver", "variant_type"]

log = logging.getLogger("controller.service.io_opcua")

_STATUS = {
    ua.StatusCodes.Good: "good",
    ua.StatusCodes.BadSensorFailure: "nan",
    ua.StatusCodes.BadOutOfRange: "out_of_range",
    ua.StatusCodes.UncertainLastUsableValue: "no_reading",
}


def variant_type(tag: Tag) -> ua.VariantType:
    """The OPC UA type of a tag, as the tag table defines it (the plant's server uses the same rule)."""
    if tag.type == "bool":
        return ua.VariantType.Boolean
    if tag.type == "float32":
        return ua.VariantType.Float
    if tag.scale != 1.0:
        return ua.VariantType.Double
    return ua.VariantType.UInt16 if tag.type == "uint16" else ua.VariantType.UInt32


def _sort_key(tag: Tag) -> tuple[int, int]:
    return (0 if tag.table == "coil" else 1, tag.address)


class OpcuaDriver:
    """The station PLCs' tags over OPC UA."""

    name = "opcua"

    def __init__(self, codec: TagCodec, endpoint: str, timeout_s: float):
        self.codec = codec
        self.endpoint = endpoint
        self.timeout_s = timeout_s
        self._client: Client | None = None
        self._nodes: dict[str, ua.NodeId] = {}
        table = codec.table
        self._inputs = [t for t in table.in_table("input_register")]
        self._states = [t for t in table.in_table("discrete_input")]
        self._commands = sorted(table.commands, key=_sort_key)

    @property
    def connected(self) -> bool:
        return self._client is not None

    async def connect(self) -> None:
        await self.close()
        client = Client(self.endpoint, timeout=self.timeout_s, auto_reconnect=False)
        try:
            await asyncio.wait_for(client.connect(), timeout=self.timeout_s * 4 + 1.0)
            ns = await asyncio.wait_for(
                client.get_namespace_index(self.codec.table.opcua.namespace_uri), timeout=self.timeout_s * 2
            )
        except Exception as exc:  # refused, timed out, wrong server, no such namespace: not connected
            await self._disconnect(client)
            raise LinkError("connection", f"connect to {self.endpoint}: {exc or type(exc).__name__}") from None
        self._nodes = {t.name: ua.NodeId(t.opcua, ns) for t in self.codec.table.tags}
        self._client = client

    @staticmethod
    async def _disconnect(client: Client) -> None:
        try:
            await asyncio.wait_for(client.disconnect(), timeout=1.0)
        except Exception:  # a broken session may fail to close in many ways; the socket goes either way
            try:
                client.disconnect_socket()
            except Exception:
                log.debug("OPC UA socket close failed", exc_info=True)

    async def close(self) -> None:
        if self._client is not None:
            client, self._client = self._client, None
            await self._disconnect(client)

    async def _read(self, tags: list[Tag], what: str) -> list[ua.DataValue]:
        if self._client is None:
            raise LinkError("connection", "not connected")
        try:
            return await asyncio.wait_for(
                self._client.uaclient.read_attributes([self._nodes[t.name] for t in tags], ua.AttributeIds.Value),
                timeout=self.timeout_s * 2,
            )
        except TimeoutError:
            raise LinkError("timeout", f"{what}: no answer within {self.timeout_s * 2:.2f} s") from None
        except (OSError, ConnectionError) as exc:
            raise LinkError("connection", f"{what}: {exc}") from None
        except Exception as exc:  # asyncua raises many kinds (status codes, closed session): all a failed read
            raise LinkError("protocol", f"{what}: {type(exc).__name__}: {exc}") from None

    async def read_inputs(self) -> dict[str, Reading]:
        dvs = await self._read(self._inputs, "read inputs")
        out: dict[str, Reading] = {}
        for tag, dv in zip(self._inputs, dvs, strict=True):
            code = dv.StatusCode.value if dv.StatusCode is not None else ua.StatusCodes.Good
            value = dv.Value.Value if dv.Value is not None else None
            if tag.kind == "measurement":
                status = _STATUS.get(code, "no_reading")
                good = status == "good" and value is not None and math.isfinite(float(value))
                out[tag.name] = Reading(float(value) if value is not None else math.nan, good,
                                        "good" if good else status)
            else:
                if value is None or not ua.StatusCode(code).is_good():
                    raise LinkError("protocol", f"read inputs: {tag.name} has status {ua.StatusCode(code).name}")
                out[tag.name] = Reading(value)
        return out

    async def read_commands(self) -> dict[str, object]:
        dvs = await self._read(self._commands, "read commands")
        return {t.name: (dv.Value.Value if dv.Value is not None else None) for t, dv in zip(self._commands, dvs, strict=True)}

    async def read_states(self) -> dict[str, bool]:
        dvs = await self._read(self._states, "read states")
        return {t.name: bool(dv.Value.Value) if dv.Value is not None else False for t, dv in zip(self._states, dvs, strict=True)}

    async def write(self, values: Mapping[str, object], timeout_s: float | None = None) -> None:
        if self._client is None:
            raise LinkError("connection", "not connected")
        tags = sorted((self.codec.tag(n) for n in values), key=_sort_key)
        nodeids, dvs = [], []
        for t in tags:
            try:
                v = validate_command(t, values[t.name])
            except CodecError as exc:  # never send a value the tag table refuses
                raise LinkError("refused", f"not sent: {exc}") from None
            vt = variant_type(t)
            py = bool(v) if vt == ua.VariantType.Boolean else float(v) if vt in (
                ua.VariantType.Float, ua.VariantType.Double) else int(v)
            nodeids.append(self._nodes[t.name])
            dvs.append(ua.DataValue(ua.Variant(py, vt)))
        bound = max(timeout_s or 0.0, self.timeout_s * 2)
        try:
            codes = await asyncio.wait_for(self._client.uaclient.write_attributes(nodeids, dvs), timeout=bound)
        except TimeoutError:
            raise LinkError("timeout", f"write: no answer within {bound:.2f} s") from None
        except (OSError, ConnectionError) as exc:
            raise LinkError("connection", f"write: {exc}") from None
        except Exception as exc:  # as in _read: any asyncua failure is a failed write
            raise LinkError("protocol", f"write: {type(exc).__name__}: {exc}") from None
        bad = [(t.name, c.name) for t, c in zip(tags, codes, strict=True) if not c.is_good()]
        if bad:
            raise LinkError("refused", f"write refused: {bad}")
