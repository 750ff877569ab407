"""Bounds on what a network client can make the dispatch process do.

asyncua 2.1 buffers whatever a client sends before it has parsed a whole
message (``bytes +=`` on every read: memory without limit and quadratic
time on junk), lets any number of sockets from one address sit idle for
30 s before a sign-in, and checks passwords on the serving loop. Here:

* :class:`LimitedProtocol` replaces asyncua's per-connection protocol. It
  looks at the 8-byte header of every message as soon as it arrives: a
  first message that is not a Hello, a message type a client never sends,
  a chunk type other than F/C/A or a chunk larger than ``max_chunk_bytes``
  (a Hello larger than ``MAX_HELLO_BYTES``) ends the connection at once
  with an OPC UA Error message (``BadTcpMessageTypeInvalid``,
  ``BadTcpMessageTooLarge``), so junk costs one read, never a buffer. The
  connection's buffer is a ``bytearray`` of at most one chunk plus one
  read; when more than ``max_queued_bytes`` wait for the processor, the
  socket stops being read (TCP flow control pushes back). A connection that
  sends no Hello within ``hello_timeout_s`` is closed; one that activates
  no session within ``presignin_timeout_s`` too (asyncua's activation
  watchdog, shortened). Message size and chunk count are asyncua's
  ``TransportLimits`` (``max_message_bytes``, ``max_chunk_count``).
* :class:`ConnectionGate` admits at most ``max_connections`` connections
  and at most ``max_connections_per_address`` from one client address; a
  refused connection is reset at once.
* :class:`LoginGuard` counts failed sign-ins per client address: after
  ``max_failed_logins_per_address`` within ``address_window_s`` the address
  may not try again for ``address_lockout_s`` (whatever the user name, so
  made-up names do not escape it). The per-user-name lockout is the user
  store's (:class:`~controller.service.dispatch.users.UserStore`).
* :class:`HashPool` runs the password hash (scrypt, some 40 ms and 16 MiB)
  on ``hash_workers`` threads, never on the serving loop, with at most
  ``max_pending_logins`` waiting; one more sign-in is refused at once.

The processor (:class:`DispatchProcessor`) does the password check before
asyncua's synchronous ActivateSession runs, so the user manager only reads
the verdict.
"""

from __future__ import annotations

import asyncio
import contextvars
import logging
import time
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from asyncua import ua
from asyncua.common.connection import TransportLimits
from asyncua.common.utils import Buffer
from asyncua.server.binary_server_asyncio import BinaryServer, OPCUAProtocol
from asyncua.server.internal_session import SessionState
from asyncua.server.server import Server
from asyncua.server.uaprocessor import UaProcessor
from asyncua.ua.ua_binary import (
    header_from_binary,
    nodeid_from_binary,
    struct_from_binary,
    uatcp_to_binary,
)

__all__ = [
    "MAX_HELLO_BYTES",
    "NetLimits",
    "ConnectionGate",
    "LoginGuard",
    "HashPool",
    "LoginVerdict",
    "VERDICT",
    "DispatchProcessor",
    "LimitedProtocol",
    "LimitedBinaryServer",
    "LimitedServer",
    "NetStats",
]

log = logging.getLogger("controller.service.dispatch.limits")

MAX_HELLO_BYTES = 8192
"""A Hello is 32 bytes and an endpoint URL (at most 4096 characters by the specification). [bytes]"""
_CLIENT_TYPES = {b"HEL", b"OPN", b"MSG", b"CLO"}
_CHUNK_TYPES = {b"F", b"C", b"A"}
_ACTIVATE = ua.NodeId(ua.ObjectIds.ActivateSessionRequest_Encoding_DefaultBinary)


@dataclass(frozen=True)
class NetLimits:
    max_connections: int = 100
    max_connections_per_address: int = 16
    max_message_bytes: int = 1 << 20
    max_chunk_bytes: int = 65535
    max_chunk_count: int = 32
    hello_timeout_s: float = 2.0
    presignin_timeout_s: float = 10.0
    max_pending_messages: int = 32
    max_queued_bytes: int = 1 << 20


@dataclass
class NetStats:
    """What the dispatch process counts (exposed on /metrics)."""

    refused: dict[str, int] = field(default_factory=dict)
    logins: dict[str, int] = field(default_factory=dict)

    def refuse(self, reason: str) -> None:
        self.refused[reason] = self.refused.get(reason, 0) + 1

    def login(self, outcome: str) -> None:
        self.logins[outcome] = self.logins.get(outcome, 0) + 1


class ConnectionGate:
    """Connections open now, in total and per client address."""

    def __init__(self, limits: NetLimits, stats: NetStats):
        self.limits, self.stats = limits, stats
        self.by_address: dict[str, int] = {}
        self.total = 0

    def admit(self, address: str) -> str | None:
        """None when admitted (and counted), else the reason."""
        if self.total >= self.limits.max_connections:
            return "connections"
        if self.by_address.get(address, 0) >= self.limits.max_connections_per_address:
            return "connections_per_address"
        self.total += 1
        self.by_address[address] = self.by_address.get(address, 0) + 1
        return None

    def release(self, address: str) -> None:
        self.total = max(0, self.total - 1)
        n = self.by_address.get(address, 0) - 1
        if n > 0:
            self.by_address[address] = n
        else:
            self.by_address.pop(address, None)


@dataclass
class _Window:
    count: int = 0
    first: float = 0.0
    locked_until: float = 0.0


class LoginGuard:
    """Failed sign-ins per client address; a bounded table (the oldest entries go first)."""

    def __init__(self, max_failures: int, window_s: float, lockout_s: float, max_entries: int = 10000,
                 clock: Callable[[], float] = time.monotonic):
        self.max_failures, self.window_s, self.lockout_s = max_failures, window_s, lockout_s
        self.max_entries = max_entries
        self.clock = clock
        self._by_address: OrderedDict[str, _Window] = OrderedDict()

    def refused(self, address: str) -> float:
        """Seconds the address must still wait (0: it may try)."""
        w = self._by_address.get(address)
        if w is None:
            return 0.0
        return max(0.0, w.locked_until - self.clock())

    def failed(self, address: str) -> bool:
        """Count a failure; True when the address is locked out by it."""
        now = self.clock()
        w = self._by_address.pop(address, None) or _Window(first=now)
        self._by_address[address] = w
        while len(self._by_address) > self.max_entries:
            self._by_address.popitem(last=False)
        if now - w.first > self.window_s:
            w.count, w.first = 0, now
        w.count += 1
        if w.count >= self.max_failures:
            w.locked_until, w.count, w.first = now + self.lockout_s, 0, now
            return True
        return False

    def succeeded(self, address: str) -> None:
        w = self._by_address.get(address)
        if w is not None and w.locked_until <= self.clock():
            del self._by_address[address]


class PoolBusy(Exception):
    pass


class HashPool:
    """Password hashing on a few threads, with a bounded queue."""

    def __init__(self, workers: int, max_pending: int):
        self._executor = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="dispatch-hash")
        self.max_pending = max_pending
        self.pending = 0
        self.hashed = 0

    async def run(self, fn: Callable[..., Any], *args: Any) -> Any:
        if self.pending >= self.max_pending:
            raise PoolBusy
        self.pending += 1
        try:
            return await asyncio.get_running_loop().run_in_executor(self._executor, fn, *args)
        finally:
            self.pending -= 1
            self.hashed += 1

    def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)


@dataclass(frozen=True)
class LoginVerdict:
    """The outcome of a sign-in, decided before asyncua's ActivateSession reads it."""

    username: str
    password: str
    record: Any | None
    reason: str = ""


VERDICT: contextvars.ContextVar[LoginVerdict | None] = contextvars.ContextVar("dispatch_login_verdict", default=None)


class DispatchProcessor(UaProcessor):
    """asyncua's processor; a UserName ActivateSession is checked (off the loop) before asyncua runs it."""

    authenticator: Any = None  # async (address, username, password) -> LoginVerdict

    async def process_message(self, seqhdr, body):
        pos = body.cur_pos
        try:
            typeid = nodeid_from_binary(body)
        finally:
            body.rewind(cur_pos=pos)
        if typeid != _ACTIVATE or self.session is None or self.authenticator is None:
            return await super().process_message(seqhdr, body)
        verdict = None
        try:
            peek = body.copy()
            nodeid_from_binary(peek)
            struct_from_binary(ua.RequestHeader, peek)
            params = struct_from_binary(ua.ActivateSessionParameters, peek)
            token = params.UserIdentityToken
            if isinstance(token, ua.UserNameIdentityToken):
                username, password = self.iserver.decrypt_user_token(self.session, token)
                address = self.name[0] if isinstance(self.name, tuple) else str(self.name)
                verdict = await self.authenticator(address, str(username or ""), str(password or ""))
        except Exception:  # asyncua's own ActivateSession answers the malformed request
            verdict = None
        reset = VERDICT.set(verdict)
        try:
            return await super().process_message(seqhdr, body)
        finally:
            VERDICT.reset(reset)

    async def close(self):
        await super().close()
        s = self.session
        if s is not None and s.state != SessionState.Closed:
            s.detached_at = time.monotonic()  # kept for its subscriptions: the first to go when sessions run out


class LimitedProtocol(OPCUAProtocol):
    """asyncua's connection protocol with the header checks, a bounded buffer and the Hello deadline."""

    def __init__(self, *args: Any, net: NetLimits, gate: ConnectionGate, stats: NetStats, authenticator: Any,
                 **kw: Any):
        super().__init__(*args, **kw)
        self.net, self.gate, self.stats, self.authenticator = net, gate, stats, authenticator
        self._buf = bytearray()
        self._hello_seen = False
        self._address: str | None = None
        self._queued_bytes = 0
        self._paused = False
        self._hello_timer: asyncio.TimerHandle | None = None
        self._dead = False
        self._registered = False

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        peer = transport.get_extra_info("peername")
        address = peer[0] if isinstance(peer, tuple) else str(peer)
        why = self.gate.admit(address)
        if why is not None:
            self.stats.refuse(why)
            self._dead = True
            transport.abort()  # a reset: nothing of it is kept
            return
        self._address = address
        super().connection_made(transport)
        if self.transport is None:  # asyncua's own max_connections refused it
            self.gate.release(address)
            self._address = None
            self._dead = True
            return
        self._registered = True
        # The processor that checks passwords off the loop, in place of asyncua's.
        proc = DispatchProcessor(self.iserver, self.transport, self.limits)
        proc.set_policies(self.policies)
        proc.authenticator = self.authenticator
        self.processor = proc
        self._hello_timer = asyncio.get_running_loop().call_later(self.net.hello_timeout_s, self._no_hello)

    def _no_hello(self) -> None:
        if not self._hello_seen and self.transport is not None:
            self.stats.refuse("hello_timeout")
            self.transport.abort()

    def connection_lost(self, ex: BaseException | None) -> None:
        if self._hello_timer is not None:
            self._hello_timer.cancel()
        if self._address is not None:
            self.gate.release(self._address)
            self._address = None
        self._buf.clear()
        if self._registered:
            self._registered = False
            super().connection_lost(ex)

    def _fail(self, code: int, reason: str, stat: str) -> None:
        self.stats.refuse(stat)
        self._dead = True
        self._buf.clear()
        if self.transport is not None:
            try:
                self.transport.write(uatcp_to_binary(ua.MessageType.Error,
                                                     ua.ErrorMessage(ua.StatusCode(code), reason)))
            except Exception:
                pass
            self.transport.close()

    def data_received(self, data: bytes) -> None:
        if self._dead or self.transport is None:
            return
        self._buf += data
        while len(self._buf) >= 8 and not self._dead:
            mtype, ctype = bytes(self._buf[0:3]), bytes(self._buf[3:4])
            size = int.from_bytes(self._buf[4:8], "little")
            if mtype not in _CLIENT_TYPES or ctype not in _CHUNK_TYPES:
                self._fail(ua.StatusCodes.BadTcpMessageTypeInvalid, "not an OPC UA message", "junk")
                return
            if not self._hello_seen and mtype != b"HEL":
                self._fail(ua.StatusCodes.BadTcpMessageTypeInvalid, "Hello expected", "junk")
                return
            if self._hello_seen and mtype == b"HEL":
                self._fail(ua.StatusCodes.BadTcpMessageTypeInvalid, "a second Hello", "junk")
                return
            limit = MAX_HELLO_BYTES if mtype == b"HEL" else self.net.max_chunk_bytes
            if size > limit or size < (8 if mtype == b"HEL" else 12):
                self._fail(ua.StatusCodes.BadTcpMessageTooLarge if size > limit else
                           ua.StatusCodes.BadTcpMessageTypeInvalid, f"chunk of {size} bytes", "too_large")
                return
            if len(self._buf) < size:
                return  # at most one chunk waits here
            msg = bytes(self._buf[:size])
            del self._buf[:size]
            if mtype == b"HEL":
                self._hello_seen = True
                if self._hello_timer is not None:
                    self._hello_timer.cancel()
            buf = Buffer(msg)
            header = header_from_binary(buf)
            try:
                self.messages.put_nowait((header, buf))
            except asyncio.QueueFull:
                self._fail(ua.StatusCodes.BadTcpNotEnoughResources, "too many messages waiting", "queue")
                return
            self._queued_bytes += size
            if self._queued_bytes > self.net.max_queued_bytes and not self._paused:
                self._paused = True
                self.transport.pause_reading()

    async def _process_one_msg(self, header: Any, buf: Buffer) -> bool:
        try:
            return await super()._process_one_msg(header, buf)
        finally:
            self._queued_bytes -= header.packet_size
            if self._paused and self._queued_bytes <= self.net.max_queued_bytes // 4 and self.transport is not None:
                self._paused = False
                self.transport.resume_reading()


class LimitedBinaryServer(BinaryServer):
    def __init__(self, *args: Any, net: NetLimits, gate: ConnectionGate, stats: NetStats, authenticator: Any,
                 **kw: Any):
        super().__init__(*args, **kw)
        self.net, self.gate, self.stats, self.authenticator = net, gate, stats, authenticator

    def _make_protocol(self) -> OPCUAProtocol:
        return LimitedProtocol(iserver=self.iserver, policies=self._policies, clients=self.clients,
                               closing_tasks=self.closing_tasks, limits=self.limits, net=self.net, gate=self.gate,
                               stats=self.stats, authenticator=self.authenticator)


class LimitedServer(Server):
    """asyncua's Server whose listener is :class:`LimitedBinaryServer`."""

    net: NetLimits
    gate: ConnectionGate
    stats: NetStats
    authenticator: Any

    def configure_limits(self, net: NetLimits, stats: NetStats, authenticator: Any) -> None:
        self.net, self.stats, self.authenticator = net, stats, authenticator
        self.gate = ConnectionGate(net, stats)
        self.limits = TransportLimits(max_recv_buffer=net.max_chunk_bytes, max_send_buffer=net.max_chunk_bytes,
                                      max_chunk_count=net.max_chunk_count, max_message_size=net.max_message_bytes)
        self.iserver.max_connections = net.max_connections
        self.iserver.max_pending_activation_seconds = net.presignin_timeout_s
        self.iserver.max_pending_messages_per_connection = net.max_pending_messages

    async def start(self) -> None:
        import socket

        from asyncua.crypto import uacrypto

        if self.iserver.certificate is not None:
            uacrypto.check_certificate(self.iserver.certificate, self._application_uri, socket.gethostname())
        await self._setup_server_nodes()
        await self.iserver.start()
        try:
            host, port = self._get_bind_socket_info()
            self.bserver = LimitedBinaryServer(self.iserver, host, port, self.limits, net=self.net, gate=self.gate,
                                               stats=self.stats, authenticator=self.authenticator)
            self.bserver.set_policies(self._policies)
            await self.bserver.start()
        except Exception:
            await self.iserver.stop()
            raise
