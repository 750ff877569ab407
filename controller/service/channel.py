"""The bounded local channel between the cycle process and the dispatch process.

A ``socketpair`` (``AF_UNIX``, ``SOCK_STREAM``) carries frames: a 4-byte
big-endian length, then a UTF-8 JSON object whose ``"t"`` names its kind.
The cycle process sends snapshots (one per cycle), the answers to commands
and the boot/hello documents; the dispatch process sends commands, audit
records and its heartbeat (``alive``). Every command is answered with its
result (``res``, same ``id``).

Nothing in it is unbounded and nothing in it can make the cycle wait:

* :class:`CycleEnd` (the cycle process's end) never blocks. Its socket is
  non-blocking and written from the event loop when the kernel takes data
  (``add_writer``). Frames leave in the order they were made; there is at
  most one snapshot waiting: a newer one drops it (``snapshots_dropped``)
  and queues behind every frame made before it. Answers and hellos wait in
  an outbox of at most ``max_outbox_bytes``; past it a frame is dropped
  (``frames_dropped``; a dropped answer times out in the dispatch process). The kernel's socket
  buffer (``SO_SNDBUF``, set to ``SOCKET_BUFFER_BYTES``) is the only other
  place data waits.
* It reads at most ``READ_CHUNK`` bytes per wake-up, refuses a frame longer
  than ``max_frame_in`` (a protocol error: the channel is closed and the
  service restarts the dispatch process), and handles at most
  ``frames_per_window`` frames between two calls of :meth:`CycleEnd.new_window`
  (the cycle calls it once per cycle). Past that budget it stops reading
  until the next window: the kernel buffer fills and the dispatch process,
  whose own queue is bounded, refuses further commands. So no amount of
  traffic from the dispatch process costs the cycle process more than a
  fixed slice of time or memory per cycle.
* :class:`PeerEnd` (the dispatch process's end) uses asyncio streams with
  the same frame limit and a bounded number of commands in flight.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import itertools
import json
import logging
import socket
import struct
from collections import deque
from collections.abc import Callable
from typing import Any

__all__ = [
    "MAX_FRAME",
    "SOCKET_BUFFER_BYTES",
    "ChannelClosed",
    "encode",
    "CycleEnd",
    "PeerEnd",
    "socketpair",
]

log = logging.getLogger("controller.service.channel")

_LEN = struct.Struct(">I")
MAX_FRAME = 256 * 1024
"""Longest frame either side accepts (a snapshot is some 5 kB, a command a few hundred bytes). [bytes]"""
MAX_FRAME_IN_CYCLE = 16 * 1024
"""Longest frame the cycle process accepts from the dispatch process (commands, audits, alive). [bytes]"""
READ_CHUNK = 64 * 1024
"""The cycle process reads at most this much per wake-up. [bytes]"""
SOCKET_BUFFER_BYTES = 256 * 1024
"""SO_SNDBUF / SO_RCVBUF of both ends. [bytes]"""


class ChannelClosed(Exception):
    """The other end has gone (EOF, reset, protocol error)."""


def encode(doc: dict[str, Any]) -> bytes:
    body = json.dumps(doc, separators=(",", ":"), allow_nan=False, default=_default).encode("utf-8")
    if len(body) > MAX_FRAME:
        raise ValueError(f"frame of {len(body)} bytes exceeds {MAX_FRAME}")
    return _LEN.pack(len(body)) + body


def _default(obj: Any) -> Any:
    if isinstance(obj, bytes):
        return obj.hex()
    if isinstance(obj, tuple | set | frozenset):
        return list(obj)
    return str(obj)


def _finite(doc: Any) -> Any:
    """NaN and infinities become None (JSON has neither)."""
    if isinstance(doc, float):
        return doc if doc == doc and doc not in (float("inf"), float("-inf")) else None
    if isinstance(doc, dict):
        return {k: _finite(v) for k, v in doc.items()}
    if isinstance(doc, list | tuple):
        return [_finite(v) for v in doc]
    return doc


def socketpair() -> tuple[socket.socket, socket.socket]:
    """The two ends, each with bounded kernel buffers; the second one is meant for the child process."""
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    for s in (a, b):
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER_BYTES)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER_BYTES)
    return a, b


class CycleEnd:
    """The cycle process's end: never blocks, bounded in memory and in work per cycle."""

    def __init__(self, sock: socket.socket, on_frame: Callable[[dict[str, Any]], None],
                 on_closed: Callable[[str], None], *, max_outbox_bytes: int = 1 << 20,
                 frames_per_window: int = 64, max_frame_in: int = MAX_FRAME_IN_CYCLE):
        self.sock = sock
        sock.setblocking(False)
        self.on_frame = on_frame
        self.on_closed = on_closed
        self.max_outbox_bytes = max_outbox_bytes
        self.frames_per_window = frames_per_window
        self.max_frame_in = max_frame_in
        self._loop: asyncio.AbstractEventLoop | None = None
        self._out: deque[tuple[bool, bytes]] = deque()
        """Frames in the order they were made, each marked whether it is a snapshot."""
        self._out_bytes = 0
        self._snapshot_waiting = False
        self._partial = memoryview(b"")
        self._in = bytearray()
        self._window_frames = 0
        self._reading = False
        self._writing = False
        self.closed = False
        self.snapshots_sent = 0
        self.snapshots_dropped = 0
        self.frames_dropped = 0
        self.frames_received = 0
        self.reads_paused = 0

    def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._resume_reading()

    # ------------------------------------------------------------------ writing
    def send_snapshot(self, doc: dict[str, Any]) -> None:
        """The latest snapshot, after every frame queued before it; a snapshot still waiting is dropped
        (counted): the dispatch process sees frames in the order they were made, less stale snapshots.
        Never blocks."""
        if self.closed:
            return
        if self._snapshot_waiting:
            for i, (is_snap, frame) in enumerate(self._out):
                if is_snap:
                    del self._out[i]
                    self._out_bytes -= len(frame)
                    self.snapshots_dropped += 1
                    break
        frame = encode(_finite(doc))
        self._out.append((True, frame))
        self._out_bytes += len(frame)
        self._snapshot_waiting = True
        self._flush()

    def send(self, doc: dict[str, Any]) -> bool:
        """Queue a frame (an answer, a hello); False when it was dropped because the outbox is full."""
        if self.closed:
            return False
        frame = encode(_finite(doc))
        if self._out_bytes + len(frame) > self.max_outbox_bytes:
            self.frames_dropped += 1
            return False
        self._out.append((False, frame))
        self._out_bytes += len(frame)
        self._flush()
        return True

    @property
    def backlog_bytes(self) -> int:
        return self._out_bytes + len(self._partial)

    def _next_frame(self) -> bytes | None:
        if not self._out:
            return None
        is_snap, frame = self._out.popleft()
        self._out_bytes -= len(frame)
        if is_snap:
            self._snapshot_waiting = False
            self.snapshots_sent += 1
        return frame

    def _flush(self) -> None:
        while not self.closed:
            if not self._partial:
                frame = self._next_frame()
                if frame is None:
                    self._stop_writing()
                    return
                self._partial = memoryview(frame)
            try:
                n = self.sock.send(self._partial)
            except (BlockingIOError, InterruptedError):
                self._start_writing()
                return
            except OSError as exc:
                self._close(f"send failed: {exc}")
                return
            self._partial = self._partial[n:]

    def _start_writing(self) -> None:
        if not self._writing and self._loop is not None and not self.closed:
            self._loop.add_writer(self.sock.fileno(), self._flush)
            self._writing = True

    def _stop_writing(self) -> None:
        if self._writing and self._loop is not None:
            self._loop.remove_writer(self.sock.fileno())
            self._writing = False

    # ------------------------------------------------------------------ reading
    def new_window(self) -> None:
        """A new cycle: the frame budget is refilled and reading resumes if it was paused."""
        self._window_frames = 0
        if not self.closed:
            self._parse()
            self._resume_reading()

    def _resume_reading(self) -> None:
        if not self._reading and self._loop is not None and not self.closed:
            self._loop.add_reader(self.sock.fileno(), self._on_readable)
            self._reading = True

    def _pause_reading(self) -> None:
        if self._reading and self._loop is not None:
            self._loop.remove_reader(self.sock.fileno())
            self._reading = False
            self.reads_paused += 1

    def _on_readable(self) -> None:
        if self._window_frames >= self.frames_per_window or len(self._in) > self.max_frame_in + _LEN.size:
            self._pause_reading()
            return
        try:
            data = self.sock.recv(READ_CHUNK)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._close(f"receive failed: {exc}")
            return
        if not data:
            self._close("end of file")
            return
        self._in += data
        self._parse()

    def _parse(self) -> None:
        while not self.closed and len(self._in) >= _LEN.size:
            if self._window_frames >= self.frames_per_window:
                self._pause_reading()
                return
            (n,) = _LEN.unpack_from(self._in)
            if n > self.max_frame_in:
                self._close(f"protocol error: a frame of {n} bytes (at most {self.max_frame_in})")
                return
            if len(self._in) < _LEN.size + n:
                return
            body = bytes(self._in[_LEN.size:_LEN.size + n])
            del self._in[:_LEN.size + n]
            try:
                doc = json.loads(body)
            except (UnicodeDecodeError, ValueError):
                self._close("protocol error: a frame that is not JSON")
                return
            if not isinstance(doc, dict) or not isinstance(doc.get("t"), str):
                self._close("protocol error: a frame without a kind")
                return
            self._window_frames += 1
            self.frames_received += 1
            try:
                self.on_frame(doc)
            except Exception:  # a bad frame must never reach the cycle
                log.exception("channel frame handler failed on a %r frame", doc.get("t"))

    # ------------------------------------------------------------------ closing
    def _close(self, why: str) -> None:
        if self.closed:
            return
        self.closed = True
        self._stop_writing()
        if self._reading and self._loop is not None:
            self._loop.remove_reader(self.sock.fileno())
            self._reading = False
        with contextlib.suppress(OSError):
            self.sock.close()
        self._out.clear()
        self._out_bytes = 0
        self._snapshot_waiting = False
        self._partial = memoryview(b"")
        self._in.clear()
        try:
            self.on_closed(why)
        except Exception:
            log.exception("channel close handler failed")

    def close(self) -> None:
        """Close without telling the handler (the service closes it on purpose)."""
        if self.closed:
            return
        handler, self.on_closed = self.on_closed, lambda why: None
        self._close("closed")
        self.on_closed = handler


class PeerEnd:
    """The dispatch process's end: asyncio streams, frames up to MAX_FRAME, bounded commands in flight."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, *,
                 max_in_flight: int = 16, max_write_buffer: int = 1 << 20):
        self.reader = reader
        self.writer = writer
        self.max_in_flight = max_in_flight
        self.max_write_buffer = max_write_buffer
        self._ids = itertools.count(1)
        self._waiting: dict[int, asyncio.Future] = {}
        self.closed = False
        self.sent_dropped = 0

    @classmethod
    async def from_socket(cls, sock: socket.socket, **kw) -> PeerEnd:
        reader, writer = await asyncio.open_unix_connection(sock=sock, limit=MAX_FRAME + _LEN.size)
        return cls(reader, writer, **kw)

    async def read(self) -> dict[str, Any]:
        """The next frame; ChannelClosed at EOF or on a protocol error."""
        try:
            head = await self.reader.readexactly(_LEN.size)
            (n,) = _LEN.unpack(head)
            if n > MAX_FRAME:
                raise ChannelClosed(f"protocol error: a frame of {n} bytes")
            body = await self.reader.readexactly(n)
        except (asyncio.IncompleteReadError, ConnectionError, OSError) as exc:
            self._fail()
            raise ChannelClosed(str(exc) or "end of file") from None
        try:
            doc = json.loads(body)
        except ValueError as exc:
            self._fail()
            raise ChannelClosed(f"protocol error: {exc}") from None
        if doc.get("t") == "res":
            fut = self._waiting.pop(int(doc.get("id", -1)), None)
            if fut is not None and not fut.done():
                fut.set_result(doc)
        return doc

    def send(self, doc: dict[str, Any]) -> bool:
        """Queue a frame without waiting; False (dropped) when the cycle process is not reading."""
        if self.closed:
            return False
        transport = self.writer.transport
        if transport.get_write_buffer_size() > self.max_write_buffer:
            self.sent_dropped += 1
            return False
        try:
            self.writer.write(encode(_finite(doc)))
        except (ConnectionError, OSError, RuntimeError):
            self._fail()
            return False
        return True

    @property
    def in_flight(self) -> int:
        return len(self._waiting)

    async def request(self, doc: dict[str, Any], timeout_s: float) -> dict[str, Any]:
        """Send a command and wait for its answer: ``{"code": "Good" | "Bad...", ...}``."""
        if self.closed:
            return {"code": "BadCommunicationError", "message": "no channel to the controller", "local": True}
        if len(self._waiting) >= self.max_in_flight:
            return {"code": "BadTooManyOperations", "message": "too many requests waiting for the controller",
                    "local": True}
        rid = next(self._ids)
        fut = asyncio.get_running_loop().create_future()
        self._waiting[rid] = fut
        if not self.send({**doc, "t": "cmd", "id": rid}):
            self._waiting.pop(rid, None)
            return {"code": "BadResourceUnavailable", "message": "the controller is not taking requests", "local": True}
        try:
            return await asyncio.wait_for(fut, timeout_s)
        except TimeoutError:
            return {"code": "BadTimeout", "message": f"no answer from the controller within {timeout_s:g} s", "local": True}
        finally:
            self._waiting.pop(rid, None)

    def _fail(self) -> None:
        self.closed = True
        for fut in self._waiting.values():
            if not fut.done():
                fut.set_result({"code": "BadCommunicationError", "message": "channel to the controller closed",
                                "local": True})
        self._waiting.clear()

    async def close(self) -> None:
        self._fail()
        with contextlib.suppress(Exception):
            self.writer.close()
            await asyncio.wait_for(self.writer.wait_closed(), 1.0)


def is_disconnect(exc: BaseException) -> bool:
    return isinstance(exc, ChannelClosed) or (isinstance(exc, OSError) and exc.errno in (
        errno.EPIPE, errno.ECONNRESET, errno.EBADF))
