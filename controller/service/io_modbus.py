"""Modbus TCP driver of the tag interface: pymodbus' async client with short timeouts.

pymodbus' defaults (3 s timeout, 3 retries, its own reconnect loop) can
block a request for about 12 s, six cycles. Here each request has the
configured timeout (0.5 s) and few retries (1), pymodbus' own reconnection
is off (``reconnect_delay=0``), and every call is also bounded by
``asyncio.wait_for``; reconnection with a capped back-off is the
:class:`~controller.service.tagio.TagInterface`'s job.

One request reads the whole input-register block (measurements, quality
word, status words, lockstep counter and time); one request writes the
holding registers of a cycle (speed setpoints, heartbeat, mode requests and,
in lockstep, the step request, which the plant handles last).

Order of a cycle's writes: the holding registers that carry the heartbeat
first (a station PLC takes commands only from the connection whose
heartbeat it accepted), then the coils, then, in lockstep, the step
request, so that the step runs with every command of the cycle.

A link that failed is aborted, never closed gracefully: ``SO_LINGER`` 0
makes the kernel drop what it has not yet sent and answer with a reset, and
the transport is aborted (``transport.abort()``), so neither asyncio's buffer
nor, on TLS, a close_notify exchange keeps the socket open. A graceful close
would leave the last, unacknowledged write in the send queue, and after a
network partition heals the kernel would deliver that stale frame (an old
heartbeat, old setpoints) to the plant.

Modbus/TCP Security (``[plant] tls``): pymodbus' ``AsyncModbusTlsClient``
(the same MBAP frames inside TLS >= 1.2) with :func:`client_ssl_context`: the
plant's certificate is verified against the configured CA and its name
(``server_name``, default the host: a DNS name or an IP address SAN), and the
client certificate is presented. The connection is made here, not inside
pymodbus (which would swallow the reason), so a failed handshake is a
``LinkError("connection", "TLS handshake with ...: ... certificate verify
failed ...")``, logged once per reason. With TLS 1.3 a plant that refuses the
client's certificate does so after the client's side of the handshake is
done: the connection then closes before the first answer, which is reported
(and logged once) as such.
"""

from __future__ import annotations

import asyncio
import logging
import os
import re
import socket
import ssl
import struct
from collections.abc import Mapping
from typing import cast

from pymodbus.client import AsyncModbusTcpClient, AsyncModbusTlsClient
from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException

from controller.service.tagio import LinkError
from oilline.tagcodec import CodecError, Reading, TagCodec

__all__ = ["ModbusDriver", "TlsFileError", "client_ssl_context", "reset_on_close"]

log = logging.getLogger("controller.service.io_modbus")


class TlsFileError(ValueError):
    """A certificate, key or CA file that cannot be used; the message names the config key and the file."""


def _ssl_text(exc: BaseException) -> str:
    """An ssl error as one line, without OpenSSL's source location."""
    return re.sub(r"\s*\(_ssl\.c:\d+\)$", "", str(exc) or type(exc).__name__)


def _no_password() -> str:
    raise TlsFileError("the private key is encrypted; give an unencrypted key (a file only the service may read)")


def client_ssl_context(cert: str | os.PathLike, key: str | os.PathLike, ca: str | os.PathLike,
                       field: str = "plant.tls") -> ssl.SSLContext:
    """The controller's TLS context: TLS >= 1.2, the plant's certificate verified against ``ca`` and its name.

    Presents ``cert``/``key``. No renegotiation, no compression. Raises
    :class:`TlsFileError` naming ``{field}.cert``, ``.key`` or ``.ca``.
    """
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)  # CERT_REQUIRED and check_hostname
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    ctx.options |= ssl.OP_NO_COMPRESSION | ssl.OP_NO_RENEGOTIATION
    try:
        ctx.load_cert_chain(cert, key, password=_no_password)
    except TlsFileError as exc:
        raise TlsFileError(f"{field}.key = {str(key)!r}: {exc}") from None
    except OSError as exc:  # ssl.SSLError is an OSError
        raise TlsFileError(f"{field}.cert = {str(cert)!r}, {field}.key = {str(key)!r}: cannot load the "
                           f"certificate and its key: {_ssl_text(exc)}") from None
    try:
        ctx.load_verify_locations(cafile=ca)
    except (OSError, ValueError) as exc:
        raise TlsFileError(f"{field}.ca = {str(ca)!r}: cannot load the CA certificate: {_ssl_text(exc)}") from None
    return ctx


def _tls_failure(exc: BaseException) -> str:
    if isinstance(exc, ssl.SSLCertVerificationError):
        return (f"certificate verify failed: {exc.verify_message} (the plant's certificate must be signed by "
                f"plant.tls.ca and name the host or plant.tls.server_name)")
    return _ssl_text(exc)


class _LinkWatch(asyncio.Protocol):
    """Between asyncio and pymodbus' client protocol: did the plant ever answer, and how did the link end."""

    def __init__(self, inner: asyncio.Protocol):
        self.inner = inner
        self.answered = False
        self.ended: str | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.inner.connection_made(transport)

    def data_received(self, data: bytes) -> None:
        self.answered = True
        self.inner.data_received(data)

    def eof_received(self) -> bool | None:
        self.ended = self.ended or "closed by the plant"
        return self.inner.eof_received()

    def connection_lost(self, exc: Exception | None) -> None:
        self.ended = self.ended or (_ssl_text(exc) if exc is not None else "closed")
        self.inner.connection_lost(exc)

    def pause_writing(self) -> None:
        self.inner.pause_writing()

    def resume_writing(self) -> None:
        self.inner.resume_writing()


class ModbusDriver:
    """The station PLCs' tags over Modbus TCP, or Modbus/TCP Security (TLS) with ``ssl_context``."""

    name = "modbus"

    def __init__(self, codec: TagCodec, host: str, port: int, unit_id: int, timeout_s: float, retries: int,
                 ssl_context: ssl.SSLContext | None = None, server_name: str | None = None):
        self.codec = codec
        self.host = host
        self.port = port
        self.unit_id = unit_id
        self.timeout_s = timeout_s
        self.retries = retries
        self.ssl_context = ssl_context
        self.server_name = server_name or host
        """The name the plant's certificate must carry (TLS only)."""
        self._client: AsyncModbusTcpClient | None = None
        self._watch: _LinkWatch | None = None
        self._tls_logged: str | None = None

    @property
    def connected(self) -> bool:
        return self._client is not None and self._client.connected

    def _bound(self) -> float:
        """Longest a request may take, retries included. [s]"""
        return self.timeout_s * (self.retries + 1) * 1.1 + 0.01

    def _log_tls(self, message: str) -> None:
        """A TLS problem: one log line per distinct message (the tag interface retries with its back-off)."""
        if message != self._tls_logged:
            self._tls_logged = message
            log.error("%s", message)

    async def connect(self) -> None:
        await self.close()
        if self.ssl_context is None:
            client = AsyncModbusTcpClient(
                self.host,
                port=self.port,
                timeout=self.timeout_s,
                retries=self.retries,
                reconnect_delay=0,  # no automatic reconnection inside pymodbus: the tag interface decides
                reconnect_delay_max=0,
            )
            failure: list[BaseException] = []
            self._watch = None
        else:
            client, failure = self._tls_client()
        try:
            ok = await asyncio.wait_for(client.connect(), timeout=self.timeout_s * 2 + 0.05)
        except (TimeoutError, OSError, ModbusException) as exc:
            client.close()
            raise LinkError("connection", f"connect to {self.host}:{self.port}: {exc or type(exc).__name__}") from None
        if failure and isinstance(failure[0], ssl.SSLError | ssl.CertificateError):
            client.close()
            message = f"TLS handshake with {self.host}:{self.port} failed: {_tls_failure(failure[0])}"
            self._log_tls(message)
            raise LinkError("connection", message)
        if not ok and self.ssl_context is not None and not failure:  # pymodbus' own connect timeout
            client.close()
            message = (f"connect to {self.host}:{self.port}: no TCP connection and TLS handshake within "
                       f"{self.timeout_s:g} s (is the plant up, and does it speak Modbus/TCP Security, --tls-*?)")
            self._log_tls(message)
            raise LinkError("connection", message)
        if not ok or not client.connected:
            client.close()
            watch = self._watch
            if ok and watch is not None and watch.ended is not None and not watch.answered:
                message = self._closed_by_plant(f"connect to {self.host}:{self.port}", watch)
                self._log_tls(message)
                raise LinkError("connection", message)
            raise LinkError("connection", f"connect to {self.host}:{self.port} refused")
        self._client = client

    def _tls_client(self) -> tuple[AsyncModbusTlsClient, list[BaseException]]:
        """pymodbus' TLS client, whose connection is made here: the plant's name checked, the failure kept."""
        assert self.ssl_context is not None
        client = AsyncModbusTlsClient(
            self.host,
            port=self.port,
            sslctx=self.ssl_context,
            timeout=self.timeout_s,
            retries=self.retries,
            reconnect_delay=0,
            reconnect_delay_max=0,
        )
        loop = asyncio.get_running_loop()
        failure: list[BaseException] = []

        def watched() -> _LinkWatch:
            self._watch = _LinkWatch(cast(asyncio.Protocol, client.ctx.handle_new_connection()))
            return self._watch

        async def create():
            try:
                return await loop.create_connection(watched, self.host, self.port, ssl=self.ssl_context,
                                                    server_hostname=self.server_name)
            except (OSError, ssl.CertificateError) as exc:  # pymodbus logs and drops it: keep it
                failure[:] = [exc]
                raise

        client.ctx.call_create = create  # also used by pymodbus' own reconnect inside a request
        return client, failure

    async def close(self) -> None:
        if self._client is not None:
            client, self._client = self._client, None
            client.close()

    async def abort(self) -> None:
        """Drop the connection with a reset: nothing queued (kernel, asyncio, TLS) is ever delivered."""
        if self._client is not None:
            client, self._client = self._client, None
            reset_on_close(client)
            transport = getattr(client.ctx, "transport", None)
            if transport is not None:
                transport.abort()  # no flush, no TLS close_notify: the socket closes now, with the reset
            client.close()

    async def _call(self, request, what: str, bound: float | None = None):
        """Run one request within its bound; sort the failure; a Modbus exception answer is 'refused'."""
        if self._client is None:
            raise LinkError("connection", "not connected")
        try:
            rr = await asyncio.wait_for(request, timeout=bound or self._bound())
        except TimeoutError:
            self._tls_refused(what)
            raise LinkError("timeout", f"{what}: no answer within {bound or self._bound():.2f} s") from None
        except ModbusIOException as exc:
            self._tls_refused(what)
            raise LinkError("timeout", f"{what}: {exc}") from None
        except ConnectionException as exc:
            self._tls_refused(what)
            raise LinkError("connection", f"{what}: {exc}") from None
        except (ModbusException, OSError) as exc:
            raise LinkError("protocol", f"{what}: {exc}") from None
        if self._watch is not None:
            self._tls_logged = None  # answered over TLS: a later problem is logged again
        if rr is None:
            raise LinkError("protocol", f"{what}: empty answer")
        if rr.isError():
            code = getattr(rr, "exception_code", "?")
            raise LinkError("refused", f"{what}: exception {code}")
        return rr

    def _tls_refused(self, what: str) -> None:
        """A TLS link the plant closed before it ever answered: most likely it refused the client certificate."""
        watch = self._watch
        if watch is None or watch.answered or watch.ended is None:
            return
        message = self._closed_by_plant(what, watch)
        self._log_tls(message)
        raise LinkError("connection", message)

    def _closed_by_plant(self, what: str, watch: _LinkWatch) -> str:
        return (f"{what}: the plant closed the TLS connection to {self.host}:{self.port} before its first "
                f"answer ({watch.ended}); does it refuse this client certificate (plant.tls.cert; the plant's "
                f"--tls-ca, --tls-allowed-client, --tls-allowed-role)?")

    async def read_inputs(self) -> dict[str, Reading]:
        start, count = self.codec.block("input_register")
        if self._client is None:
            raise LinkError("connection", "not connected")
        rr = await self._call(
            self._client.read_input_registers(start, count=count, device_id=self.unit_id), "read input registers"
        )
        if len(rr.registers) < count:
            raise LinkError("protocol", f"read input registers: {len(rr.registers)} of {count} registers")
        return self.codec.decode_registers("input_register", start, rr.registers[:count])

    async def read_commands(self) -> dict[str, object]:
        if self._client is None:
            raise LinkError("connection", "not connected")
        hstart, hcount = self.codec.block("holding_register")
        rr = await self._call(
            self._client.read_holding_registers(hstart, count=hcount, device_id=self.unit_id),
            "read holding registers",
        )
        out: dict[str, object] = {
            n: r.value for n, r in self.codec.decode_registers("holding_register", hstart, rr.registers).items()
        }
        cstart, ccount = self.codec.block("coil")
        rc = await self._call(
            self._client.read_coils(cstart, count=ccount, device_id=self.unit_id), "read coils"
        )
        out.update(self.codec.decode_bits("coil", cstart, rc.bits[:ccount]))
        return out

    async def read_states(self) -> dict[str, bool]:
        if self._client is None:
            raise LinkError("connection", "not connected")
        start, count = self.codec.block("discrete_input")
        rr = await self._call(
            self._client.read_discrete_inputs(start, count=count, device_id=self.unit_id), "read discrete inputs"
        )
        return self.codec.decode_bits("discrete_input", start, rr.bits[:count])

    async def write(self, values: Mapping[str, object], timeout_s: float | None = None) -> None:
        if self._client is None:
            raise LinkError("connection", "not connected")
        coils = {n: v for n, v in values.items() if self.codec.tag(n).table == "coil"}
        regs = {n: v for n, v in values.items() if self.codec.tag(n).table == "holding_register"}
        try:
            coil_groups = self.codec.encode_coils(coils)
            reg_groups = self.codec.encode_holding(regs)
        except CodecError as exc:  # never send a value the tag table refuses
            raise LinkError("refused", f"not sent: {exc}") from None
        bound = None if timeout_s is None else max(timeout_s, self._bound())
        step = self.codec.tag("step_request") if "step_request" in regs and coil_groups else None
        for address, payload in reg_groups:
            if step is not None and address <= step.address < address + len(payload):
                # Hold the step request back until the coils are written: the step must see them.
                off = step.address - address
                head, tail = payload[:off], payload[off + step.width:]
                if head:
                    await self._call(self._client.write_registers(address, head, device_id=self.unit_id),
                                     f"write registers at {address}")
                if tail:
                    at = step.address + step.width
                    await self._call(self._client.write_registers(at, tail, device_id=self.unit_id),
                                     f"write registers at {at}")
                continue
            req = self._client.write_registers(address, payload, device_id=self.unit_id)
            await self._call(req, f"write registers at {address}", bound)
        for address, bits in coil_groups:
            if len(bits) == 1:
                req = self._client.write_coil(address, bits[0], device_id=self.unit_id)
            else:
                req = self._client.write_coils(address, bits, device_id=self.unit_id)
            await self._call(req, f"write coils at {address}")
        if step is not None:
            step_words = self.codec.encode_tags("holding_register", {"step_request": regs["step_request"]})
            for address, words in step_words:
                await self._call(self._client.write_registers(address, words, device_id=self.unit_id),
                                 "write the step request", bound)


def reset_on_close(client) -> None:
    """Make the client's next close a TCP reset (``SO_LINGER`` on, 0 s)."""
    transport = getattr(getattr(client, "ctx", None), "transport", None)
    sock = transport.get_extra_info("socket") if transport is not None else None
    if sock is None:
        return
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    except OSError:  # the socket is already gone: nothing left to deliver either
        log.debug("SO_LINGER on a closed socket", exc_info=True)
