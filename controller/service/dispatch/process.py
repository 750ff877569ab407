"""The dispatch process: the network surfaces of the controller service, apart from the cycle.

``oilpipe controller`` (the cycle process) starts this as
``python -m controller.service.dispatch.process --channel-fd N`` with one
end of the channel (:mod:`controller.service.channel`) and watches it
(:mod:`controller.service.dispatch.supervisor`). It runs:

* the telemetry HTTP server (``/metrics``, ``/healthz``, ``/readyz``), fed by
  the cycle process's snapshots;
* the dispatch OPC UA server (when ``[dispatch] enabled``), built from the
  cycle process's ``hello`` and fed by its snapshots; its commands go to the
  cycle process and wait for the answer.

It sends ``up`` (the telemetry port), ``dispatch_up`` / ``dispatch_failed``,
an ``alive`` heartbeat every ``ALIVE_S`` and the audit records of the
requests it refuses itself (at most ``AUDIT_PER_S`` a second; the rest are
counted in one record). It runs at a lower CPU priority than the cycle
(``[dispatch] nice``), ignores SIGINT (the service stops it), stops on
SIGTERM, on the ``stop`` frame and when the channel closes, and dies with
the cycle process (``PR_SET_PDEATHSIG``). A dispatch server that cannot
start (port taken) is retried with back-off while telemetry goes on.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import ctypes
import logging
import os
import signal
import socket
import sys
import time
from pathlib import Path
from typing import Any

from controller.service.channel import ChannelClosed, PeerEnd
from controller.service.telemetry import HttpLimits, MetricsView, TelemetryServer, configure_logging

log = logging.getLogger("controller.service.dispatch.process")

ALIVE_S = 0.5
"""Heartbeat period of the dispatch process. [s]"""
AUDIT_PER_S = 20
"""Audit records sent to the cycle process per second at most; the excess is summed in one record."""


def _die_with_parent(parent: int) -> None:
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG
    except OSError:
        pass
    if os.getppid() != parent:  # the parent went before the line above
        os._exit(0)


class DispatchProcess:
    def __init__(self, peer: PeerEnd, boot: dict[str, Any]):
        self.peer = peer
        self.boot = boot
        self.stop_requested = asyncio.Event()
        self.server: Any = None
        self.state = "disabled" if not boot.get("dispatch_enabled") else "waiting"
        self.error = ""
        self.view = MetricsView(local=self._local_metrics)
        self.telemetry: TelemetryServer | None = None
        self.last_snapshot_mono = time.monotonic()
        self._audit_window = (0.0, 0)
        self._audit_dropped = 0
        self._hello: dict[str, Any] | None = None
        self._server_task: asyncio.Task | None = None

    # ------------------------------------------------------------------ metrics of this process
    def _local_metrics(self) -> dict[str, tuple[str, str, dict]]:
        out: dict[str, tuple[str, str, dict]] = {
            "oilpipe_dispatch_up": ("gauge", "1 while the dispatch OPC UA server runs.",
                                    {(): float(self.state == "up")}),
            "oilpipe_dispatch_channel_sends_dropped": (
                "counter", "Frames the dispatch process could not queue to the cycle process.",
                {(): float(self.peer.sent_dropped)}),
            "oilpipe_dispatch_commands_waiting": ("gauge", "Commands waiting for the cycle process's answer.",
                                                  {(): float(self.peer.in_flight)}),
        }
        if self.telemetry is not None:
            out.update(self.telemetry.local_metrics())
        srv = self.server
        if srv is not None:
            st = srv.stats
            out["oilpipe_dispatch_connections_refused"] = (
                "counter", "OPC UA connections refused or closed by a limit, by reason.",
                {(("reason", k),): float(v) for k, v in sorted(st.refused.items())})
            out["oilpipe_dispatch_logins"] = ("counter", "OPC UA sign-ins by outcome.",
                                              {(("outcome", k),): float(v) for k, v in sorted(st.logins.items())})
            if srv.server is not None:
                gate = srv.server.gate
                out["oilpipe_dispatch_connections"] = ("gauge", "OPC UA connections open now.",
                                                       {(): float(gate.total)})
                out["oilpipe_dispatch_sessions"] = ("gauge", "Activated OPC UA sessions now.",
                                                    {(): float(len(srv.server.iserver.active_sessions()))})
        return out

    # ------------------------------------------------------------------ the cycle process
    async def request(self, doc: dict[str, Any]) -> dict[str, Any]:
        from controller.service.dispatch.commands import COMMAND_TIMEOUT_S

        if time.monotonic() - self.last_snapshot_mono > self.boot.get("stale_after_s", 6.0):
            return {"code": "BadCommunicationError", "message": "the controller is not cycling", "local": True}
        return await self.peer.request(doc, COMMAND_TIMEOUT_S)

    def audit(self, rec: Any) -> None:
        now = time.monotonic()
        start, n = self._audit_window
        if now - start >= 1.0:
            if self._audit_dropped:
                self.peer.send({"t": "audit", "user": "dispatch", "action": "audit", "value": "",
                                "accepted": False, "wall_time": time.time(),
                                "detail": f"{self._audit_dropped} more refusals in one second (not recorded)"})
                self._audit_dropped = 0
            start, n = now, 0
        if n >= AUDIT_PER_S:
            self._audit_dropped += 1
        else:
            self.peer.send({"t": "audit", "user": rec.user, "action": rec.action, "value": rec.value,
                            "accepted": rec.accepted, "detail": rec.detail, "wall_time": rec.wall_time})
            n += 1
        self._audit_window = (start, n)

    # ------------------------------------------------------------------ life
    async def start_telemetry(self) -> None:
        tel = self.boot.get("telemetry")
        if not tel:
            self.peer.send({"t": "up", "telemetry": None})
            return
        limits = HttpLimits(max_connections=tel["max_connections"], max_request_bytes=tel["max_request_bytes"],
                            request_timeout_s=tel["request_timeout_s"])
        live = float(self.boot.get("live_within_s", 10.0))
        self.telemetry = TelemetryServer(self.view, lambda: live, tel["host"], int(tel["port"]), limits,
                                         lambda: self.state)
        try:
            host, port = await self.telemetry.start()
        except OSError as exc:
            self.telemetry = None
            self.peer.send({"t": "up", "telemetry": None, "error": f"telemetry {tel['host']}:{tel['port']}: {exc}"})
            return
        self.peer.send({"t": "up", "telemetry": {"host": host, "port": port}})

    async def _run_server(self, hello: dict[str, Any]) -> None:
        """Start the OPC UA server; retried with back-off while it cannot (a port taken, a bad file)."""
        from controller.service.dispatch.config import load_dispatch_config
        from controller.service.dispatch.server import DispatchServer
        from oilline.config import load_plant_config

        delay = 0.5
        while not self.stop_requested.is_set():
            try:
                dcfg = load_dispatch_config(self.boot.get("dispatch_config"))
                if self.boot.get("dispatch_endpoint"):
                    dcfg = dcfg.model_validate(dcfg.model_dump() | {"endpoint": self.boot["dispatch_endpoint"]})
                plant = load_plant_config(self.boot.get("plant_config"))
                server = DispatchServer(self.request, plant, dcfg, hello["static"])
                server.add_audit_listener(self.audit)
                url = await server.start()
            except Exception as exc:  # the operators' server must never take telemetry down with it
                self.state, self.error = "failed", f"{type(exc).__name__}: {exc}"
                log.error("dispatch server did not start: %s; retrying in %.1f s", self.error, delay)
                self.peer.send({"t": "dispatch_failed", "error": self.error})
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self.stop_requested.wait(), delay)
                delay = min(delay * 2, 30.0)
                continue
            self.server, self.state = server, "up"
            self.peer.send({"t": "dispatch_up", "endpoint": url})
            if self.view.snapshot.get("alarms") is not None:
                await server.publish(self.view.snapshot)
            return

    async def _alive(self) -> None:
        stale_s = float(self.boot.get("stale_after_s", 6.0))
        while not self.stop_requested.is_set():
            self.peer.send({"t": "alive", "state": self.state})
            if self.server is not None and time.monotonic() - self.last_snapshot_mono > stale_s:
                with contextlib.suppress(Exception):
                    await self.server.mark_stale()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.stop_requested.wait(), ALIVE_S)

    async def _read(self) -> None:
        while not self.stop_requested.is_set():
            try:
                doc = await self.peer.read()
            except ChannelClosed as exc:
                log.info("channel to the cycle process closed (%s): stopping", exc)
                self.stop_requested.set()
                return
            kind = doc.get("t")
            if kind == "snap":
                self.last_snapshot_mono = time.monotonic()
                self.view.update(doc)
                if self.server is not None and doc.get("alarms") is not None:
                    try:
                        await self.server.publish(doc)
                    except Exception:
                        log.exception("dispatch publish failed")
            elif kind == "hello" and self._server_task is None and self.state != "disabled":
                self._hello = doc
                self._server_task = asyncio.create_task(self._run_server(doc))
            elif kind == "stop":
                self.stop_requested.set()

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        loop.add_signal_handler(signal.SIGTERM, self.stop_requested.set)
        await self.start_telemetry()
        tasks = [asyncio.create_task(self._read()), asyncio.create_task(self._alive())]
        await self.stop_requested.wait()
        for t in tasks:
            t.cancel()
        if self._server_task is not None:
            self._server_task.cancel()
            with contextlib.suppress(BaseException):
                await self._server_task
        if self.server is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self.server.stop(), 5.0)
        if self.telemetry is not None:
            await self.telemetry.stop()
        await self.peer.close()


async def _main(fd: int, parent: int) -> int:
    sock = socket.socket(fileno=fd)
    peer = await PeerEnd.from_socket(sock)
    try:
        boot = await asyncio.wait_for(peer.read(), 30.0)
    except (TimeoutError, ChannelClosed):
        return 2
    if boot.get("t") != "boot":
        return 2
    configure_logging(boot.get("log_format", "json"), boot.get("log_level", "INFO"))
    for h in logging.getLogger().handlers:
        h.addFilter(_ProcessTag())
    if boot.get("nice"):
        with contextlib.suppress(OSError):
            os.nice(int(boot["nice"]))
    if boot.get("cwd"):
        os.chdir(Path(boot["cwd"]))
    proc = DispatchProcess(peer, boot)
    await proc.run()
    return 0


class _ProcessTag(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        record.process_role = "dispatch"
        return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m controller.service.dispatch.process",
                                     description="the dispatch process of oilpipe controller (started by it)")
    parser.add_argument("--channel-fd", type=int, required=True)
    parser.add_argument("--parent", type=int, required=True)
    args = parser.parse_args(argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the service stops it (a terminal's ^C reaches both)
    _die_with_parent(args.parent)
    return asyncio.run(_main(args.channel_fd, args.parent))


if __name__ == "__main__":
    sys.exit(main())
