"""Fault injection: an admin channel beside the PLC map, and the ``oilpipe plant-fault`` command.

The plant process listens on a second loopback port (default 5021) for JSON
lines, one request per line, one JSON answer per line::

    {"cmd": "sensor_fault", "tag": "flow_m3_s", "fault": "freeze", "duration_s": 60}
    {"cmd": "sensor_fault", "tag": "nps2_suction_pressure_bar", "fault": "bias", "magnitude": -1.5}
    {"cmd": "no_answer", "duration_s": 5}          # Modbus stops answering (wall seconds)
    {"cmd": "latency", "latency_s": 0.2, "duration_s": 30}
    {"cmd": "station_trip", "station": "NPS2"}
    {"cmd": "local_stop", "station": "NPS2"}       # the operator at the station stops it (latched)
    {"cmd": "local_release", "station": "NPS2"}    # ... and releases it: it starts on the next run command
    {"cmd": "viscosity", "m2_s": 5.5e-6}           # overrides the scenario's schedule
    {"cmd": "clear"}                               # every fault and the viscosity override
    {"cmd": "status"}                              # time, faults, refused writes by reason, last events

Answers are ``{"ok": true, ...}`` or ``{"ok": false, "error": "..."}``.
Sensor faults start at the current simulation time and last ``duration_s``
of simulation time (None: until cleared); they act from the next published
cycle. The communication faults act at once, in wall-clock seconds.

``oilpipe plant-fault`` (this module's :func:`main`) sends one request::

    oilpipe plant-fault sensor flow_m3_s freeze --duration 60
    oilpipe plant-fault no-answer --duration 5
    oilpipe plant-fault local-stop NPS2
    oilpipe plant-fault local-release NPS2
    oilpipe plant-fault status
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import socket
import sys
from collections.abc import Awaitable, Callable
from typing import Annotated, Any, Literal

from pydantic import Field, TypeAdapter, ValidationError

from oilline.config import Frozen, format_validation_error
from oilline.scenarios import FAULT_KINDS

__all__ = [
    "DEFAULT_ADMIN_PORT",
    "SensorFaultRequest",
    "NoAnswerRequest",
    "LatencyRequest",
    "StationTripRequest",
    "LocalStopRequest",
    "LocalReleaseRequest",
    "ViscosityRequest",
    "ClearRequest",
    "StatusRequest",
    "AdminRequest",
    "parse_request",
    "AdminServer",
    "admin_request",
    "add_arguments",
    "run",
    "main",
]

DEFAULT_ADMIN_PORT = 5021
log = logging.getLogger("plant_sim.admin")


class SensorFaultRequest(Frozen):
    cmd: Literal["sensor_fault"]
    tag: str = Field(min_length=1)
    fault: Literal["freeze", "bias", "drift", "spike", "nan", "dropout", "out_of_range"]
    magnitude: float = Field(0.0, description="bias/spike offset, drift rate per second, in the tag's unit")
    duration_s: float | None = Field(None, gt=0.0, description="simulation seconds; None: until cleared")


class NoAnswerRequest(Frozen):
    cmd: Literal["no_answer"]
    duration_s: float | None = Field(None, gt=0.0, le=3600.0, description="wall seconds; None: until cleared")


class LatencyRequest(Frozen):
    cmd: Literal["latency"]
    latency_s: float = Field(ge=0.0, le=60.0, description="added to every Modbus answer [s]")
    duration_s: float | None = Field(None, gt=0.0, le=3600.0, description="wall seconds; None: until cleared")


class StationTripRequest(Frozen):
    cmd: Literal["station_trip"]
    station: str = Field(min_length=1)


class LocalStopRequest(Frozen):
    """The operator at the station stops it locally: latched until a local release."""

    cmd: Literal["local_stop"]
    station: str = Field(min_length=1)


class LocalReleaseRequest(Frozen):
    cmd: Literal["local_release"]
    station: str = Field(min_length=1)


class ViscosityRequest(Frozen):
    cmd: Literal["viscosity"]
    m2_s: float = Field(gt=1e-7, le=1e-2)


class ClearRequest(Frozen):
    cmd: Literal["clear"]


class StatusRequest(Frozen):
    cmd: Literal["status"]


AdminRequest = Annotated[
    SensorFaultRequest
    | NoAnswerRequest
    | LatencyRequest
    | StationTripRequest
    | LocalStopRequest
    | LocalReleaseRequest
    | ViscosityRequest
    | ClearRequest
    | StatusRequest,
    Field(discriminator="cmd"),
]
_ADAPTER: TypeAdapter = TypeAdapter(AdminRequest)


def parse_request(data: Any) -> AdminRequest:
    """Validate one admin request; raises ``ValueError`` with a readable message."""
    try:
        return _ADAPTER.validate_python(data)
    except ValidationError as exc:
        raise ValueError(format_validation_error("admin request", exc)) from None


Handler = Callable[[AdminRequest], Awaitable[dict[str, Any]]]


class AdminServer:
    """JSON-lines server on loopback; each request goes to ``handler``."""

    def __init__(self, handler: Handler, host: str = "127.0.0.1", port: int = DEFAULT_ADMIN_PORT):
        self.handler = handler
        self.host = host
        self.port = port
        self._server: asyncio.AbstractServer | None = None

    async def start(self) -> tuple[str, int]:
        self._server = await asyncio.start_server(self._client, self.host, self.port)
        self.host, self.port = self._server.sockets[0].getsockname()[:2]
        log.info("admin channel on %s:%d", self.host, self.port)
        return self.host, self.port

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while line := await reader.readline():
                answer = await self._answer(line)
                writer.write((json.dumps(answer) + "\n").encode())
                await writer.drain()
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            writer.close()

    async def _answer(self, line: bytes) -> dict[str, Any]:
        try:
            request = parse_request(json.loads(line))
        except (ValueError, json.JSONDecodeError) as exc:
            return {"ok": False, "error": str(exc)}
        try:
            result = await self.handler(request)
        except ValueError as exc:
            return {"ok": False, "error": str(exc)}
        log.info("admin: %s", request.model_dump())
        return {"ok": True, **result}


def admin_request(payload: dict[str, Any], host: str = "127.0.0.1", port: int = DEFAULT_ADMIN_PORT,
                  timeout_s: float = 5.0) -> dict[str, Any]:
    """Send one request to a running plant's admin channel (blocking); its answer."""
    with socket.create_connection((host, port), timeout=timeout_s) as sock:
        sock.sendall((json.dumps(payload) + "\n").encode())
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = sock.recv(65536)
            if not chunk:
                raise ConnectionError("admin channel closed before answering")
            buf += chunk
    return json.loads(buf)


# ---------------------------------------------------------------- oilpipe plant-fault


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``oilpipe plant-fault``."""
    parser.add_argument("--admin", default=f"127.0.0.1:{DEFAULT_ADMIN_PORT}", metavar="HOST:PORT",
                        help="the plant's admin channel (default %(default)s)")
    sub = parser.add_subparsers(dest="fault_cmd", required=True)
    p = sub.add_parser("sensor", help="sensor fault on one measurement tag")
    p.add_argument("tag")
    p.add_argument("fault", choices=FAULT_KINDS)
    p.add_argument("--magnitude", type=float, default=0.0, help="bias/spike offset, drift per second (tag unit)")
    p.add_argument("--duration", type=float, default=None, help="simulation seconds (default: until cleared)")
    p = sub.add_parser("no-answer", help="Modbus stops answering")
    p.add_argument("--duration", type=float, default=None, help="wall seconds (default: until cleared)")
    p = sub.add_parser("latency", help="delay every Modbus answer")
    p.add_argument("latency_s", type=float)
    p.add_argument("--duration", type=float, default=None, help="wall seconds (default: until cleared)")
    p = sub.add_parser("trip", help="trip a station (latched until its trip-reset coil)")
    p.add_argument("station")
    p = sub.add_parser("local-stop", help="stop a station locally (latched; run commands refused until released)")
    p.add_argument("station")
    p = sub.add_parser("local-release", help="release a local stop (the station starts on the next run command)")
    p.add_argument("station")
    p = sub.add_parser("viscosity", help="set the oil viscosity, overriding the scenario [m2/s]")
    p.add_argument("m2_s", type=float)
    sub.add_parser("clear", help="clear every injected fault and the viscosity override")
    sub.add_parser("status", help="show the plant's time, active faults, refused writes and last events")


def _payload(args: argparse.Namespace) -> dict[str, Any]:
    c = args.fault_cmd
    if c == "sensor":
        return {"cmd": "sensor_fault", "tag": args.tag, "fault": args.fault, "magnitude": args.magnitude,
                "duration_s": args.duration}
    if c == "no-answer":
        return {"cmd": "no_answer", "duration_s": args.duration}
    if c == "latency":
        return {"cmd": "latency", "latency_s": args.latency_s, "duration_s": args.duration}
    if c == "trip":
        return {"cmd": "station_trip", "station": args.station}
    if c in ("local-stop", "local-release"):
        return {"cmd": c.replace("-", "_"), "station": args.station}
    if c == "viscosity":
        return {"cmd": "viscosity", "m2_s": args.m2_s}
    return {"cmd": c}


def run(args: argparse.Namespace) -> int:
    host, _, port = args.admin.rpartition(":")
    try:
        answer = admin_request(_payload(args), host or "127.0.0.1", int(port))
    except (OSError, ValueError) as exc:
        print(f"plant-fault: cannot reach the plant's admin channel at {args.admin}: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(answer, indent=2))
    return 0 if answer.get("ok") else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="oilpipe plant-fault", description="Inject a fault into a running plant.")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
