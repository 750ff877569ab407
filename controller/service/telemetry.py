"""Structured JSON logs, the service's metrics and the telemetry HTTP server.

- :class:`JsonFormatter`: one JSON object per log line (``ts``, ``level``,
  ``logger``, ``msg`` and any ``extra=`` fields).
- :class:`ServiceMetrics`: the figures the cycle updates, in the cycle
  process: counters, gauges and histograms with cumulative buckets
  (:class:`Histogram`). :meth:`ServiceMetrics.to_doc` is what crosses the
  channel in every snapshot; nothing is lost when a snapshot is dropped,
  since every figure in it is cumulative or the latest value.
- :class:`MetricsView`: in the dispatch process, the latest snapshot as a
  ``prometheus_client`` collector (the exposition format is
  ``prometheus_client``'s), with the cycle process's ``process_*`` metrics
  (read from ``/proc/<pid>`` of the cycle process), the dispatch process's
  own (``oilpipe_dispatch_process_*``), ``oilpipe_build_info`` and the
  process values (flow, setpoint, pressures, speeds, mode, alarms, station
  states). Every metric is listed in ``docs/controller-service.md``.
- :class:`TelemetryServer`: a small HTTP/1.1 server on
  ``asyncio.start_server`` in the dispatch process, bounded
  (:class:`HttpLimits`: connections, request size, a whole-request
  deadline), answering ``GET /metrics``, ``GET /healthz`` (liveness: the
  cycle process ended a cycle recently) and ``GET /readyz`` (readiness:
  plant link up, the last cycle healthy and nothing degraded: the
  historian and the warm-restart state can be written, the dispatch server
  runs when enabled; the body's ``degraded`` names what is not).
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import json
import logging
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from controller.modes import Mode

__all__ = [
    "JsonFormatter",
    "configure_logging",
    "resident_memory_bytes",
    "Histogram",
    "ServiceMetrics",
    "MetricsView",
    "HttpLimits",
    "TelemetryServer",
    "CYCLE_BUCKETS_S",
    "JITTER_BUCKETS_S",
    "package_version",
]

log = logging.getLogger("controller.service.telemetry")

_RESERVED = set(logging.LogRecord("x", 0, "x", 0, "x", None, None).__dict__) | {"message", "asctime"}

CYCLE_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)
"""Upper bounds of the cycle and compute duration buckets. [s]"""
JITTER_BUCKETS_S = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0)
"""Upper bounds of the cycle start jitter buckets (5 ms, the aim for p99, is one). [s]"""
STATION_STATES = ("running", "local_mode", "tripped", "cutback_active", "stopped_locally")


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        doc = {
            "ts": round(record.created, 6),
            "level": record.levelname,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for k, v in record.__dict__.items():
            if k not in _RESERVED and not k.startswith("_"):
                doc[k] = v
        if record.exc_info:
            doc["exc"] = self.formatException(record.exc_info)
        return json.dumps(doc, default=str)


def configure_logging(fmt: str, level: str) -> None:
    handler = logging.StreamHandler()
    handler.setFormatter(
        JsonFormatter() if fmt == "json" else logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s")
    )
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)
    # The tag interface logs link state changes once; the libraries would log every failed poll.
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    logging.getLogger("asyncua").setLevel(logging.ERROR)


def resident_memory_bytes(pid: int | str = "self") -> int:
    """Resident set size of a process (Linux ``/proc/<pid>/statm``). [bytes]"""
    try:
        with open(f"/proc/{pid}/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def package_version() -> str:
    """The installed version of the ``oilpipe`` distribution (package metadata)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("oilpipe")
    except PackageNotFoundError:
        return "0+unknown"


class Histogram:
    """Counts per bucket (not yet cumulative), their sum and count: a Prometheus histogram's data."""

    def __init__(self, bounds: tuple[float, ...]):
        self.bounds = bounds
        self.counts = [0] * (len(bounds) + 1)  # the last one: above every bound (+Inf)
        self.sum = 0.0
        self.count = 0

    def observe(self, v: float) -> None:
        if v != v:  # NaN
            return
        self.counts[bisect.bisect_left(self.bounds, v)] += 1
        self.sum += v
        self.count += 1

    def to_doc(self) -> dict[str, Any]:
        return {"bounds": list(self.bounds), "counts": list(self.counts), "sum": self.sum, "count": self.count}


@dataclass
class ServiceMetrics:
    """The cycle process's figures; the cycle writes them, :meth:`to_doc` sends them with every snapshot."""

    cycles: int = 0
    overruns: int = 0
    unhealthy_cycles: int = 0
    fallback_entries: int = 0
    writes_skipped: int = 0
    mode: str = str(Mode.STOPPED)
    fallback_kind: str = ""
    link_up: bool = False
    healthy: bool = False
    last_cycle_end: float = 0.0
    """``time.monotonic()`` at the end of the last cycle (the same clock in every process of the machine)."""
    last_cycle_s: float = 0.0
    last_compute_s: float = 0.0
    last_start_lag_s: float = 0.0
    historian_rows: int = 0
    historian_ok: bool = True
    """The historian wrote the last cycle and has no backlog (True when there is no historian)."""
    historian_backlog: int = 0
    historian_write_errors: int = 0
    historian_dropped_rows: int = 0
    state_ok: bool = True
    """The last warm-restart state save succeeded (True when the state is disabled)."""
    state_save_errors: int = 0
    link_failures: dict[str, int] = field(default_factory=dict)
    stage_seconds: dict[str, float] = field(default_factory=dict)
    stage_over_budget: dict[str, int] = field(default_factory=dict)
    cycle_hist: Histogram = field(default_factory=lambda: Histogram(CYCLE_BUCKETS_S))
    compute_hist: Histogram = field(default_factory=lambda: Histogram(CYCLE_BUCKETS_S))
    jitter_hist: Histogram = field(default_factory=lambda: Histogram(JITTER_BUCKETS_S))
    started: float = field(default_factory=time.monotonic)

    def observe(self, cycle_s: float, compute_s: float, start_lag_s: float) -> None:
        self.cycle_hist.observe(cycle_s)
        self.compute_hist.observe(compute_s)
        self.jitter_hist.observe(start_lag_s)
        self.last_cycle_s, self.last_compute_s, self.last_start_lag_s = cycle_s, compute_s, start_lag_s

    def degraded(self) -> list[str]:
        """What the service cannot do now although it controls: ``historian``, ``state``."""
        return [name for name, ok in (("historian", self.historian_ok), ("state", self.state_ok)) if not ok]

    def to_doc(self) -> dict[str, Any]:
        return {
            "cycles": self.cycles, "overruns": self.overruns, "unhealthy_cycles": self.unhealthy_cycles,
            "fallback_entries": self.fallback_entries, "writes_skipped": self.writes_skipped,
            "mode": self.mode, "fallback_kind": self.fallback_kind, "link_up": self.link_up,
            "healthy": self.healthy, "last_cycle_end": self.last_cycle_end or self.started,
            "last_cycle_s": self.last_cycle_s, "last_compute_s": self.last_compute_s,
            "last_start_lag_s": self.last_start_lag_s, "historian_rows": self.historian_rows,
            "historian_ok": self.historian_ok, "historian_backlog": self.historian_backlog,
            "historian_write_errors": self.historian_write_errors,
            "historian_dropped_rows": self.historian_dropped_rows, "state_ok": self.state_ok,
            "state_save_errors": self.state_save_errors, "link_failures": dict(self.link_failures),
            "stage_seconds": dict(self.stage_seconds), "stage_over_budget": dict(self.stage_over_budget),
            "hist": {"cycle": self.cycle_hist.to_doc(), "compute": self.compute_hist.to_doc(),
                     "start_jitter": self.jitter_hist.to_doc()},
            "degraded": self.degraded(),
        }

    def render(self) -> str:
        """The Prometheus text exposition of these figures alone (no snapshot, no process metrics)."""
        view = MetricsView(process_metrics=False)
        view.update({"metrics": self.to_doc()})
        return view.render()


# ---------------------------------------------------------------------------- the dispatch process's side

_EMPTY: dict[str, Any] = {}


def _EMPTY_METRICS() -> dict[str, Any]:  # noqa: N802
    if not _EMPTY:
        _EMPTY.update(ServiceMetrics().to_doc())
    return _EMPTY



def _hist_family(name: str, doc: str, h: dict[str, Any]):
    from prometheus_client.core import HistogramMetricFamily

    cum, buckets = 0, []
    for bound, n in zip(list(h["bounds"]) + [float("inf")], h["counts"], strict=True):
        cum += n
        buckets.append(("+Inf" if bound == float("inf") else repr(float(bound)), cum))
    return HistogramMetricFamily(name, doc, buckets=buckets, sum_value=float(h["sum"]))


class MetricsView:
    """The latest snapshot of the cycle process, as a ``prometheus_client`` collector.

    ``update(snapshot)`` keeps the newest document; ``collect()`` turns it
    into metric families when Prometheus scrapes. ``local`` gives the
    dispatch process's own counters (connections, logins, refusals) as
    ``{name: (kind, help, {labels-tuple: value})}``.
    """

    def __init__(self, process_metrics: bool = True, local: Callable[[], dict] | None = None):
        from prometheus_client import CollectorRegistry, ProcessCollector

        self.snapshot: dict[str, Any] = {}
        self.received_mono = 0.0
        self.started = time.monotonic()
        self.local = local
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(self)
        if process_metrics:
            # The cycle process's own figures (resident memory, CPU, open files), read from its /proc entry.
            ProcessCollector(pid=lambda: self.snapshot.get("pid") or "self", registry=self.registry)
            ProcessCollector(namespace="oilpipe_dispatch", registry=self.registry)

    def update(self, snapshot: dict[str, Any]) -> None:
        self.snapshot = snapshot
        self.received_mono = time.monotonic()

    def render(self) -> str:
        from prometheus_client import generate_latest

        return generate_latest(self.registry).decode("utf-8")

    # The collector protocol of prometheus_client.
    def collect(self) -> Iterable[Any]:
        from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, InfoMetricFamily

        snap = self.snapshot
        # Before the first snapshot every figure is there, at zero (a scraper or a probe never misses one).
        m: dict[str, Any] = snap.get("metrics") or _EMPTY_METRICS()
        p = "oilpipe_controller_"

        def counter(name: str, help_text: str, value: float | None = None, labels: list[str] | None = None,
                    samples: Iterable[tuple[list[str], float]] = ()):
            fam = CounterMetricFamily(name, help_text, value=value, labels=labels)
            for lv, v in samples:
                fam.add_metric(lv, float(v))
            return fam

        def gauge(name: str, help_text: str, value: float | None = None, labels: list[str] | None = None,
                  samples: Iterable[tuple[list[str], float]] = ()):
            fam = GaugeMetricFamily(name, help_text, value=value, labels=labels)
            for lv, v in samples:
                fam.add_metric(lv, float(v))
            return fam

        yield InfoMetricFamily("oilpipe_build", "Version of the oilpipe package (package metadata).",
                               value={"version": snap.get("version") or package_version(),
                                      "controller": str(snap.get("controller", ""))})
        yield counter(p + "cycles", "Control cycles run.", m["cycles"])
        yield counter(p + "overruns", "Cycles that started more than 10 % of the period after their deadline.",
                      m["overruns"])
        yield counter(p + "unhealthy_cycles", "Cycles without heartbeat (link, compute or write failure).",
                      m["unhealthy_cycles"])
        yield counter(p + "fallback", "Entries into the Fallback mode.", m["fallback_entries"])
        yield counter(p + "writes_skipped", "Cycles whose commands were not written.", m["writes_skipped"])
        yield gauge(p + "mode", "Operation mode (1 for the current one).", labels=["mode"],
                    samples=[([str(md)], 1.0 if str(md) == m["mode"] else 0.0) for md in Mode])
        yield gauge(p + "fallback_active", "1 while in Fallback; label kind pid|hold (none outside Fallback).",
                    labels=["kind"], samples=[([m["fallback_kind"] or "none"],
                                               1.0 if m["mode"] == str(Mode.FALLBACK) else 0.0)])
        yield gauge(p + "link_up", "1 while the plant answers.", float(m["link_up"]))
        yield gauge(p + "healthy", "1 when the last cycle was healthy (heartbeat written).", float(m["healthy"]))
        yield counter(p + "link_failures", "Failed plant requests by category.", labels=["category"],
                      samples=[([k], v) for k, v in sorted(m["link_failures"].items())])
        yield gauge(p + "last_cycle_duration_seconds", "Duration of the last cycle, read to record.",
                    m["last_cycle_s"])
        yield gauge(p + "last_compute_duration_seconds", "Duration of the last compute stage.",
                    m["last_compute_s"])
        yield gauge(p + "last_start_jitter_seconds", "Start of the last cycle after its deadline.",
                    m["last_start_lag_s"])
        yield gauge(p + "stage_duration_seconds", "Duration of each stage of the last cycle.", labels=["stage"],
                    samples=[([k], v) for k, v in m["stage_seconds"].items()])
        yield counter(p + "stage_over_budget", "Stages that exceeded their time budget.", labels=["stage"],
                      samples=[([k], v) for k, v in sorted(m["stage_over_budget"].items())])
        hist = m["hist"]
        yield _hist_family(p + "cycle_duration_seconds", "Cycle duration, read to record.", hist["cycle"])
        yield _hist_family(p + "compute_duration_seconds", "Compute stage duration.", hist["compute"])
        yield _hist_family(p + "start_jitter_seconds", "Cycle start after its deadline.", hist["start_jitter"])
        yield counter(p + "historian_rows", "Cycle rows committed by this process.", m["historian_rows"])
        yield gauge(p + "historian_ok", "1 while the historian writes every cycle (no backlog).",
                    float(m["historian_ok"]))
        yield gauge(p + "historian_backlog_rows", "Cycle rows waiting in memory for the historian.",
                    m["historian_backlog"])
        yield counter(p + "historian_write_errors", "Failed historian write attempts.",
                      m["historian_write_errors"])
        yield counter(p + "historian_dropped_rows",
                      "Cycle rows dropped from a full backlog (recorded as gap events).",
                      m["historian_dropped_rows"])
        yield gauge(p + "state_ok", "1 while the warm-restart state is saved.", float(m["state_ok"]))
        yield counter(p + "state_save_errors", "Failed warm-restart state saves.", m["state_save_errors"])
        yield from self._process_values(snap, gauge)
        yield from self._channel(snap, counter, gauge)
        if self.local is not None:
            for name, (kind, help_text, samples) in self.local().items():
                labels = sorted({k for key in samples for k, _ in key}) if samples else []
                make = counter if kind == "counter" else gauge
                fam_samples = [([dict(key).get(lb, "") for lb in labels], v) for key, v in samples.items()]
                if labels:
                    yield make(name, help_text, labels=labels, samples=fam_samples)
                else:
                    yield make(name, help_text, float(next(iter(samples.values()), 0.0)))

    @staticmethod
    def _process_values(snap: dict[str, Any], gauge) -> Iterable[Any]:
        res = snap.get("res")
        if not res:
            return
        pv = res["pv"]
        stations = snap.get("stations") or []
        pa = 1e5  # bar -> Pa
        yield gauge("oilpipe_pipeline_flow_cubic_meters_per_second", "Validated flow at the meter.", pv["flow"])
        yield gauge("oilpipe_pipeline_flow_setpoint_cubic_meters_per_second",
                    "The operator's flow setpoint (the target the active setpoint ramps to).",
                    snap.get("setpoint_target") if snap.get("setpoint_target") is not None else res["setpoint"])
        yield gauge("oilpipe_pipeline_flow_setpoint_active_cubic_meters_per_second",
                    "The setpoint in use this cycle.", res["setpoint"])
        per = [(s, k) for k, s in enumerate(stations)]
        yield gauge("oilpipe_station_speed_command_ratio", "Speed command sent to the drive (1 = rated).",
                    labels=["station"], samples=[([s], res["speeds"][k]) for s, k in per])
        yield gauge("oilpipe_station_speed_ratio", "Speed fed back by the drive (1 = rated).",
                    labels=["station"], samples=[([s], pv["speeds"][k]) for s, k in per if pv["speeds"][k] is not None])
        yield gauge("oilpipe_station_suction_pressure_pascals", "Suction pressure (absolute).", labels=["station"],
                    samples=[([s], pv["suction"][k] * pa) for s, k in per if pv["suction"][k] is not None])
        yield gauge("oilpipe_station_discharge_pressure_pascals", "Discharge pressure (absolute).",
                    labels=["station"],
                    samples=[([s], pv["discharge"][k] * pa) for s, k in per if pv["discharge"][k] is not None])
        states = snap.get("station_states") or {}
        yield gauge("oilpipe_station_state", "Station state bits from its PLC (1 when set).",
                    labels=["station", "state"],
                    samples=[([s, st], float(bool(states.get(s, {}).get(st, False))))
                             for s, _ in per for st in STATION_STATES])
        alarms = snap.get("alarms") or {}
        yield gauge("oilpipe_dispatch_alarm_active", "1 while the dispatch alarm is active.", labels=["alarm"],
                    samples=[([n], float(a["active"])) for n, a in sorted(alarms.items())])
        yield gauge("oilpipe_dispatch_alarms_unacknowledged", "Dispatch alarms waiting for an acknowledgement.",
                    float(sum(1 for a in alarms.values() if not a["acked"])))
        yield gauge("oilpipe_controller_service_alarms_active",
                    "Service alarms active (plant link, local mode, historian, compute, dispatch process, ...).",
                    float(len(snap.get("service_alarms") or [])))

    @staticmethod
    def _channel(snap: dict[str, Any], counter, gauge) -> Iterable[Any]:
        ch = snap.get("channel")
        if not ch:
            return
        yield counter("oilpipe_channel_snapshots_sent", "Snapshots sent by the cycle process to the dispatch process.",
                      ch["snapshots_sent"])
        yield counter("oilpipe_channel_snapshots_dropped",
                      "Snapshots the cycle process replaced with a newer one before the dispatch process read them.",
                      ch["snapshots_dropped"])
        yield counter("oilpipe_channel_frames_dropped", "Answers dropped by the cycle process (outbox full).",
                      ch["frames_dropped"])
        yield counter("oilpipe_channel_commands", "Operator commands answered by the cycle process, by result.",
                      labels=["result"], samples=[([k], v) for k, v in sorted(ch["commands"].items())])
        yield counter("oilpipe_channel_frames_refused",
                      "Frames from the dispatch process beyond the cycle process's per-cycle budget (not handled).",
                      ch["over_budget"])
        yield counter("oilpipe_dispatch_restarts", "Restarts of the dispatch process by the service.",
                      ch["restarts"])


# ---------------------------------------------------------------------------- the HTTP server


@dataclass(frozen=True)
class HttpLimits:
    max_connections: int = 32
    """Connections served at once; one more is answered 503 and closed."""
    max_request_bytes: int = 8192
    """Request line and headers together; more is 431 and closed. [bytes]"""
    request_timeout_s: float = 5.0
    """The whole request (line and headers) must arrive within this. [s]"""
    write_timeout_s: float = 5.0
    """The whole answer must be taken within this. [s]"""


_REASONS = {200: "OK", 400: "Bad Request", 404: "Not Found", 405: "Method Not Allowed", 408: "Request Timeout",
            413: "Payload Too Large", 431: "Request Header Fields Too Large", 503: "Service Unavailable"}


class TelemetryServer:
    """``/metrics``, ``/healthz``, ``/readyz`` over a minimal, bounded HTTP server (dispatch process)."""

    def __init__(self, view: MetricsView, live_within_s: Callable[[], float], host: str, port: int,
                 limits: HttpLimits | None = None, dispatch_state: Callable[[], str] | None = None):
        self.view = view
        self.live_within_s = live_within_s
        self.host = host
        self.port = port
        self.limits = limits or HttpLimits()
        self.dispatch_state = dispatch_state or (lambda: "disabled")
        self.started = time.monotonic()
        self._server: asyncio.AbstractServer | None = None
        self.active = 0
        self.refused: dict[str, int] = {}

    async def start(self) -> tuple[str, int]:
        self._server = await asyncio.start_server(self._client, self.host, self.port,
                                                  limit=self.limits.max_request_bytes + 2)
        self.host, self.port = self._server.sockets[0].getsockname()[:2]
        log.info("metrics and health on http://%s:%d/metrics", self.host, self.port)
        return self.host, self.port

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 2.0)
            self._server = None

    def _refuse(self, reason: str) -> None:
        self.refused[reason] = self.refused.get(reason, 0) + 1

    def _health(self) -> tuple[int, dict]:
        m = self.view.snapshot.get("metrics") or {}
        now = time.monotonic()
        since = now - (m.get("last_cycle_end") or self.started)
        live = since <= self.live_within_s()
        body = {"live": live, "seconds_since_cycle": round(since, 3), "cycles": m.get("cycles", 0),
                "mode": m.get("mode", str(Mode.STOPPED))}
        return (200 if live else 503), body

    def _ready(self) -> tuple[int, dict]:
        code, body = self._health()
        m = self.view.snapshot.get("metrics") or {}
        degraded = list(m.get("degraded", []))
        if self.dispatch_state() not in ("disabled", "up"):
            degraded.append("dispatch")
        link_up, healthy = bool(m.get("link_up")), bool(m.get("healthy"))
        ready = code == 200 and link_up and healthy and not degraded
        body.update(ready=ready, link_up=link_up, healthy=healthy, degraded=degraded)
        return (200 if ready else 503), body

    async def _read_request(self, reader: asyncio.StreamReader) -> tuple[str, str] | int:
        """``(method, path)`` or an HTTP status to answer (400, 413, 431)."""
        head = await reader.readuntil(b"\r\n\r\n")
        if len(head) > self.limits.max_request_bytes:
            return 431
        lines = head.decode("latin-1").split("\r\n")
        parts = lines[0].split()
        if len(parts) != 3 or not parts[2].startswith("HTTP/1."):
            return 400
        for line in lines[1:]:
            name, _, value = line.partition(":")
            if name.strip().lower() == "content-length" and value.strip() not in ("", "0"):
                return 413
            if name.strip().lower() == "transfer-encoding":
                return 413
        return parts[0], parts[1].split("?", 1)[0]

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        lim = self.limits
        if self.active >= lim.max_connections:
            self._refuse("connections")
            writer.write(b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
            writer.close()
            return
        self.active += 1
        try:
            try:
                req = await asyncio.wait_for(self._read_request(reader), lim.request_timeout_s)
            except TimeoutError:
                self._refuse("timeout")
                req = 408
            except asyncio.LimitOverrunError:
                self._refuse("too_large")
                req = 431
            except asyncio.IncompleteReadError:
                return
            if isinstance(req, int):
                if req != 408:
                    self._refuse({400: "malformed", 413: "body", 431: "too_large"}.get(req, "malformed"))
                status, ctype, payload, method = req, "text/plain", f"{_REASONS[req].lower()}\n".encode(), "GET"
            else:
                method, path = req
                if method not in ("GET", "HEAD"):
                    status, ctype, payload = 405, "text/plain", b"method not allowed\n"
                elif path == "/metrics":
                    from prometheus_client import CONTENT_TYPE_LATEST

                    status, ctype, payload = 200, CONTENT_TYPE_LATEST, self.view.render().encode()
                elif path in ("/healthz", "/health", "/livez"):
                    status, body = self._health()
                    ctype, payload = "application/json", json.dumps(body).encode()
                elif path == "/readyz":
                    status, body = self._ready()
                    ctype, payload = "application/json", json.dumps(body).encode()
                else:
                    status, ctype, payload = 404, "text/plain", b"not found\n"
            head = (f"HTTP/1.1 {status} {_REASONS[status]}\r\nContent-Type: {ctype}\r\n"
                    f"Content-Length: {len(payload)}\r\nConnection: close\r\n\r\n").encode()
            writer.write(head + (payload if method == "GET" else b""))
            try:
                await asyncio.wait_for(writer.drain(), lim.write_timeout_s)
            except TimeoutError:
                self._refuse("write_timeout")
                writer.transport.abort()
        except (ConnectionError, OSError):
            pass
        finally:
            self.active -= 1
            with contextlib.suppress(Exception):
                writer.close()

    def local_metrics(self) -> dict[str, tuple[str, str, dict]]:
        return {
            "oilpipe_telemetry_connections": ("gauge", "Telemetry HTTP connections open now.",
                                              {(): float(self.active)}),
            "oilpipe_telemetry_refused": ("counter", "Telemetry HTTP requests refused, by reason.",
                                          {(("reason", k),): float(v) for k, v in sorted(self.refused.items())}),
        }
