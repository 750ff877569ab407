"""The cycle process's side of the dispatch process: start it, feed it, answer it, restart it.

:class:`DispatchSupervisor` is the cycle's dispatch hook
(``ControlCycle.dispatch``) and the keeper of the dispatch process
(:mod:`controller.service.dispatch.process`):

* :meth:`start` spawns the process (``python -m
  controller.service.dispatch.process``, its stdout to /dev/null, its
  stderr the service's) with one end of a fresh channel, sends it the
  ``boot`` document and waits (at most ``dispatch.start_timeout_s``) for its
  telemetry port, which goes into the service's ``ready`` record.
* :meth:`attach` (after the take-over) gives it the operator desk; the
  process gets a ``hello`` and builds the OPC UA server.
* every cycle: :meth:`publish` (the desk's alarms, stage 5) and
  :meth:`end_of_cycle` (the snapshot, last: it carries the cycle's
  metrics). Neither waits: the channel (:class:`~controller.service.channel.CycleEnd`)
  keeps one snapshot at most and drops older ones.
* commands from the process are answered at once by the desk (a few
  microseconds each, at most ``FRAMES_PER_CYCLE`` frames a cycle); audit
  records go to the historian (at most ``AUDITS_PER_CYCLE`` a cycle, the
  rest counted in one event).
* a process that exits, breaks the protocol or sends no ``alive`` for
  ``dispatch.hang_timeout_s`` is killed (SIGKILL) and started again after a
  delay that doubles from ``dispatch.restart_min_s`` to
  ``dispatch.restart_max_s`` (reset once a process has run
  ``dispatch.stable_after_s``). Meanwhile there is no OPC UA server, so no
  operator command reaches the core; the service raises the alarm
  ``dispatch`` (log, historian event) and clears it when the server is up
  again. Control never waits for any of it.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from typing import Any

from controller.core import CycleResult
from controller.service.channel import CycleEnd, socketpair
from controller.service.config import ServiceConfig
from controller.service.dispatch.desk import OperatorDesk
from controller.service.handle import AuditRecord
from controller.service.historian import Event
from controller.service.telemetry import ServiceMetrics, package_version

__all__ = ["DispatchSupervisor", "FRAMES_PER_CYCLE", "AUDITS_PER_CYCLE"]

log = logging.getLogger("controller.service.dispatch.supervisor")

FRAMES_PER_CYCLE = 64
"""Frames from the dispatch process handled per cycle at most (commands, audits, heartbeats)."""
AUDITS_PER_CYCLE = 16
"""Audit records of the dispatch process written to the historian per cycle at most."""
OUTBOX_BYTES = 1 << 20
"""Answers and hellos waiting for the dispatch process, at most. [bytes]"""


class DispatchSupervisor:
    def __init__(self, config: ServiceConfig, metrics: ServiceMetrics, live_within_s: float, controller: str,
                 on_event: Callable[[Event], None], on_audit: Callable[[AuditRecord], None],
                 alarm: Callable[[str, bool, str], None]):
        self.config = config
        self.metrics = metrics
        self.live_within_s = live_within_s
        self.controller = controller
        self.on_event = on_event
        """An event for the historian (with the next cycle, or at once before the first)."""
        self.on_audit = on_audit
        self.alarm = alarm
        """Raise (True) or clear (False) the service alarm ``dispatch`` with a message."""
        self.desk: OperatorDesk | None = None
        self.static: dict[str, Any] | None = None
        self.popen: subprocess.Popen | None = None
        self.channel: CycleEnd | None = None
        self.telemetry: dict[str, Any] | None = None
        self.telemetry_error = ""
        self.dispatch_endpoint: str | None = None
        self.state = "stopped"
        self.restarts = 0
        self.started_mono = 0.0
        self.last_alive = 0.0
        self._delay = config.dispatch.restart_min_s
        self._up = asyncio.Event()
        self._server_decided = asyncio.Event()
        self._stopping = False
        self._watch: asyncio.Task | None = None
        self._restart_at: float | None = None
        self._audits = 0
        self._audits_dropped = 0
        self._over_budget = 0
        self._last_cycle = 0
        self.snapshots_sent = self.snapshots_dropped = self.frames_dropped = 0
        self._alarm_on = False
        self.endpoint_port_zero = False
        """The dispatch endpoint asks for any free port: a restarted process binds the one the first got."""

    @property
    def enabled(self) -> bool:
        return self.config.dispatch.enabled

    @property
    def pid(self) -> int | None:
        return self.popen.pid if self.popen is not None else None

    # ------------------------------------------------------------------ the process
    def _boot(self) -> dict[str, Any]:
        cfg = self.config
        tel = cfg.telemetry
        port = self.telemetry["port"] if self.telemetry else tel.port  # a restart keeps the bound port
        return {
            "t": "boot", "version": package_version(), "cwd": os.getcwd(), "nice": cfg.dispatch.nice,
            "log_format": tel.log_format, "log_level": tel.log_level, "live_within_s": self.live_within_s,
            "stale_after_s": max(3.0 * cfg.cycle.period_s, 1.0) if not cfg.cycle.lockstep else 3600.0,
            "telemetry": None if tel.port is None else {
                "host": tel.host, "port": port, "max_connections": tel.max_connections,
                "max_request_bytes": tel.max_request_bytes, "request_timeout_s": tel.request_timeout_s},
            "dispatch_enabled": cfg.dispatch.enabled,
            "dispatch_config": str(cfg.dispatch.config) if cfg.dispatch.config else None,
            "dispatch_endpoint": self.dispatch_endpoint or cfg.dispatch.endpoint,
            "plant_config": str(cfg.control.plant_config) if cfg.control.plant_config else None,
        }

    def _spawn(self) -> None:
        ours, theirs = socketpair()
        args = [sys.executable, "-m", "controller.service.dispatch.process", "--channel-fd", str(theirs.fileno()),
                "--parent", str(os.getpid())]
        try:
            self.popen = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                          pass_fds=(theirs.fileno(),), close_fds=True)
        finally:
            theirs.close()
        self.channel = CycleEnd(ours, self._on_frame, self._on_closed, max_outbox_bytes=OUTBOX_BYTES,
                                frames_per_window=FRAMES_PER_CYCLE)
        self.channel.start()
        self.channel.send(self._boot())
        if self.static is not None and self.enabled:
            self.channel.send({"t": "hello", "static": self.static})
        self.started_mono = self.last_alive = time.monotonic()
        self.state = "starting"
        self._up.clear()
        self.on_event(Event("dispatch", f"dispatch process started (pid {self.popen.pid})", None,
                            data={"dispatch_pid": self.popen.pid, "restarts": self.restarts}))
        log.info("dispatch process started (pid %d)", self.popen.pid)

    async def start(self) -> dict[str, Any] | None:
        """Spawn the process and wait for its telemetry port; None when there is nothing to run."""
        if self.config.telemetry.port is None and not self.enabled:
            return None
        self._spawn()
        try:
            await asyncio.wait_for(self._up.wait(), self.config.dispatch.start_timeout_s)
        except TimeoutError:
            await self._kill("no answer at start")
            raise OSError(f"the dispatch process did not start within "
                          f"{self.config.dispatch.start_timeout_s:g} s") from None
        if self.config.telemetry.port is not None and self.telemetry is None:
            err = self.telemetry_error or "telemetry did not start"
            await self.stop()
            raise OSError(err)
        self._watch = asyncio.get_running_loop().create_task(self._watchdog())
        return self.telemetry

    async def wait_server(self, timeout_s: float) -> bool:
        """At start only: wait (bounded) until the OPC UA server is up or has failed, so the operators'
        server is there from the first cycle; True when it is up. Restarts never wait."""
        if not self.enabled or self.popen is None:
            return False
        try:
            await asyncio.wait_for(self._server_decided.wait(), timeout_s)
        except TimeoutError:
            log.warning("the dispatch server is not up after %.0f s; control starts without it", timeout_s)
        return self.state == "up"

    def attach(self, desk: OperatorDesk) -> None:
        """The operator desk: the process builds the OPC UA server from its static part."""
        self.desk = desk
        self.static = desk.static()
        if self.enabled and self.channel is not None and not self.channel.closed:
            self.channel.send({"t": "hello", "static": self.static})

    async def _kill(self, why: str) -> None:
        p = self.popen
        if self.channel is not None:
            self._count_channel()
            self.channel.close()
            self.channel = None
        if p is not None and p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(signal.SIGKILL)
            await self._reap(p, 5.0)
        self.state = "stopped"
        log.info("dispatch process ended: %s", why)

    @staticmethod
    async def _reap(p: subprocess.Popen, timeout_s: float) -> int | None:
        deadline = time.monotonic() + timeout_s
        while p.poll() is None and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        return p.poll()

    def _count_channel(self) -> None:
        ch = self.channel
        if ch is not None:
            self.snapshots_sent += ch.snapshots_sent
            self.snapshots_dropped += ch.snapshots_dropped
            self.frames_dropped += ch.frames_dropped
            ch.snapshots_sent = ch.snapshots_dropped = ch.frames_dropped = 0

    def _raise(self, message: str) -> None:
        self._alarm_on = True
        self.alarm("dispatch", True, message)

    def _clear(self, message: str) -> None:
        if self._alarm_on:
            self._alarm_on = False
            self.alarm("dispatch", False, message)

    async def _watchdog(self) -> None:
        cfg = self.config.dispatch
        while not self._stopping:
            await asyncio.sleep(0.1)
            now = time.monotonic()
            p = self.popen
            if self._restart_at is not None:
                if now >= self._restart_at and not self._stopping:
                    self._restart_at = None
                    self.restarts += 1
                    self._spawn()
                continue
            why = None
            if p is not None and p.poll() is None and (self.channel is None or self.channel.closed):
                # A dying process closes its channel a moment before its exit status is there (the kernel
                # closes its files first): wait for that moment, so the alarm says why it went.
                for _ in range(10):
                    await asyncio.sleep(0.05)
                    if p.poll() is not None:
                        break
            if p is None or p.poll() is not None:
                code = p.returncode if p is not None else None
                why = (f"killed by signal {-code}" if code is not None and code < 0 else f"exited with {code}")
            elif self.channel is None or self.channel.closed:
                why = "its channel closed"
            elif now - self.last_alive > (cfg.hang_timeout_s if self.state == "up"
                                          else max(cfg.hang_timeout_s, cfg.build_timeout_s)):
                # Until its server is up the process builds the address space, which holds its event loop
                # (some 10 s on a slow machine): silence then is work, up to build_timeout_s.
                why = f"silent for {now - self.last_alive:.1f} s (hung)"
            if why is None:
                if self.state == "up" and now - self.started_mono > cfg.stable_after_s:
                    self._delay = cfg.restart_min_s
                continue
            await self._kill(why)
            delay = self._delay
            self._delay = min(self._delay * 2, cfg.restart_max_s)
            self._raise(f"dispatch process {why}: operator commands are refused until it is back "
                        f"(restart in {delay:.1f} s)")
            self._restart_at = time.monotonic() + delay

    async def stop(self) -> None:
        """Stop the process: the ``stop`` frame, then SIGTERM, then SIGKILL."""
        self._stopping = True
        if self._watch is not None:
            self._watch.cancel()
            with contextlib.suppress(BaseException):
                await self._watch
        p = self.popen
        if p is None:
            return
        if self.channel is not None and not self.channel.closed:
            self.channel.send({"t": "stop"})
        if await self._reap(p, 5.0) is None:
            with contextlib.suppress(ProcessLookupError):
                p.terminate()
            if await self._reap(p, 3.0) is None:
                with contextlib.suppress(ProcessLookupError):
                    p.kill()
                await self._reap(p, 3.0)
        if self.channel is not None:
            self._count_channel()
            self.channel.close()
            self.channel = None
        self.state = "stopped"

    # ------------------------------------------------------------------ frames from the process
    def _on_closed(self, why: str) -> None:
        log.warning("channel to the dispatch process closed: %s", why)

    def _on_frame(self, doc: dict[str, Any]) -> None:
        kind = doc.get("t")
        if kind == "alive":
            self.last_alive = time.monotonic()
        elif kind == "cmd":
            self._command(doc)
        elif kind == "audit":
            self._audit(doc)
        elif kind == "up":
            self.last_alive = time.monotonic()
            self.telemetry = doc.get("telemetry") or self.telemetry
            self.telemetry_error = str(doc.get("error") or "")
            if self.telemetry_error:
                log.error("dispatch process: %s", self.telemetry_error)
            self.state = "up" if not self.enabled else "telemetry"
            if not self.enabled:
                self._clear("dispatch process back")
            self._up.set()
        elif kind == "dispatch_up":
            self.state = "up"
            self.dispatch_endpoint = self.dispatch_endpoint or self._fixed_endpoint(str(doc.get("endpoint", "")))
            log.info("dispatch server up on %s", doc.get("endpoint"))
            self.on_event(Event("dispatch", f"dispatch server up on {doc.get('endpoint')}", None,
                                data={"dispatch": "up", "endpoint": doc.get("endpoint"), "dispatch_pid": self.pid}))
            self._clear("dispatch server up again")
            self._server_decided.set()
            self.send_idle()  # the operator state at once (the mode, the setpoint), before the next cycle
        elif kind == "dispatch_failed":
            self.state = "failed"
            self._raise(f"dispatch server did not start: {doc.get('error', '')}")
            self._server_decided.set()

    def _fixed_endpoint(self, url: str) -> str | None:
        """An endpoint asked for with port 0 is kept on the port it got (a restart binds the same)."""
        return url if self.endpoint_port_zero and url else None

    def _command(self, doc: dict[str, Any]) -> None:
        rid = doc.get("id")
        if self.desk is None:
            out = {"code": "BadInvalidState", "message": "the controller has not taken over yet"}
        else:
            try:
                out = self.desk.execute(doc)
            except Exception as exc:  # a command must never reach the cycle as an exception
                log.exception("dispatch command failed")
                out = {"code": "BadInternalError", "message": str(exc)}
        if self.channel is not None:
            self.channel.send({"t": "res", "id": rid, **out})

    def _audit(self, doc: dict[str, Any]) -> None:
        if self._audits >= AUDITS_PER_CYCLE:
            self._audits_dropped += 1
            return
        self._audits += 1
        try:
            rec = AuditRecord(float(doc.get("wall_time") or time.time()), str(doc.get("user", ""))[:64],
                              str(doc.get("action", ""))[:128], str(doc.get("value", ""))[:256],
                              bool(doc.get("accepted")), str(doc.get("detail", ""))[:512])
        except (TypeError, ValueError):
            return
        self.on_audit(rec)

    # ------------------------------------------------------------------ the cycle's hooks
    def new_window(self) -> None:
        """A cycle starts: the channel's frame budget and the audit budget are refilled."""
        if self._audits_dropped:
            self.on_event(Event("operator_write", f"{self._audits_dropped} refusals of the dispatch server "
                                "not recorded (audit budget)", None, "dispatch",
                                data={"accepted": False, "dropped": self._audits_dropped}))
            self._audits_dropped = 0
        self._audits = 0
        if self.channel is not None:
            self.channel.new_window()

    def set_plant_link(self, ok: bool) -> None:
        if self.desk is not None:
            self.desk.set_plant_link(ok)

    def set_historian_fault(self, message: str, cause: str = "") -> None:
        if self.desk is not None:
            self.desk.set_historian_fault(message, cause)

    def publish(self, result: CycleResult | None, events: list[Event]) -> None:
        if self.desk is not None and self.enabled:
            self.desk.publish(result, events)

    def snapshot(self, cycle_no: int = 0, result: CycleResult | None = None, **extra: Any) -> dict[str, Any]:
        doc: dict[str, Any] = {}
        if self.desk is not None:
            doc = self.desk.snapshot(cycle_no, result)
            if not self.enabled:
                doc.pop("alarms", None)
        ch = self.channel
        doc.update({
            "t": "snap", "pid": os.getpid(), "version": package_version(), "controller": self.controller,
            "metrics": self.metrics.to_doc(),
            "channel": {
                "snapshots_sent": self.snapshots_sent + (ch.snapshots_sent if ch else 0),
                "snapshots_dropped": self.snapshots_dropped + (ch.snapshots_dropped if ch else 0),
                "frames_dropped": self.frames_dropped + (ch.frames_dropped if ch else 0),
                "over_budget": self._over_budget + (ch.reads_paused if ch else 0),
                "commands": dict(self.desk.results) if self.desk is not None else {},
                "restarts": self.restarts,
            },
            **extra,
        })
        return doc

    def send_idle(self) -> None:
        """A snapshot between cycles (waiting for the plant, the server just up): the operator state, the
        metrics and liveness; the cycle's values come with the next cycle."""
        if self.channel is not None and not self.channel.closed:
            cycle_no = self.desk.handle.cycle_count if self.desk is not None else 0
            self.channel.send_snapshot(self.snapshot(cycle_no))

    def end_of_cycle(self, cycle_no: int, result: CycleResult | None, station_states: dict[str, dict[str, bool]],
                     service_alarms: list[str]) -> None:
        if self.channel is None or self.channel.closed:
            return
        self.channel.send_snapshot(self.snapshot(cycle_no, result, station_states=station_states,
                                                 service_alarms=service_alarms))
