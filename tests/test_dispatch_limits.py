"""The bounds on what network clients can make the dispatch process do (dispatch_limits, telemetry).

In-process, with the rig of ``test_dispatch_harness`` and real sockets on 127.0.0.0/8 (each test
client address its own 127.x.y.z). What is asserted is behaviour, not speed: what is refused and
why, what is closed, how much a flood gets to send before the server stops reading. Waiting is
polling with generous timeouts (a refused socket sees EOF or a reset), never a fixed sleep.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import struct
import time

import pytest
from asyncua import ua
from asyncua.ua.uaerrors import UaError, UaStatusCodeError
from test_dispatch_harness import PASSWORDS, Rig, connect, pipeline_node, sign_in_outcome

from controller.service.telemetry import HttpLimits, MetricsView, ServiceMetrics, TelemetryServer

S = ua.StatusCodes


def hello(url: str) -> bytes:
    body = struct.pack("<IIIII", 0, 65536, 65536, 0, 0) + struct.pack("<i", len(url)) + url.encode()
    return b"HELF" + struct.pack("<I", 8 + len(body)) + body


def open_from(source: str, port: int) -> socket.socket:
    s = socket.socket()
    s.bind((source, 0))
    s.settimeout(30)
    s.connect(("127.0.0.1", port))
    return s


def read_until_closed(s: socket.socket) -> bytes:
    """Everything the server sends until it closes (EOF or reset)."""
    got = b""
    try:
        while chunk := s.recv(65536):
            got += chunk
    except (ConnectionResetError, BrokenPipeError):
        pass
    return got


async def in_thread(fn, *args):
    return await asyncio.get_running_loop().run_in_executor(None, fn, *args)


def test_junk_idle_sockets_and_connections_per_address(tmp_path):
    limits = {"max_connections_per_address": 3, "hello_timeout_s": 0.5, "presignin_timeout_s": 1.0}

    async def main():
        rig = await Rig(tmp_path, limits=limits).start()
        port = int(rig.url.rsplit(":", 1)[1].split("/")[0])
        st = rig.server.stats
        try:
            # Junk before any Hello: an OPC UA Error, then the connection is closed; nothing is buffered.
            s = open_from("127.0.0.2", port)
            s.sendall(os.urandom(64))
            reply = await in_thread(read_until_closed, s)
            assert reply[:3] in (b"ERR", b"")
            s.close()
            # A flood of 100 MiB: the server stops reading at the first bytes and closes; the sender gets
            # only as far as the kernel's buffers take.
            def flood() -> int:
                f = open_from("127.0.0.3", port)
                sent = 0
                block = os.urandom(1 << 20)
                try:
                    for _ in range(100):
                        f.sendall(block)
                        sent += len(block)
                except OSError:
                    pass
                finally:
                    f.close()
                return sent
            assert await in_thread(flood) < 32 * (1 << 20)
            # A Hello that is far too large is refused before it is read.
            s = open_from("127.0.0.2", port)
            s.sendall(b"HELF" + struct.pack("<I", 50 << 20) + b"x" * 1000)
            assert (await in_thread(read_until_closed, s))[:3] in (b"ERR", b"")
            s.close()
            assert st.refused.get("junk", 0) >= 2 and st.refused.get("too_large", 0) >= 1

            # An idle socket is closed when it says no Hello in time; one that says Hello but never signs
            # in is closed too (pre-sign-in limit).
            idle = open_from("127.0.0.4", port)
            assert await in_thread(read_until_closed, idle) == b""
            idle.close()
            quiet = open_from("127.0.0.4", port)
            quiet.sendall(hello(rig.url))
            assert (await in_thread(read_until_closed, quiet))[:3] == b"ACK"
            quiet.close()
            assert st.refused.get("hello_timeout", 0) >= 1

            # At most 3 connections from one address; a fourth is reset at once, another address is served.
            held = [open_from("127.0.0.5", port) for _ in range(3)]
            for h in held:
                h.sendall(hello(rig.url))
                assert await in_thread(h.recv, 3) == b"ACK"
            fourth = open_from("127.0.0.5", port)
            assert await in_thread(read_until_closed, fourth) == b""
            fourth.close()
            assert st.refused.get("connections_per_address", 0) >= 1
            c = await connect(rig, "vera", source="127.0.0.6")
            assert await (await pipeline_node(c, "ControlState")).read_value() == "Auto"
            await c.disconnect()
            for h in held:
                h.close()
            # The gate counts only what is open.
            gate = rig.server.server.gate
            await _until(lambda: gate.by_address.get("127.0.0.5", 0) == 0)
        finally:
            await rig.stop()

    asyncio.run(main())


async def _until(pred, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, "condition not reached"
        await asyncio.sleep(0.02)


def test_failed_logins_per_address_and_per_name_hashing_off_the_loop(tmp_path):
    security = {"max_failed_logins_per_address": 3, "address_lockout_s": 600.0, "max_failed_logins": 3,
                "lockout_s": 600.0}

    async def main():
        rig = await Rig(tmp_path, security=security).start()
        st, store, pool = rig.server.stats, rig.server.users, rig.server.pool
        try:
            # Made-up names, a new one each time, from one address: the address is locked out after 3 ...
            for i in range(3):
                assert await sign_in_outcome(connect(rig, f"nobody{i}", "whatever-1", source="127.0.1.1")) \
                    == S.BadUserAccessDenied
            # ... even for a real user with the right password, while another address is not.
            assert await sign_in_outcome(connect(rig, "otto", source="127.0.1.1")) == S.BadUserAccessDenied
            assert st.logins.get("address_locked", 0) >= 1
            assert await sign_in_outcome(connect(rig, "otto", source="127.0.1.2")) == "signed in"

            # A made-up name is locked out like a real one (from three addresses: each stays under its limit).
            for k in range(3):
                assert await sign_in_outcome(connect(rig, "mallory", "guess-guess", source=f"127.0.2.{k + 1}")) \
                    == S.BadUserAccessDenied
            assert store.locked("mallory") > 0
            assert await sign_in_outcome(connect(rig, "mallory", "guess-guess", source="127.0.2.9")) \
                == S.BadUserAccessDenied
            assert st.logins.get("user_locked", 0) >= 1

            # Every password check ran on the hash pool's threads; a sign-in asyncua would activate without
            # the pool's verdict (a path that skipped the check) is refused, never hashed on the loop.
            assert pool.hashed >= 5 and pool.pending == 0
            assert rig.server.user_manager.get_user(None, username="otto", password=PASSWORDS["otto"]) is None
        finally:
            await rig.stop()

    asyncio.run(main())


def test_message_size_and_chunk_count(tmp_path):
    limits = {"max_message_bytes": 262144, "max_chunk_bytes": 8192, "max_chunk_count": 8}

    async def main():
        rig = await Rig(tmp_path, limits=limits).start()
        try:
            for size, chunks in ((100_000, 8), (300_000, 64)):  # too many chunks; then too many bytes
                rig.server.server.limits.max_chunk_count = chunks
                c = await connect(rig, "otto")
                node = await pipeline_node(c, "FlowSetpoint")
                with pytest.raises((UaError, ConnectionError, TimeoutError, OSError)):
                    await asyncio.wait_for(node.write_value(ua.Variant("x" * size, ua.VariantType.String)), 30)
                with contextlib.suppress(Exception):  # the server closed the connection
                    await c.disconnect()
            # A request within the limits is read (and refused by type: the transport took it).
            rig.server.server.limits.max_chunk_count = 8
            c = await connect(rig, "otto")
            node = await pipeline_node(c, "FlowSetpoint")
            with pytest.raises(UaStatusCodeError) as exc:
                await node.write_value(ua.Variant("x" * 40_000, ua.VariantType.String))
            assert exc.value.code == S.BadTypeMismatch
            await c.disconnect()
        finally:
            await rig.stop()

    asyncio.run(main())


def test_telemetry_http_limits():
    async def main():
        view = MetricsView(process_metrics=False)
        m = ServiceMetrics()
        m.last_cycle_end = time.monotonic()
        view.update({"metrics": m.to_doc()})
        server = TelemetryServer(view, lambda: 1e9, "127.0.0.1", 0,
                                 HttpLimits(max_connections=2, max_request_bytes=1024, request_timeout_s=0.5))
        host, port = await server.start()

        def ask(raw: bytes) -> bytes:
            with socket.create_connection((host, port), timeout=30) as s:
                s.sendall(raw)
                return read_until_closed(s)

        try:
            ok = await in_thread(ask, b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
            assert ok.startswith(b"HTTP/1.1 200") and json.loads(ok.split(b"\r\n\r\n", 1)[1])["live"] is True
            big = await in_thread(ask, b"GET /metrics HTTP/1.1\r\nX-Pad: " + b"a" * 4096 + b"\r\n\r\n")
            assert big.startswith(b"HTTP/1.1 431")
            body = await in_thread(ask, b"POST /metrics HTTP/1.1\r\nContent-Length: 10\r\n\r\n0123456789")
            assert body.startswith(b"HTTP/1.1 413")
            # A request that never ends is answered 408 and closed at the deadline.
            slow = await in_thread(ask, b"GET /metr")
            assert slow.startswith(b"HTTP/1.1 408")
            # Two connections at most: a third is 503 at once.
            held = [socket.create_connection((host, port), timeout=30) for _ in range(2)]
            for h in held:
                h.sendall(b"GET /")
            await _until(lambda: server.active == 2)
            third = await in_thread(ask, b"GET /healthz HTTP/1.1\r\n\r\n")
            assert third.startswith(b"HTTP/1.1 503")
            for h in held:
                h.close()
            assert server.refused["connections"] >= 1 and server.refused["too_large"] >= 1
            assert server.refused["timeout"] >= 1 and server.refused["body"] >= 1
        finally:
            await server.stop()

    asyncio.run(main())
