"""The bounded channel between the cycle process and the dispatch process (controller.service.channel).

Both ends in one event loop over a real socketpair. What is asserted does not depend on speed:
that the cycle's end never waits, what it keeps when the other end does not read, the order of the
frames, the per-cycle budget of frames it handles, and that a frame too long closes the channel.
"""

from __future__ import annotations

import asyncio
import socket
import struct

from controller.service.channel import (
    MAX_FRAME_IN_CYCLE,
    SOCKET_BUFFER_BYTES,
    CycleEnd,
    PeerEnd,
    socketpair,
)

SNAP = {"t": "snap", "pad": "x" * 5000}  # about the size of a real snapshot


async def settle(pred, spins: int = 2000) -> bool:
    """Let the loop run (iterations, not time) until ``pred()``; its value."""
    for _ in range(spins):
        if pred():
            return True
        await asyncio.sleep(0)
    return bool(pred())


def test_commands_are_answered_and_frames_keep_their_order():
    async def main():
        a, b = socketpair()
        got: list[dict] = []
        cycle = CycleEnd(a, lambda doc: (got.append(doc), cycle.send({"t": "res", "id": doc["id"], "code": "Good",
                                                                      "echo": doc["op"]})),
                         lambda why: None)
        cycle.start()
        peer = await PeerEnd.from_socket(b)
        reader = asyncio.create_task(_drain(peer, []))
        answer = await peer.request({"op": "setpoint", "value": 0.6}, 5.0)
        assert answer["code"] == "Good" and answer["echo"] == "setpoint"
        assert got[0]["t"] == "cmd" and got[0]["value"] == 0.6
        reader.cancel()
        await peer.close()
        cycle.close()

    asyncio.run(main())


class _Full:
    """A socket whose kernel buffer is full: every send would block."""

    def setblocking(self, flag: bool) -> None:
        pass

    def send(self, data) -> int:
        raise BlockingIOError

    def fileno(self) -> int:
        return -1

    def close(self) -> None:
        pass


def test_a_newer_snapshot_goes_behind_the_answers_made_before_it():
    # A snapshot waiting, then an answer, then a newer snapshot: the waiting one is dropped and the newer
    # one leaves after the answer, so the dispatch process never sees an older state after a newer answer.
    cycle = CycleEnd(_Full(), lambda doc: None, lambda why: None)
    cycle.send({"t": "res", "id": 6, "code": "Good"})  # being written (the kernel takes nothing now)
    cycle.send_snapshot({"t": "snap", "n": 1})
    cycle.send({"t": "res", "id": 7, "code": "Good"})
    cycle.send_snapshot({"t": "snap", "n": 2})
    kinds = [(is_snap, frame[4:]) for is_snap, frame in cycle._out]
    assert [k for k, _ in kinds] == [False, True] and b'"n":2' in kinds[1][1]
    assert cycle.snapshots_dropped == 1


def _frame(doc: dict) -> bytes:
    import json

    body = json.dumps(doc).encode()
    return struct.pack(">I", len(body)) + body


async def _drain(peer: PeerEnd, into: list) -> None:
    while True:
        into.append(await peer.read())


def test_a_peer_that_does_not_read_costs_the_cycle_nothing():
    async def main():
        a, b = socketpair()  # b is never read
        cycle = CycleEnd(a, lambda doc: None, lambda why: None)
        cycle.start()
        for n in range(20000):  # some 100 MB of snapshots, every call returns at once
            cycle.send_snapshot({**SNAP, "n": n})
        # What waits: the kernel's buffers (bounded) and one snapshot; every older one is dropped, counted.
        assert cycle.backlog_bytes <= len(_frame({**SNAP, "n": 19999})) + 64 * 1024
        assert cycle.snapshots_sent + cycle.snapshots_dropped + (1 if cycle._snapshot_waiting else 0) == 20000
        assert cycle.snapshots_dropped >= 20000 - (4 * SOCKET_BUFFER_BYTES) // 5000
        # Answers have a bounded outbox too: past it they are dropped (the dispatch side times out).
        sent = sum(cycle.send({"t": "res", "id": i, "code": "Good", "pad": "y" * 1000}) for i in range(5000))
        assert sent < 5000 and cycle.frames_dropped == 5000 - sent
        assert cycle.backlog_bytes <= cycle.max_outbox_bytes + 64 * 1024
        cycle.close()
        b.close()

    asyncio.run(main())


def test_the_cycle_handles_a_bounded_number_of_frames_per_cycle():
    async def main():
        a, b = socketpair()
        handled: list[dict] = []
        cycle = CycleEnd(a, handled.append, lambda why: None, frames_per_window=10)
        cycle.start()
        b.setblocking(True)
        for i in range(100):
            b.sendall(_frame({"t": "audit", "i": i}))
        assert await settle(lambda: len(handled) >= 10)
        for _ in range(500):  # however long the loop runs, the budget is spent until the next cycle
            await asyncio.sleep(0)
        assert len(handled) == 10 and cycle.reads_paused >= 1
        for window in range(2, 6):
            cycle.new_window()
            assert await settle(lambda w=window: len(handled) >= 10 * w)
            for _ in range(200):
                await asyncio.sleep(0)
            assert len(handled) == 10 * window
        assert [d["i"] for d in handled] == list(range(50))  # in order, none lost
        cycle.close()
        b.close()

    asyncio.run(main())


def test_a_frame_too_long_or_not_json_closes_the_channel():
    async def main():
        for bad in (struct.pack(">I", MAX_FRAME_IN_CYCLE + 1) + b"x" * 100, _frame({"no": "kind"}),
                    struct.pack(">I", 5) + b"\xff\xfe{]x"):
            a, b = socketpair()
            closed: list[str] = []
            handled: list[dict] = []
            cycle = CycleEnd(a, handled.append, closed.append)
            cycle.start()
            b.sendall(bad)
            assert await settle(lambda c=closed: bool(c))
            assert "protocol error" in closed[0] and not handled and cycle.closed
            b.close()

        # EOF (the dispatch process died) is reported once.
        a, b = socketpair()
        closed = []
        cycle = CycleEnd(a, lambda doc: None, closed.append)
        cycle.start()
        b.close()
        assert await settle(lambda: bool(closed))
        assert closed == ["end of file"]

    asyncio.run(main())


def test_peer_requests_are_bounded_and_time_out():
    async def main():
        a, b = socketpair()
        peer = await PeerEnd.from_socket(b, max_in_flight=2)
        # Nobody answers on the other end (a is never read): the third request is refused at once.
        waiting = [asyncio.create_task(peer.request({"op": "x"}, 30.0)) for _ in range(2)]
        await settle(lambda: peer.in_flight == 2)
        third = await peer.request({"op": "x"}, 30.0)
        assert third["code"] == "BadTooManyOperations" and third["local"]
        a.close()  # the cycle process is gone: every waiting request is answered, none hangs
        reader = asyncio.create_task(_drain(peer, []))
        results = await asyncio.gather(*waiting)
        assert {r["code"] for r in results} == {"BadCommunicationError"}
        reader.cancel()
        gone = await peer.request({"op": "x"}, 30.0)
        assert gone["code"] == "BadCommunicationError"
        await peer.close()

    asyncio.run(main())


def test_socketpair_buffers_are_bounded():
    a, b = socketpair()
    try:
        # The kernel doubles the value it is given; either way it is bounded, not the default megabytes.
        assert a.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF) <= 2 * SOCKET_BUFFER_BYTES
    finally:
        a.close()
        b.close()
