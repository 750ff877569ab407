"""The station PLCs' Modbus TCP face: a pymodbus 3.16 server built from the tag table.

The datastore is one pymodbus ``SimDevice`` with four separate tables
(coils, discrete inputs, holding registers, input registers), each sized to
the tags of its table: an address outside the map answers exception 2.
Every client request passes through the device's ``action`` hook, which

- delays the answer while a latency fault is active;
- lets reads through (anyone may read, an HMI for instance);
- refuses a write (FC 5, 6, 15, 16, 22, 23) from an address outside the
  allowed writers with exception 1 (ILLEGAL_FUNCTION: this client may not
  use write functions), before anything is decoded;
- decodes and validates a write with :class:`oilline.tagcodec.TagCodec`
  and refuses a bad one with exception 3 (illegal data value), logged,
  before it reaches the datastore or the model;
- refuses, again with exception 1, a write that breaks the
  :class:`plant_sim.guard.WriteGuard` rules: a heartbeat not newer than the
  last accepted one (a stale frame), or a write from a connection other
  than the active controller that does not take over with a newer heartbeat;
- hands a good one to the plant process (``on_commands``), which may in
  turn refuse it (a step request out of sequence) or run a lockstep step
  before the answer goes out.

The action hook does not learn which connection a request came from, so the
server's per-connection request handler (:class:`_PeerRequestHandler`, made
by ``callback_new_connection``) records the peer from its transport when the
connection is made, sets it in a context variable around ``handle_request``
(the request's own task, which awaits the datastore and so the hook), and
tells the guard when the connection closes.

With :class:`TlsServerConfig` the face speaks Modbus/TCP Security (the
Modbus organisation's "mbaps": the same MBAP frames inside TLS >= 1.2, with
mutual authentication by X.509 certificates): :class:`_PlcTlsServer` listens
on plain TCP and runs each connection's handshake itself
(``loop.start_tls``), so a refused client (no certificate, one the CA did not
sign, plain Modbus TCP, a subject or role outside the allowed lists) is
logged with its address and reason, counted and written to the event log
(``tls_refused``), and a Modbus request handler exists only for a verified
connection. The guard's rules then apply to that connection's peer address
as on plain TCP.

The plant publishes through the server's async set-values call
(``server.async_setValues``), never by touching the blocks: pymodbus copies
the context at construction. While a "no answer" fault is active, the
``trace_pdu`` hook drops each incoming request before it is executed, so the
client times out and nothing is written. Requests for another unit id than
the table's are dropped the same way (no answer, logged once per unit id).
"""

from __future__ import annotations

import asyncio
import contextvars
import logging
import math
import os
import re
import ssl
import time
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any, cast

from pymodbus.constants import ExcCodes
from pymodbus.pdu import ModbusPDU
from pymodbus.server import ModbusTcpServer, ModbusTlsServer
from pymodbus.server.requesthandler import ServerRequestHandler
from pymodbus.simulator import DataType, SimData, SimDevice

from oilline.tagcodec import CodecError, TagCodec, encode_value
from oilline.tags import TableName
from plant_sim.guard import Peer, WriteGuard

__all__ = [
    "CommandRefused",
    "CommFaults",
    "ModbusPlcServer",
    "REQUEST_PEER",
    "ROLE_OID",
    "TlsConfigError",
    "TlsServerConfig",
    "certificate_role",
    "server_ssl_context",
]

log = logging.getLogger("plant_sim.modbus")

_FC_TABLE = {1: "c", 2: "d", 3: "h", 4: "i", 5: "c", 6: "h", 15: "c", 16: "h", 22: "h", 23: "h"}

REQUEST_PEER: contextvars.ContextVar[Peer | None] = contextvars.ContextVar("modbus_request_peer", default=None)
"""The connection whose request is being handled (set by :class:`_PeerRequestHandler`)."""
_TABLE_FC_WRITE = {"coil": 15, "holding_register": 16, "input_register": 4, "discrete_input": 2}


class CommandRefused(Exception):
    """The plant refuses a well-formed command (e.g. a step request out of sequence)."""


CommandHandler = Callable[[dict[str, object], str], Awaitable[None]]


@dataclass
class CommFaults:
    """Faults of the PLC's communication link, in wall-clock (monotonic) time."""

    no_answer_until: float = 0.0
    latency_s: float = 0.0
    latency_until: float = 0.0
    dropped: int = 0
    delayed: int = 0
    """Requests answered late by the latency fault (for a test to tell delayed from slow answers)."""

    def no_answer(self, now: float | None = None) -> bool:
        return (time.monotonic() if now is None else now) < self.no_answer_until

    def latency(self, now: float | None = None) -> float:
        return self.latency_s if (time.monotonic() if now is None else now) < self.latency_until else 0.0

    def start_no_answer(self, duration_s: float | None) -> None:
        self.no_answer_until = math.inf if duration_s is None else time.monotonic() + duration_s

    def start_latency(self, latency_s: float, duration_s: float | None) -> None:
        self.latency_s = latency_s
        self.latency_until = math.inf if duration_s is None else time.monotonic() + duration_s

    def clear(self) -> None:
        self.no_answer_until = 0.0
        self.latency_until = 0.0
        self.latency_s = 0.0

    def describe(self) -> dict[str, float | None]:
        now = time.monotonic()
        left = lambda until: None if until == math.inf else max(until - now, 0.0)  # noqa: E731
        return {
            "no_answer_left_s": left(self.no_answer_until) if self.no_answer(now) else 0.0,
            "latency_s": self.latency(now),
            "latency_left_s": left(self.latency_until) if self.latency(now) else 0.0,
            "dropped_requests": self.dropped,
            "delayed_requests": self.delayed,
        }


# ---------------------------------------------------------------- Modbus/TCP Security (TLS)

ROLE_OID = "1.3.6.1.4.1.50316.802.1"
"""The Modbus/TCP Security role extension of a client certificate (an ASN.1 UTF8String)."""

_REFUSAL_LOG_INTERVAL_S = 60.0
_SSL_HINTS = {
    "PEER_DID_NOT_RETURN_A_CERTIFICATE": "the client sent no certificate",
    "CERTIFICATE_VERIFY_FAILED": "the client certificate is not signed by the CA (--tls-ca), expired or not valid yet",
    "WRONG_VERSION_NUMBER": "not a TLS client (plain Modbus TCP?)",
    "HTTP_REQUEST": "not a TLS client (HTTP)",
    "UNSUPPORTED_PROTOCOL": "the client offers no TLS version >= 1.2",
    "TLSV1_ALERT_UNKNOWN_CA": "the client does not trust this plant's certificate",
    "SSLV3_ALERT_BAD_CERTIFICATE": "the client refused this plant's certificate",
}


class TlsConfigError(ValueError):
    """A certificate, key or CA file that cannot be used; the message names the option and the file."""


def _ssl_text(exc: BaseException) -> str:
    """An ssl error as one line, without OpenSSL's source location."""
    return re.sub(r"\s*\(_ssl\.c:\d+\)$", "", str(exc) or type(exc).__name__)


def _no_password() -> str:
    raise TlsConfigError("the private key is encrypted; give an unencrypted key (a file only the service may read)")


def _load_identity(ctx: ssl.SSLContext, cert: str, key: str, ca: str, names: tuple[str, str, str]) -> None:
    """Own certificate and key, and the CA that signs the peer's; TlsConfigError naming the option."""
    for name, path in zip(names, (cert, key, ca), strict=True):
        if not os.path.isfile(path):
            raise TlsConfigError(f"{name} {path}: no such file")
    try:
        ctx.load_cert_chain(cert, key, password=_no_password)
    except TlsConfigError as exc:
        raise TlsConfigError(f"{names[1]} {key}: {exc}") from None
    except OSError as exc:  # ssl.SSLError is an OSError
        raise TlsConfigError(f"{names[0]} {cert}, {names[1]} {key}: cannot load the certificate and its key: "
                             f"{_ssl_text(exc)}") from None
    try:
        ctx.load_verify_locations(cafile=ca)
    except (OSError, ValueError) as exc:
        raise TlsConfigError(f"{names[2]} {ca}: cannot load the CA certificate: {_ssl_text(exc)}") from None


def server_ssl_context(cert: str, key: str, ca: str) -> ssl.SSLContext:
    """The plant's TLS context: TLS >= 1.2, its own certificate, client certificates required, verified against ``ca``.

    No renegotiation and no compression (Modbus/TCP Security forbids both).
    Raises :class:`TlsConfigError`.
    """
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    ctx.verify_mode = ssl.CERT_REQUIRED
    ctx.options |= ssl.OP_NO_COMPRESSION | ssl.OP_NO_RENEGOTIATION
    _load_identity(ctx, cert, key, ca, ("--tls-cert", "--tls-key", "--tls-ca"))
    return ctx


def _der_utf8(raw: bytes) -> str:
    """The text of a DER UTF8String (tag 12); ValueError when it is not one."""
    if len(raw) < 2 or raw[0] != 0x0C:
        raise ValueError("the role extension is not a UTF8String")
    n, head = raw[1], 2
    if n & 0x80:
        k = n & 0x7F
        n, head = int.from_bytes(raw[2 : 2 + k], "big"), 2 + k
    body = raw[head : head + n]
    if len(body) != n or head + n != len(raw):
        raise ValueError("the role extension has a bad length")
    return body.decode("utf-8")


def certificate_role(der: bytes) -> str | None:
    """The Modbus/TCP Security role of a DER certificate (extension :data:`ROLE_OID`); None without one.

    ValueError when the extension is there but malformed.
    """
    from cryptography import x509  # only when a role is asked for (asyncua brings cryptography)

    cert = x509.load_der_x509_certificate(der)
    try:
        ext = cert.extensions.get_extension_for_oid(x509.ObjectIdentifier(ROLE_OID))
    except x509.ExtensionNotFound:
        return None
    return _der_utf8(ext.value.value)  # type: ignore[attr-defined]  # an UnrecognizedExtension's DER


@dataclass(frozen=True)
class TlsIdentity:
    """Who a verified TLS client is: its certificate's subject common name and Modbus role."""

    subject_cn: str | None
    role: str | None

    def __str__(self) -> str:
        return f"CN={self.subject_cn or '-'}, role={self.role or '-'}"


def _identity(transport: asyncio.BaseTransport) -> tuple[TlsIdentity, str | None]:
    """The verified client's identity, and what is wrong with its role extension (None: nothing)."""
    peercert = transport.get_extra_info("peercert") or {}
    cn = next((v for rdn in peercert.get("subject", ()) for k, v in rdn if k == "commonName"), None)
    sslobj = transport.get_extra_info("ssl_object")
    der = sslobj.getpeercert(binary_form=True) if sslobj is not None else None
    try:
        role = certificate_role(der) if der else None
    except ValueError as exc:
        return TlsIdentity(cn, None), str(exc)
    except ImportError:
        return TlsIdentity(cn, None), "the role cannot be read: the cryptography package is not installed"
    return TlsIdentity(cn, role), None


@dataclass(frozen=True)
class TlsServerConfig:
    """Modbus/TCP Security on the PLC face (``--tls-cert``, ``--tls-key``, ``--tls-ca``, ...)."""

    cert: str
    """The plant's certificate (PEM; the chain up to the CA may follow it)."""
    key: str
    """Its private key (PEM, unencrypted)."""
    ca: str
    """The CA certificate(s) (PEM) that must have signed every client's certificate."""
    allowed_clients: tuple[str, ...] = ()
    """Subject common names that may connect; empty: any client certificate the CA signed."""
    allowed_roles: tuple[str, ...] = ()
    """Modbus roles (certificate extension :data:`ROLE_OID`) that may connect; empty: not checked."""
    handshake_timeout_s: float = 10.0
    """A client that has not finished its handshake by then is dropped. [s]"""

    def context(self) -> ssl.SSLContext:
        return server_ssl_context(self.cert, self.key, self.ca)

    def refusal(self, identity: TlsIdentity) -> str | None:
        """Why a verified client may not connect (subject or role not allowed), or None."""
        if self.allowed_clients and identity.subject_cn not in self.allowed_clients:
            return f"subject CN {identity.subject_cn!r} is not among the allowed clients {list(self.allowed_clients)}"
        if self.allowed_roles and identity.role not in self.allowed_roles:
            return f"role {identity.role!r} is not among the allowed roles {list(self.allowed_roles)}"
        return None


def _handshake_failure(exc: BaseException) -> str:
    if isinstance(exc, ssl.SSLCertVerificationError):
        return f"client certificate verify failed: {exc.verify_message} ({_SSL_HINTS['CERTIFICATE_VERIFY_FAILED']})"
    if isinstance(exc, ssl.SSLError):
        hint = _SSL_HINTS.get(str(exc.reason or ""))
        return f"TLS handshake failed: {_ssl_text(exc)}" + (f" ({hint})" if hint else "")
    if isinstance(exc, ConnectionResetError | BrokenPipeError):
        return "TLS handshake failed: the client reset the connection (does it trust this plant's certificate?)"
    return f"TLS handshake failed: {_ssl_text(exc)}"


class _PeerRequestHandler(ServerRequestHandler):
    """pymodbus' per-connection handler, which also knows its peer and reports the connection's end."""

    def __init__(self, owner: ModbusTcpServer, plc: ModbusPlcServer):
        super().__init__(owner, owner.trace_packet, owner.trace_pdu, owner.trace_connect)
        self.plc = plc
        self.peer: Peer | None = None
        self.tls_identity: TlsIdentity | None = None
        """The verified client certificate's identity (TLS face only; set before the connection is made)."""
        self._closed_reported = False

    def callback_connected(self) -> None:
        super().callback_connected()
        # On the TLS face the transport is the TLS one, which passes the socket's peer name through.
        info = self.transport.get_extra_info("peername") if self.transport is not None else None
        host, port = (str(info[0]), int(info[1])) if info else ("?", 0)
        self.peer = Peer("modbus", host, port)
        self.plc.connection_made(self.peer, self.tls_identity)

    def callback_disconnected(self, exc: Exception | None) -> None:
        super().callback_disconnected(exc)
        if self.peer is not None and not self._closed_reported:  # the listener may report it twice
            self._closed_reported = True
            self.plc.connection_lost(self.peer)

    async def handle_request(self, *args, **kwargs):
        # pymodbus 3.16.3 passes (pdu, addr), earlier 3.16 releases nothing: whatever it passes goes on.
        token = REQUEST_PEER.set(self.peer)
        try:
            await super().handle_request(*args, **kwargs)
        finally:
            REQUEST_PEER.reset(token)


class _PlcTcpServer(ModbusTcpServer):
    """A ModbusTcpServer whose connections are peer-aware request handlers."""

    def __init__(self, *args, plc: ModbusPlcServer, **kwargs):
        self._plc = plc
        super().__init__(*args, **kwargs)

    def callback_new_connection(self):
        return _PeerRequestHandler(self, self._plc)


class _TlsConnection(asyncio.Protocol):
    """An accepted TCP connection of the TLS face until its handshake is done and a handler takes it over."""

    def __init__(self, server: _PlcTlsServer):
        self.server = server
        self.raw: asyncio.Transport | None = None
        self.peer: tuple[str, int] = ("?", 0)
        self.early: list[bytes] = []
        self.closed = False
        self.task: asyncio.Task | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.raw = transport
        transport.pause_reading()  # not a byte may be read before start_tls owns the socket
        info = transport.get_extra_info("peername")
        if info:
            self.peer = (str(info[0]), int(info[1]))
        self.server.pending.add(self)
        self.task = asyncio.get_running_loop().create_task(self.server.handshake(self))

    def data_received(self, data: bytes) -> None:
        """Decrypted data between the end of the handshake and the handler taking over: kept in order."""
        self.early.append(data)

    def eof_received(self) -> bool:
        self.closed = True
        return False

    def connection_lost(self, exc: Exception | None) -> None:
        self.closed = True


class _PlcTlsServer(ModbusTlsServer):
    """Modbus/TCP Security: each connection's TLS handshake runs here, then a peer-aware request handler.

    pymodbus' own TLS listener hands the SSL context to ``loop.create_server``,
    where a failed handshake is silent (and leaves the handler it made for the
    connection behind). This one listens on plain TCP, runs ``loop.start_tls``
    per connection, reports a refusal with the peer's address and reason, checks
    the certificate's subject and role, and only then makes a request handler.
    """

    def __init__(self, *args, plc: ModbusPlcServer, tls: TlsServerConfig, **kwargs):
        self._plc = plc
        self._tls = tls
        self.pending: set[_TlsConnection] = set()
        super().__init__(*args, **kwargs)

    def init_setup_connect_listen(self, host: str, port: int) -> None:
        self.call_create = partial(self.loop.create_server, lambda: _TlsConnection(self), host, port,
                                   reuse_address=True, start_serving=True)

    def callback_new_connection(self):
        return _PeerRequestHandler(self, self._plc)

    async def handshake(self, conn: _TlsConnection) -> None:
        assert conn.raw is not None
        try:
            try:
                tls = await self.loop.start_tls(conn.raw, conn, self.comm_params.sslctx, server_side=True,  # type: ignore[arg-type]
                                                ssl_handshake_timeout=self._tls.handshake_timeout_s)
            except asyncio.CancelledError:
                conn.raw.abort()
                raise
            except Exception as exc:  # ssl.SSLError, a reset, the handshake timeout: the client is refused
                conn.raw.abort()
                self._plc.tls_refused(conn.peer, _handshake_failure(exc))
                return
            if tls is None or conn.closed:
                if tls is not None:
                    tls.abort()
                return
            try:
                self._take_over(conn, tls)
            except Exception:  # never leave a verified but unhandled connection open
                log.exception("TLS connection from %s:%d could not be set up", *conn.peer)
                tls.abort()
        finally:
            self.pending.discard(conn)

    def _take_over(self, conn: _TlsConnection, tls: asyncio.Transport) -> None:
        """A verified TLS connection: check subject and role, then hand it to a peer-aware request handler."""
        identity, role_problem = _identity(tls)
        refusal = self._tls.refusal(identity)
        if role_problem is not None and self._tls.allowed_roles:
            refusal = f"{role_problem} ({ROLE_OID})"
        if refusal is not None:
            tls.abort()
            self._plc.tls_refused(conn.peer, refusal, identity)
            return
        handler = self.handle_new_connection()  # registered with the listener, closed with it
        assert isinstance(handler, _PeerRequestHandler)  # what this server's handle_new_connection makes
        handler.tls_identity = identity
        tls.set_protocol(handler)
        handler.connection_made(tls)
        for chunk in conn.early:  # what arrived before the handler existed, in order
            handler.data_received(chunk)
        conn.early.clear()

    def close(self, reconnect: bool = False) -> None:
        for conn in list(self.pending):
            if conn.task is not None:
                conn.task.cancel()
            if conn.raw is not None:
                conn.raw.abort()
        self.pending.clear()
        super().close(reconnect)


def _bits_block(count: int) -> list[SimData]:
    return [SimData(0, values=[False] * max(count, 1), datatype=DataType.BITS)]


def _register_block(start: int, count: int) -> list[SimData]:
    return [SimData(start, values=[0] * max(count, 1), datatype=DataType.REGISTERS)]


class ModbusPlcServer:
    """Modbus TCP server of the station PLCs.

    Parameters
    ----------
    codec : TagCodec
        The tag table's codec; the datastore layout follows it.
    on_commands : async callable
        ``await on_commands(values, "modbus")`` with a validated write's
        engineering values; raises :class:`CommandRefused` to refuse it.
    command_image : Mapping
        The plant's current command values (read only here): after a write
        is handled, the registers take these values, so a PLC write-back
        made during a lockstep step is not overwritten by the client's write.
    faults : CommFaults
        Link faults: dropped requests and added latency.
    guard : WriteGuard
        Allowed writers, active controller, heartbeat freshness (shared with the OPC UA face).
    tls : TlsServerConfig or None
        Modbus/TCP Security: TLS with client certificates; None: plain Modbus TCP.
    """

    def __init__(
        self,
        codec: TagCodec,
        on_commands: CommandHandler,
        command_image: Mapping[str, object],
        faults: CommFaults,
        guard: WriteGuard,
        host: str = "127.0.0.1",
        port: int = 5020,
        tls: TlsServerConfig | None = None,
    ):
        self.codec = codec
        self.on_commands = on_commands
        self.command_image = command_image
        self.faults = faults
        self.guard = guard
        self.host = host
        self.port = port
        self.unit_id = codec.table.modbus.unit_id
        self.refused_writes = 0
        self.illegal_address = 0
        self.connections: dict[int, Peer] = {}
        self._internal = False
        self._foreign_units: set[int] = set()
        self._server: ModbusTcpServer | None = None
        self.tls = tls
        self._sslctx = tls.context() if tls is not None else None  # TlsConfigError for a bad file, now
        self.tls_refusals = 0
        """TLS clients refused (handshake failed, subject or role not allowed)."""
        self._tls_logged: dict[tuple[str, str], float] = {}
        self._tls_suppressed: dict[tuple[str, str], int] = {}

    # ---------------------------------------------------------------- life cycle
    def _device(self) -> SimDevice:
        t = self.codec.table
        _, n_coils = t.block("coil")
        _, n_di = t.block("discrete_input")
        hr_start, hr_count = t.block("holding_register")
        ir_start, ir_count = t.block("input_register")
        return SimDevice(
            id=self.unit_id,
            simdata=(
                _bits_block(t.block("coil")[0] + n_coils),
                _bits_block(t.block("discrete_input")[0] + n_di),
                _register_block(hr_start, hr_count),
                _register_block(ir_start, ir_count),
            ),
            action=self._action,
        )

    async def start(self) -> tuple[str, int]:
        """Listen; returns the bound address (``port=0`` picks a free port)."""
        if self.tls is not None:
            self._server = _PlcTlsServer(self._device(), address=(self.host, self.port), trace_pdu=self._trace_pdu,
                                         sslctx=self._sslctx, plc=self, tls=self.tls)
        else:
            self._server = _PlcTcpServer(self._device(), address=(self.host, self.port),
                                         trace_pdu=self._trace_pdu, plc=self)
        await self._server.serve_forever(background=True)
        sock = self._server.transport.sockets[0]  # type: ignore[attr-defined]  # an asyncio.Server's
        self.host, self.port = sock.getsockname()[:2]
        await self.publish_commands(dict(self.command_image))
        if self.tls is not None:
            log.info("Modbus/TCP Security (TLS, client certificates required) on %s:%d, unit id %d",
                     self.host, self.port, self.unit_id)
        else:
            log.info("Modbus TCP server on %s:%d, unit id %d", self.host, self.port, self.unit_id)
        return self.host, self.port

    async def stop(self) -> None:
        if self._server is not None:
            await self._server.shutdown()
            self._server = None

    # ---------------------------------------------------------------- publication
    async def _set(self, table: str, address: int, values: Sequence[int] | Sequence[bool]) -> None:
        assert self._server is not None
        self._internal = True
        try:
            await self._server.async_setValues(self.unit_id, _TABLE_FC_WRITE[table], address, list(values))
        finally:
            self._internal = False

    async def publish_inputs(self, image: Sequence[int]) -> None:
        """The whole input-register block in one set: a reader sees all of a cycle or none of it."""
        start, _ = self.codec.block("input_register")
        await self._set("input_register", start, image)

    async def publish_discrete(self, bits: Sequence[bool]) -> None:
        start, _ = self.codec.block("discrete_input")
        await self._set("discrete_input", start, bits)

    async def publish_commands(self, values: Mapping[str, object]) -> None:
        """Command tags as the PLC sees them (initial values, write-backs, writes made over OPC UA)."""
        coils = {n: v for n, v in values.items() if self.codec.tag(n).table == "coil"}
        regs = {n: v for n, v in values.items() if self.codec.tag(n).table == "holding_register"}
        for name, v in coils.items():
            await self._set("coil", self.codec.tag(name).address, [bool(v)])
        for address, payload in self.codec.encode_tags("holding_register", regs):
            await self._set("holding_register", address, payload)

    async def read_registers(self, table: str, address: int, count: int) -> list[int] | list[bool]:
        """The datastore's current values (for status reports and tests)."""
        assert self._server is not None
        fc = {"coil": 1, "discrete_input": 2, "holding_register": 3, "input_register": 4}[table]
        self._internal = True
        try:
            return await self._server.async_getValues(self.unit_id, fc, address, count)
        finally:
            self._internal = False

    # ---------------------------------------------------------------- connections
    def connection_made(self, peer: Peer, identity: TlsIdentity | None = None) -> None:
        self.connections[peer.conn] = peer
        if identity is not None:
            log.info("Modbus connection from %s (TLS, client certificate %s)", peer, identity)
        else:
            log.info("Modbus connection from %s", peer)

    def tls_refused(self, peer: tuple[str, int], reason: str, identity: TlsIdentity | None = None) -> None:
        """Count a refused TLS client; log it and write it to the event log (once per host and reason a minute)."""
        self.tls_refusals += 1
        key = (peer[0], reason)
        now = time.monotonic()
        last = self._tls_logged.get(key)
        if last is not None and now - last < _REFUSAL_LOG_INTERVAL_S:
            self._tls_suppressed[key] = self._tls_suppressed.get(key, 0) + 1
            return
        self._tls_logged[key] = now
        if len(self._tls_logged) > 1000:  # a scan from many addresses: forget the oldest
            for k in sorted(self._tls_logged, key=self._tls_logged.__getitem__)[:500]:
                self._tls_logged.pop(k, None)
                self._tls_suppressed.pop(k, None)
        suppressed = self._tls_suppressed.pop(key, 0)
        more = f" ({suppressed} more since the last report)" if suppressed else ""
        host = f"[{peer[0]}]" if ":" in peer[0] else peer[0]
        log.warning("refused TLS client %s:%d: %s%s", host, peer[1], reason, more)
        detail: dict[str, Any] = {"reason": reason, "suppressed": suppressed}
        if identity is not None:
            detail |= {"subject_cn": identity.subject_cn, "role": identity.role}
        self.guard.events.record("tls_refused", peer=f"modbus {host}:{peer[1]}", detail=detail)

    def connection_lost(self, peer: Peer) -> None:
        self.connections.pop(peer.conn, None)
        log.info("Modbus connection closed: %s", peer)
        self.guard.clear_active("its connection closed", peer)

    # ---------------------------------------------------------------- request hooks
    def _trace_pdu(self, sending: bool, pdu: ModbusPDU) -> ModbusPDU | None:
        if sending:
            if getattr(pdu, "exception_code", 0) == ExcCodes.ILLEGAL_ADDRESS:
                self.illegal_address += 1
                log.warning("refused Modbus request fc %d: address outside the map (exception 2)",
                            pdu.function_code & 0x7F)
            return pdu
        if self.faults.no_answer():
            self.faults.dropped += 1
            return None  # the request handler skips a request it did not get: no write, no answer
        if pdu.dev_id != self.unit_id:
            if pdu.dev_id not in self._foreign_units:
                self._foreign_units.add(pdu.dev_id)
                log.warning("ignoring requests for unit id %d (this PLC is unit %d)", pdu.dev_id, self.unit_id)
            return None
        return pdu

    async def _action(
        self,
        func_code: int,
        _start_address: int,
        address: int,
        _count: int,
        _registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        if self._internal:
            return None
        delay = self.faults.latency()
        if delay > 0.0:
            self.faults.delayed += 1
            await asyncio.sleep(delay)
        if set_values is None:
            return None  # reads are open to anyone
        peer = REQUEST_PEER.get()
        table: TableName = "coil" if _FC_TABLE.get(func_code) == "c" else "holding_register"
        where = {"fc": func_code, "table": table, "address": address, "count": len(set_values)}
        if not self.guard.writer_allowed(peer):
            return self._refuse(peer, "writer_not_allowed", "address not among the allowed writers "
                                f"{list(self.guard.allowed_writers)}", ExcCodes.ILLEGAL_FUNCTION, where)
        try:
            changes = self.codec.decode_write(table, address, set_values)
        except CodecError as exc:
            if exc.reason == "unknown_address":
                return self._refuse(peer, "illegal_address", str(exc), ExcCodes.ILLEGAL_ADDRESS, where)
            return self._refuse(peer, "invalid_value", str(exc), ExcCodes.ILLEGAL_VALUE, where)
        assert peer is not None
        refusal = self.guard.check(peer, changes)
        if refusal is not None:
            return self._refuse(peer, refusal[0], refusal[1], ExcCodes.ILLEGAL_FUNCTION, where)
        try:
            await self.on_commands(changes, "modbus")
        except CommandRefused as exc:
            return self._refuse(peer, "command_refused", str(exc), ExcCodes.ILLEGAL_VALUE, where)
        self.guard.accept(peer, changes)
        # The registers take the plant's values, which differ from the request when the PLC wrote back.
        for name in changes:
            t = self.codec.tag(name)
            current = self.command_image.get(name)
            if current is None:
                continue
            off = t.address - address
            if t.table == "coil":
                cast(list[bool], set_values)[off] = bool(current)
            else:
                cast(list[int], set_values)[off : off + t.width] = encode_value(t, cast(float, current))
        return None

    def _refuse(self, peer: Peer | None, reason, message: str, code: ExcCodes, where: dict) -> ExcCodes:
        """Count, log (rate-limited) and event-log a refused write; the exception code to answer."""
        self.refused_writes += 1
        self.guard.refuse(peer, reason, f"fc {where['fc']} at {where['table']} {where['address']}: {message} "
                          f"(exception {int(code)})", **where, exception=int(code))
        return code
