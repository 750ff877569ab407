"""``oilpipe plant``: the plant model behind station PLCs on Modbus TCP (and OPC UA).

Two layers:

- :class:`PlantCore` (synchronous, no I/O): the plant model, the field
  sensors, the station PLCs and the scenario's plant-side events. One
  ``step(commands)`` per control cycle returns everything to publish.
- :class:`PlantProcess` (asyncio): the Modbus and OPC UA servers, the admin
  channel, and the clock. In real time the plant steps on absolute
  monotonic deadlines; in lockstep a client's step request drives it. Either
  way the model step runs in a one-thread executor, off the event loop, so a
  slow step never holds up a Modbus answer.

Lockstep handshake (deterministic HIL): read ``step_ack`` (input register);
write the cycle's commands and ``step_request = step_ack + 1 (mod 65536)``
(holding registers, one write may carry both); the plant takes the commands
present at that moment, advances exactly one cycle, publishes the new values
with ``step_ack`` and ``sim_time_s`` in the same update, and only then answers
the write. A client may equally poll ``step_ack``. Rewriting the current
``step_ack`` is a no-op; any other value is refused with exception 3.

Who may write (both faces, :class:`plant_sim.guard.WriteGuard`): the allowed
writers (``[plc] allowed_writers``, ``--allow-writer``), the active controller
(the connection that last wrote an accepted heartbeat) and no stale frame (a
heartbeat not newer than the last accepted one). Refusals, active-controller
changes, local stop and release, local mode, pressure overrides, cut-backs and
trips go to the event log (``--event-log FILE``, :mod:`plant_sim.eventlog`).

Modbus/TCP Security (``--tls-cert``, ``--tls-key``, ``--tls-ca``, optionally
``--tls-allowed-client CN`` and ``--tls-allowed-role ROLE``): the Modbus face
speaks TLS >= 1.2 and requires a client certificate signed by the CA; plain
Modbus TCP is refused (:mod:`plant_sim.modbus_server`, docs/plant-simulator.md).

Run it::

    python -m plant_sim.process --scenario paper --lockstep --port 5020
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import signal
import sys
import time
from collections import deque
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

from pydantic import ValidationError

from oilline.config import (
    ConfigError,
    PlantConfig,
    format_validation_error,
    load_plant_config,
    one_line,
)
from oilline.hydraulics.line import Line
from oilline.hydraulics.steady import steady_point_for_flow
from oilline.scenarios import (
    LocalStopEvent,
    PlantFaultEvent,
    Scenario,
    SensorFaultEvent,
    StationTripEvent,
    ViscosityStep,
    load_scenario,
    scenario_plant_config,
)
from oilline.signals import measurement_names
from oilline.tagcodec import TagCodec, float32_to_registers, next_counter, registers_to_float32
from oilline.tags import TagTable, load_tag_table, station_tag
from plant_sim.admin import (
    DEFAULT_ADMIN_PORT,
    AdminRequest,
    AdminServer,
    ClearRequest,
    LatencyRequest,
    LocalReleaseRequest,
    LocalStopRequest,
    NoAnswerRequest,
    SensorFaultRequest,
    StationTripRequest,
    StatusRequest,
    ViscosityRequest,
)
from plant_sim.eventlog import EventLog
from plant_sim.guard import WriteGuard
from plant_sim.modbus_server import (
    CommandRefused,
    CommFaults,
    ModbusPlcServer,
    TlsConfigError,
    TlsServerConfig,
)
from plant_sim.model import PlantOutputs
from plant_sim.plants import make_plant
from plant_sim.plc import (
    PlcConfig,
    StationCommand,
    StationPlcs,
    StationStatus,
    SupervisorCommands,
    TripCause,
    load_plc_config,
    station_inputs,
    step_with_plcs,
)
from plant_sim.sensors import ActiveFault, Sensors, true_signals

__all__ = [
    "STATION_COMMANDS",
    "STATION_STATES",
    "STATION_STATUS",
    "check_tag_table",
    "StepResult",
    "PlantCore",
    "ProcessOptions",
    "PlantProcess",
    "add_arguments",
    "tls_options",
    "run",
    "main",
]

log = logging.getLogger("plant_sim.process")

STATION_COMMANDS = ("run", "trip_reset", "speed_setpoint", "mode_request")
STATION_STATES = ("running", "tripped", "local_mode", "cutback_active", "stopped_locally")
STATION_STATUS = ("status_word", "trip_cause", "speed_target")
GLOBAL_TAGS = ("heartbeat", "step_request", "step_ack", "sim_time_s", "overrun_count", "lockstep_mode")
MODE_REMOTE = 1
MODE_LOCAL = 0


def _f32(x: float) -> float:
    """``x`` as the float32 a register carries."""
    return registers_to_float32(float32_to_registers(x))


def check_tag_table(table: TagTable, plant: PlantConfig, source: str = "tag table") -> None:
    """The table must carry exactly the plant's measurements and every PLC tag; raises ConfigError."""
    problems = []
    want = measurement_names(plant.pipeline)
    have = [t.name for t in table.measurements]
    if missing := [n for n in want if n not in have]:
        problems.append(f"measurements missing for this pipeline: {missing}")
    if extra := [n for n in have if n not in want]:
        problems.append(f"measurements the pipeline does not have: {extra}")
    needed = list(GLOBAL_TAGS)
    for s in plant.pipeline.stations:
        needed += [station_tag(s.name, r) for r in STATION_COMMANDS + STATION_STATES + STATION_STATUS]
    if missing := [n for n in needed if n not in table.by_name]:
        problems.append(f"PLC tags missing: {missing}")
    for s in plant.pipeline.stations:
        sp = table.by_name.get(station_tag(s.name, "speed_setpoint"))
        if sp is not None and sp.range is not None and sp.range[1] > s.speed_max:
            problems.append(f"{sp.name}.range upper end {sp.range[1]} exceeds {s.name}.speed_max = {s.speed_max}")
    if problems:
        raise ConfigError(f"{source}: does not fit the plant\n" + "\n".join(f"  - {p}" for p in problems))


@dataclass(frozen=True)
class StepResult:
    """What one cycle publishes."""

    step: int
    time_s: float
    input_image: list[int]
    """The whole input-register block."""
    discrete: list[bool]
    """The whole discrete-input block."""
    write_backs: dict[str, object]
    """Command tags the PLC changed (run coil cleared on a trip, ...)."""
    plant_faults: tuple[PlantFaultEvent, ...]
    """Scenario communication faults that start now."""
    plc_events: tuple[dict[str, Any], ...] = ()
    """State changes of the station PLCs in this cycle (for the event log)."""
    watchdog_expired: bool = False
    """The stations' heartbeat watchdog has expired (the active controller is cleared)."""


class PlantCore:
    """Plant model, sensors, station PLCs and scenario events; one step per control cycle. No I/O.

    Mutations from other threads (the admin channel) go through
    :meth:`submit` and take effect at the start of the next step.
    """

    def __init__(
        self,
        config: PlantConfig,
        scenario: Scenario,
        plc: PlcConfig,
        table: TagTable,
        cycle_s: float | None = None,
        lockstep: bool = False,
    ):
        check_tag_table(table, config)
        self.config = config
        self.scenario = scenario
        self.table = table
        self.codec = TagCodec(table)
        self.cycle_s = float(cycle_s if cycle_s is not None else scenario.cycle_s)
        if not self.cycle_s > 0.0:
            raise ConfigError(f"cycle_s = {self.cycle_s}: must be positive")
        self.lockstep = lockstep
        stations = config.pipeline.stations
        self.station_names = [s.name for s in stations]
        nu0 = scenario.viscosity_at(0.0)
        n_st = len(stations)
        if scenario.start_from_rest:
            flow0, speeds0, running0 = 0.0, (0.0,) * n_st, (False,) * n_st
        else:
            point = steady_point_for_flow(Line.from_config(config), scenario.setpoint_at(0.0), nu0)
            flow0, speeds0, running0 = point.flow_m3_s, tuple(point.speeds), (True,) * n_st
        # The model evaluates its first outputs with the config's viscosity: start it with the scenario's.
        cfg0 = config.model_copy(update={"pipeline": config.pipeline.model_copy(update={"viscosity_m2_s": nu0})})
        self.plant = make_plant(cfg0, flow_m3_s=flow0, speeds=speeds0)
        self.names = measurement_names(config.pipeline)
        faults = [ActiveFault(e) for e in scenario.events if isinstance(e, SensorFaultEvent)]
        try:
            self.sensors = Sensors(noise=scenario.noise, names=self.names, faults=faults)
        except ValueError as exc:
            raise ConfigError(f"scenario {scenario.name}: {exc}") from None
        for e in scenario.events:
            if isinstance(e, StationTripEvent | LocalStopEvent) and e.station not in self.station_names:
                raise ConfigError(f"scenario {scenario.name}: {e.kind} of unknown station {e.station!r}")
        # (t_s, order, what, event): trips, local stops and releases, plant faults, in time order
        timeline: list[tuple[float, int, str, Any]] = []
        for i, e in enumerate(scenario.events):
            if isinstance(e, StationTripEvent):
                timeline.append((e.t_s, i, "trip", e))
            elif isinstance(e, PlantFaultEvent):
                timeline.append((e.t_s, i, "plant_fault", e))
            elif isinstance(e, LocalStopEvent):
                timeline.append((e.t_s, i, "local_stop", e))
                if e.end_s is not None:
                    timeline.append((e.end_s, i, "local_release", e))
        self._events = sorted(timeline, key=lambda it: (it[0], it[1]))
        self.plcs = StationPlcs(plc, config, running0, speeds0)
        self.initial_commands: dict[str, object] = {"heartbeat": 0, "step_request": 0}
        for s, r, n in zip(stations, running0, speeds0, strict=True):
            self.initial_commands |= {
                station_tag(s.name, "run"): r,
                station_tag(s.name, "trip_reset"): False,
                station_tag(s.name, "speed_setpoint"): _f32(n),
                station_tag(s.name, "mode_request"): MODE_REMOTE if plc.start_mode == "remote" else MODE_LOCAL,
            }
        self.step_count = 0
        self.viscosity_override: float | None = None
        self._pending: deque[Callable[[], None]] = deque()
        self._image: list[int] | None = None
        self._di_layout = self._discrete_layout()
        self.initial = self._result(0, ())

    # ---------------------------------------------------------------- state
    @property
    def time_s(self) -> float:
        return self.plant.outputs.time_s

    @property
    def outputs(self) -> PlantOutputs:
        return self.plant.outputs

    def viscosity_at(self, t_s: float) -> float:
        return self.viscosity_override if self.viscosity_override is not None else self.scenario.viscosity_at(t_s)

    def submit(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` at the start of the next step, in the stepping thread."""
        self._pending.append(fn)

    def station_index(self, name: str) -> int:
        try:
            return self.station_names.index(name)
        except ValueError:
            raise ValueError(f"unknown station {name!r}; stations are {self.station_names}") from None

    def describe_faults(self) -> list[dict[str, Any]]:
        return [f.event.model_dump() for f in list(self.sensors.faults)]

    # ---------------------------------------------------------------- the cycle
    def _supervisor(self, commands: Mapping[str, object]) -> SupervisorCommands:
        return SupervisorCommands(
            heartbeat=int(commands["heartbeat"]),  # type: ignore[call-overload]
            stations=tuple(
                StationCommand(
                    run=bool(commands[station_tag(n, "run")]),
                    trip_reset=bool(commands[station_tag(n, "trip_reset")]),
                    speed_setpoint=float(commands[station_tag(n, "speed_setpoint")]),  # type: ignore[arg-type]
                    remote_requested=commands[station_tag(n, "mode_request")] == MODE_REMOTE,
                )
                for n in self.station_names
            ),
        )

    def step(self, commands: Mapping[str, object], overruns: int = 0, wall_s: float | None = None) -> StepResult:
        """Advance one cycle with the supervisor's ``commands`` (tag name -> engineering value).

        ``wall_s``: the monotonic wall clock of a plant on its own clock, for the station watchdog's
        wall-time floor (``[plc] watchdog_min_s``); None in lockstep (the watchdog counts cycles).
        """
        while self._pending:
            self._pending.popleft()()
        dt = self.cycle_s
        out = step_with_plcs(self.plant, self.plcs, self._supervisor(commands), dt, self.viscosity_at(self.time_s),
                             wall_s)
        self.step_count += 1
        fired = self._fire_events(out.time_s)
        self.plcs.scan_interlocks(out.time_s, dt, station_inputs(out))
        return self._result(overruns, fired)

    def _fire_events(self, t_s: float) -> tuple[PlantFaultEvent, ...]:
        fired: list[PlantFaultEvent] = []
        while self._events and self._events[0][0] <= t_s + 1e-9:
            _, _, what, e = self._events.pop(0)
            if what == "trip":
                self.plcs.trip(self.station_index(e.station), TripCause.EXTERNAL, t_s)
                log.info("scenario: %s tripped at %.1f s", e.station, t_s)
            elif what == "local_stop":
                self.plcs.local_stop(self.station_index(e.station), t_s, source="scenario")
                log.info("scenario: %s stopped locally at %.1f s", e.station, t_s)
            elif what == "local_release":
                self.plcs.local_release(self.station_index(e.station), t_s, source="scenario")
                log.info("scenario: %s released locally at %.1f s", e.station, t_s)
            else:
                fired.append(e)
        return tuple(fired)

    def _discrete_layout(self) -> list[tuple[int, int | None, str]]:
        """(offset, station index or None, attribute) for each discrete input."""
        start, _ = self.codec.block("discrete_input")
        layout = []
        for t in self.table.in_table("discrete_input"):
            station, attr = None, t.name
            for k, n in enumerate(self.station_names):
                prefix = station_tag(n, "")
                if t.name.startswith(prefix) and t.name[len(prefix):] in STATION_STATES:
                    station, attr = k, t.name[len(prefix):]
            layout.append((t.address - start, station, attr))
        return layout

    def _result(self, overruns: int, fired: tuple[PlantFaultEvent, ...]) -> StepResult:
        out = self.plant.outputs
        readings = self.sensors.read(true_signals(out, self.config.pipeline), out.time_s)
        states = self.plcs.status()
        status: dict[str, float | int] = {
            "step_ack": self.step_count & 0xFFFF,
            "sim_time_s": round(out.time_s, 3),
            "overrun_count": min(overruns, 0xFFFF),
        }
        for n, st in zip(self.station_names, states, strict=True):
            word_tag = self.table.tag(station_tag(n, "status_word"))
            status[word_tag.name] = sum(1 << i for i, b in enumerate(word_tag.bits) if getattr(st, b))
            status[station_tag(n, "trip_cause")] = int(st.trip_cause)
            status[station_tag(n, "speed_target")] = st.speed_target
        image = self.codec.encode_input_image(readings, status, previous=self._image)
        self._image = image
        _, n_di = self.codec.block("discrete_input")
        discrete = [False] * n_di
        for off, k, attr in self._di_layout:
            discrete[off] = self.lockstep if k is None and attr == "lockstep_mode" else bool(
                k is not None and getattr(states[k], attr)
            )
        write_backs: dict[str, object] = {}
        for wb in self.plcs.take_write_backs():
            name = self.station_names[wb.station]
            if wb.field == "remote_request":
                write_backs[station_tag(name, "mode_request")] = MODE_LOCAL
            else:
                write_backs[station_tag(name, wb.field)] = wb.value
        events = tuple(
            {"t_s": ev.t_s, "kind": ev.kind, "station": self.station_names[ev.station], "detail": ev.detail}
            for ev in self.plcs.take_events()
        )
        return StepResult(self.step_count, out.time_s, image, discrete, write_backs, fired, events,
                          self.plcs.watchdog_expired)

    # ---------------------------------------------------------------- fault injection (via submit)
    def add_sensor_fault(self, tag: str, fault: str, magnitude: float, duration_s: float | None) -> None:
        if tag not in self.names:
            raise ValueError(f"unknown measurement {tag!r}; measurements are {self.names}")

        def apply() -> None:
            t = self.time_s
            end = None if duration_s is None else t + duration_s
            self.sensors.add_fault(SensorFaultEvent(t_s=t, end_s=end, tag=tag, fault=fault, magnitude=magnitude))

        self.submit(apply)

    def trip_station(self, name: str) -> None:
        k = self.station_index(name)
        self.submit(lambda: self.plcs.trip(k, TripCause.EXTERNAL, self.time_s))

    def local_stop(self, name: str, source: str = "admin") -> None:
        """The operator at station ``name`` stops it (latched until :meth:`local_release`)."""
        k = self.station_index(name)
        self.submit(lambda: self.plcs.local_stop(k, self.time_s, source=source))

    def local_release(self, name: str, source: str = "admin") -> None:
        k = self.station_index(name)
        self.submit(lambda: self.plcs.local_release(k, self.time_s, source=source))

    def set_viscosity_override(self, m2_s: float | None) -> None:
        def apply() -> None:
            self.viscosity_override = m2_s

        self.submit(apply)

    def clear_faults(self) -> None:
        def apply() -> None:
            self.sensors.clear_faults()
            self.viscosity_override = None

        self.submit(apply)


# ---------------------------------------------------------------- the process


@dataclass(frozen=True)
class ProcessOptions:
    host: str = "127.0.0.1"
    port: int = 5020
    admin_port: int = DEFAULT_ADMIN_PORT
    opcua: bool = False
    opcua_endpoint: str | None = None
    time_scale: float = 1.0
    lockstep: bool = False
    step_delay_s: float = 0.0
    """Extra wall time per model step (a slow model), to show that answers do not wait for it."""
    max_lag_cycles: int = 10
    """Real time: when this far behind, skip ahead instead of catching up."""
    truth_log: str | None = None
    """JSON-lines file of the true plant state after every step (analysis of HIL runs, never control)."""
    event_log: str | None = None
    """JSON-lines file of the plant's events (refused writes, active controller, overrides, trips, ...)."""
    allowed_writers: tuple[str, ...] | None = None
    """Addresses or CIDR networks allowed to write; None: the PLC config's ``allowed_writers``."""
    tls: TlsServerConfig | None = None
    """Modbus/TCP Security on the Modbus face (TLS, client certificates); None: plain Modbus TCP."""


class PlantProcess:
    """Servers, admin channel and clock around a :class:`PlantCore`."""

    def __init__(self, core: PlantCore, options: ProcessOptions):
        if not options.time_scale > 0.0:
            raise ConfigError(f"time_scale = {options.time_scale}: must be positive")
        self.core = core
        self.options = options
        self.codec = core.codec
        self.commands: dict[str, object] = dict(core.initial_commands)
        self.faults = CommFaults()
        self.sim_time_s = core.time_s
        self.events = EventLog(options.event_log, lambda: self.sim_time_s)
        allowed = options.allowed_writers if options.allowed_writers else core.plcs.plc.allowed_writers
        self.guard = WriteGuard(allowed, self.events)
        self.modbus = ModbusPlcServer(self.codec, self._on_commands, self.commands, self.faults, self.guard,
                                      options.host, options.port, options.tls)
        self.opcua = None
        if options.opcua:
            from plant_sim.opcua_server import OpcuaPlcServer  # asyncua is heavy: only when asked

            self.opcua = OpcuaPlcServer(self.codec, self._on_commands, self.commands, self.guard,
                                        options.opcua_endpoint)
        self.admin = AdminServer(self._on_admin, "127.0.0.1", options.admin_port)
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="plant-step")
        self._step_lock = asyncio.Lock()
        self._pending_step: tuple[int, asyncio.Task] | None = None
        self._ack = core.step_count & 0xFFFF
        self.overruns = 0
        self.skipped_cycles = 0
        self._clock: asyncio.Task | None = None
        self._truth = open(options.truth_log, "w", buffering=1 << 16) if options.truth_log else None  # noqa: SIM115
        self._write_truth()

    def _write_truth(self) -> None:
        if self._truth is not None:
            self._truth.write(json.dumps(truth_record(self.core.outputs, self.core.plcs.status())) + "\n")

    # ---------------------------------------------------------------- life cycle
    async def start(self) -> dict[str, Any]:
        """Listen on every channel, publish the initial values, start the clock; the ready record."""
        host, port = await self.modbus.start()
        info: dict[str, Any] = {"event": "ready", "modbus": {"host": host, "port": port}}
        if self.options.tls is not None:
            tls = self.options.tls
            info["modbus"]["tls"] = {"client_certificates": "required", "ca": tls.ca,
                                     "allowed_clients": list(tls.allowed_clients),
                                     "allowed_roles": list(tls.allowed_roles)}
        if self.opcua is not None:
            info["opcua"] = await self.opcua.start()
        ahost, aport = await self.admin.start()
        info["admin"] = {"host": ahost, "port": aport}
        await self._publish(self.core.initial)
        info |= {"lockstep": self.options.lockstep, "cycle_s": self.core.cycle_s,
                 "time_scale": self.options.time_scale, "plant_model": self.core.config.plant_model,
                 "scenario": self.core.scenario.name, "seed": self.core.scenario.noise.seed,
                 "allowed_writers": list(self.guard.allowed_writers)}
        if not self.options.lockstep:
            self._clock = asyncio.create_task(self._real_time())
        return info

    async def stop(self) -> None:
        if self._clock is not None:
            self._clock.cancel()
            try:
                await self._clock
            except asyncio.CancelledError:
                pass
        await self.admin.stop()
        if self.opcua is not None:
            await self.opcua.stop()
        await self.modbus.stop()
        self._executor.shutdown(wait=True)
        if self._truth is not None:
            self._truth.close()
            self._truth = None
        self.events.close()

    # ---------------------------------------------------------------- stepping
    def _step_blocking(self, commands: dict[str, object], overruns: int):
        # On its own clock the station watchdog is a timer too (max(watchdog_cycles, watchdog_min_s)).
        result = self.core.step(commands, overruns, None if self.options.lockstep else time.monotonic())
        self._write_truth()
        if self.options.step_delay_s > 0.0:
            time.sleep(self.options.step_delay_s)
        return result

    async def _do_step(self):
        async with self._step_lock:
            snapshot = dict(self.commands)
            loop = asyncio.get_running_loop()
            result = await loop.run_in_executor(self._executor, self._step_blocking, snapshot, self.overruns)
            await self._publish(result)
            # The watchdog clears the active controller, unless a newer heartbeat came in while the step ran.
            if result.watchdog_expired and self.guard.heartbeat == snapshot.get("heartbeat"):
                self.guard.clear_active("the station watchdog expired")
            return result

    async def _real_time(self) -> None:
        """Step on absolute monotonic deadlines t0 + k * period: no drift; late starts are counted."""
        period = self.core.cycle_s / self.options.time_scale
        t0 = time.monotonic()
        k = 0
        while True:
            k += 1
            deadline = t0 + k * period
            now = time.monotonic()
            if deadline > now:
                await asyncio.sleep(deadline - now)
            else:
                self.overruns += 1
                behind = int((now - deadline) / period)
                if behind >= self.options.max_lag_cycles:
                    self.skipped_cycles += behind
                    k += behind
                    log.warning("real time: %d cycles behind, skipping ahead", behind)
            try:
                await self._do_step()
            except Exception:  # a broken step must not stop the PLC answering
                log.exception("plant step failed")

    async def _publish(self, result: StepResult) -> None:
        if result.write_backs:
            self.commands.update(result.write_backs)
            await self.modbus.publish_commands(result.write_backs)
            if self.opcua is not None:
                await self.opcua.publish_commands(result.write_backs)
        await self.modbus.publish_discrete(result.discrete)
        await self.modbus.publish_inputs(result.input_image)  # step_ack and sim_time_s with the values
        if self.opcua is not None:
            ir0, _ = self.codec.block("input_register")
            di0, _ = self.codec.block("discrete_input")
            await self.opcua.publish_readings(
                self.codec.decode_registers("input_register", ir0, result.input_image),
                self.codec.decode_bits("discrete_input", di0, result.discrete),
            )
        self._ack = result.step & 0xFFFF
        self.sim_time_s = result.time_s
        for e in result.plc_events:
            self.events.record(e["kind"], station=e["station"], detail=e["detail"], t_s=e["t_s"])
            log.info("%s %s at %.1f s %s", e["station"], e["kind"], e["t_s"], e["detail"] or "")
        for ev in result.plant_faults:
            wall = None if ev.end_s is None else (ev.end_s - ev.t_s) / self.options.time_scale
            if ev.fault == "no_answer":
                self.faults.start_no_answer(wall)
            else:
                self.faults.start_latency(ev.latency_s, wall)
            log.info("scenario: plant fault %s at %.1f s for %s wall s", ev.fault, ev.t_s, wall)

    # ---------------------------------------------------------------- commands from either protocol
    def _check_step(self, value: int) -> str:
        if not self.options.lockstep:
            raise CommandRefused("step_request: the plant runs on its own clock (start it with --lockstep)")
        if self._pending_step is not None:
            if value == self._pending_step[0]:
                return "join"
            raise CommandRefused(f"step_request {value}: step {self._pending_step[0]} is still running")
        if value == self._ack:
            return "noop"
        if value == next_counter(self._ack):
            return "new"
        raise CommandRefused(
            f"step_request {value}: expected {next_counter(self._ack)} (step_ack + 1) or {self._ack} (no-op)"
        )

    async def _on_commands(self, changes: dict[str, object], source: str) -> None:
        step = changes.get("step_request")
        action = self._check_step(int(step)) if step is not None else None  # type: ignore[call-overload]
        self.commands.update(changes)
        if source == "modbus" and self.opcua is not None:
            await self.opcua.publish_commands(changes)
        elif source == "opcua":
            await self.modbus.publish_commands(changes)
        if action == "new":
            task = asyncio.ensure_future(self._do_step())
            self._pending_step = (int(step), task)  # type: ignore[call-overload]
            try:
                await asyncio.shield(task)
            finally:
                self._pending_step = None
        elif action == "join":
            await asyncio.shield(self._pending_step[1])  # type: ignore[index]

    # ---------------------------------------------------------------- admin channel
    async def _on_admin(self, req: AdminRequest) -> dict[str, Any]:
        core = self.core
        if isinstance(req, SensorFaultRequest):
            core.add_sensor_fault(req.tag, req.fault, req.magnitude, req.duration_s)
            return {"t_s": core.time_s, "applies_from_step": core.step_count + 1}
        if isinstance(req, NoAnswerRequest):
            self.faults.start_no_answer(req.duration_s)
            return {}
        if isinstance(req, LatencyRequest):
            self.faults.start_latency(req.latency_s, req.duration_s)
            return {}
        if isinstance(req, StationTripRequest):
            core.trip_station(req.station)
            return {"applies_from_step": core.step_count + 1}
        if isinstance(req, LocalStopRequest):
            core.local_stop(req.station)
            return {"applies_from_step": core.step_count + 1}
        if isinstance(req, LocalReleaseRequest):
            core.local_release(req.station)
            return {"applies_from_step": core.step_count + 1}
        if isinstance(req, ViscosityRequest):
            core.set_viscosity_override(req.m2_s)
            return {"applies_from_step": core.step_count + 1}
        if isinstance(req, ClearRequest):
            self.faults.clear()
            core.clear_faults()
            return {}
        assert isinstance(req, StatusRequest)
        return {
            "sim_time_s": self.sim_time_s,
            "step": self._ack,
            "lockstep": self.options.lockstep,
            "overruns": self.overruns,
            "skipped_cycles": self.skipped_cycles,
            "viscosity_m2_s": core.viscosity_at(self.sim_time_s),
            "sensor_faults": core.describe_faults(),
            "comm": self.faults.describe(),
            "refused_writes": self.modbus.refused_writes + (self.opcua.refused_writes if self.opcua else 0),
            "illegal_address_requests": self.modbus.illegal_address,
            **self.guard.describe(),
            "modbus_connections": len(self.modbus.connections),
            "stations": {n: {"tripped": st.tripped, "stopped_locally": st.stopped_locally,
                             "local_mode": st.local_mode, "override": st.override, "cutback_active": st.cutback_active}
                         for n, st in zip(core.station_names, core.plcs.status(), strict=True)},
            "event_counts": dict(self.events.counts),
            "events": self.events.recent(10),
        }


# ---------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``oilpipe plant``."""
    parser.add_argument("--config", default=None, help="plant config TOML (default config/pipeline.toml)")
    parser.add_argument("--tags", default=None, help="tag table TOML (default config/tags.toml)")
    parser.add_argument("--plc", default=None, help="station PLC settings TOML (default config/plc.toml)")
    parser.add_argument("--scenario", default=None, metavar="NAME|FILE",
                        help="take the plant-side parts of a scenario: viscosity, noise and seed, sensor faults, "
                             "station trips, plant faults, start from rest or steady")
    parser.add_argument("--seed", type=int, default=None, help="override the scenario's noise seed")
    parser.add_argument("--plant-model", choices=("lumped", "moc"), default=None,
                        help="override the config's plant_model")
    parser.add_argument("--host", default="127.0.0.1", help="Modbus TCP address (default %(default)s)")
    parser.add_argument("--port", type=int, default=5020, help="Modbus TCP port (default %(default)s; 0: any free)")
    parser.add_argument("--admin-port", type=int, default=DEFAULT_ADMIN_PORT,
                        help="fault-injection channel on 127.0.0.1 (default %(default)s; 0: any free)")
    parser.add_argument("--opcua", action="store_true", help="serve the same tags over OPC UA too")
    parser.add_argument("--opcua-endpoint", default=None,
                        help="OPC UA endpoint (default from the tag table, opc.tcp://127.0.0.1:4841/oilpipe/plant)")
    parser.add_argument("--time-scale", type=float, default=1.0,
                        help="real-time mode: simulated seconds per wall second (default 1)")
    parser.add_argument("--lockstep", action="store_true",
                        help="step only on the client's step requests (deterministic HIL)")
    parser.add_argument("--cycle-s", type=float, default=None, help="control cycle (default: the scenario's, 2 s)")
    parser.add_argument("--step-delay-s", type=float, default=0.0, help=argparse.SUPPRESS)
    parser.add_argument("--truth-log", default=None, metavar="FILE",
                        help="write the true plant state after every step as JSON lines (HIL analysis)")
    parser.add_argument("--event-log", default=None, metavar="FILE",
                        help="append the plant's events as JSON lines: refused writes, active-controller changes, "
                             "local stop/release, local mode, pressure overrides, cut-backs, trips")
    parser.add_argument("--allow-writer", action="append", default=None, metavar="CIDR",
                        help="IP address or CIDR network allowed to write (repeatable; replaces [plc] allowed_writers "
                             "of the PLC config, default 127.0.0.1); reads stay open")
    tls = parser.add_argument_group(
        "Modbus/TCP Security", "TLS >= 1.2 with client certificates on the Modbus face (all three files, or none)")
    tls.add_argument("--tls-cert", default=None, metavar="FILE", help="the plant's certificate (PEM)")
    tls.add_argument("--tls-key", default=None, metavar="FILE", help="its private key (PEM, unencrypted)")
    tls.add_argument("--tls-ca", default=None, metavar="FILE",
                     help="CA certificate (PEM) every client certificate must be signed by; plain TCP is refused")
    tls.add_argument("--tls-allowed-client", action="append", default=None, metavar="CN",
                     help="client certificate subject common name that may connect (repeatable; default: any the CA "
                          "signed)")
    tls.add_argument("--tls-allowed-role", action="append", default=None, metavar="ROLE",
                     help="Modbus role (certificate extension 1.3.6.1.4.1.50316.802.1) that may connect (repeatable; "
                          "default: not checked)")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))


def tls_options(args: argparse.Namespace) -> TlsServerConfig | None:
    """The ``--tls-*`` options, checked (the files load); None without them. Raises ConfigError."""
    files = {"--tls-cert": getattr(args, "tls_cert", None), "--tls-key": getattr(args, "tls_key", None),
             "--tls-ca": getattr(args, "tls_ca", None)}
    allowed_clients = tuple(getattr(args, "tls_allowed_client", None) or ())
    allowed_roles = tuple(getattr(args, "tls_allowed_role", None) or ())
    given = [k for k, v in files.items() if v]
    if not given:
        if allowed_clients or allowed_roles:
            raise ConfigError("--tls-allowed-client/--tls-allowed-role need --tls-cert, --tls-key and --tls-ca")
        return None
    if missing := [k for k, v in files.items() if not v]:
        raise ConfigError(f"Modbus/TCP Security: {', '.join(given)} given without {', '.join(missing)}")
    tls = TlsServerConfig(files["--tls-cert"], files["--tls-key"], files["--tls-ca"],  # type: ignore[arg-type]
                          allowed_clients, allowed_roles)
    try:
        tls.context()
    except TlsConfigError as exc:
        raise ConfigError(f"Modbus/TCP Security: {exc}") from None
    return tls


def _default_scenario(config: PlantConfig) -> Scenario:
    return Scenario(
        name="plant",
        description="no scenario: start from rest at the config's viscosity",
        duration_s=30 * 86400.0,
        startup_s=0.0,
        viscosity=(ViscosityStep(t_s=0.0, m2_s=config.pipeline.viscosity_m2_s),),
    )


def truth_record(out: PlantOutputs, stations: tuple[StationStatus, ...] | None = None) -> dict[str, Any]:
    """The true state the study's metrics need, one JSON object per step (and the PLCs' latches)."""
    rec = {
        "t_s": round(out.time_s, 6), "flow_m3_s": out.flow_m3_s, "head_flow_m3_s": out.head_flow_m3_s,
        "speeds": list(out.speeds),
        "running": list(out.running), "suction_bar": list(out.suction_bar), "discharge_bar": list(out.discharge_bar),
        "min_line_bar": out.min_line_bar, "max_pressure_bar": out.max_pressure_bar,
        "viscosity_m2_s": out.viscosity_m2_s,
    }
    if stations is not None:
        rec |= {"tripped": [st.tripped for st in stations], "stopped_locally": [st.stopped_locally for st in stations],
                "speed_targets": [st.speed_target for st in stations],
                "overrides": [st.override for st in stations], "cutback": [st.cutback_active for st in stations]}
    return rec


def build(args: argparse.Namespace) -> tuple[PlantCore, ProcessOptions]:
    """Load every file the options name; raises ConfigError."""
    if args.scenario:
        scenario = load_scenario(args.scenario)
        config = scenario_plant_config(scenario, args.config)  # the scenario's line, unless --config names one
    else:
        config = load_plant_config(args.config)
        scenario = _default_scenario(config)
    if args.plant_model is not None:
        config = config.model_copy(update={"plant_model": args.plant_model})
    table = load_tag_table(args.tags)
    line = args.config or scenario.plant_config or "config/pipeline.toml"
    table.require_stations([s.name for s in config.pipeline.stations], str(line))
    if args.seed is not None:
        scenario = scenario.model_copy(update={"noise": scenario.noise.model_copy(update={"seed": args.seed})})
    plc = load_plc_config(args.plc)
    if args.allow_writer:
        try:
            plc = PlcConfig.model_validate(plc.model_dump() | {"allowed_writers": tuple(args.allow_writer)})
        except ValidationError as exc:
            raise ConfigError(format_validation_error("--allow-writer", exc)) from None
    core = PlantCore(config, scenario, plc, table, args.cycle_s, lockstep=args.lockstep)
    options = ProcessOptions(
        host=args.host, port=args.port, admin_port=args.admin_port, opcua=args.opcua,
        opcua_endpoint=args.opcua_endpoint, time_scale=args.time_scale, lockstep=args.lockstep,
        step_delay_s=max(args.step_delay_s, 0.0), truth_log=args.truth_log, event_log=args.event_log,
        allowed_writers=plc.allowed_writers, tls=tls_options(args),
    )
    if not (math.isfinite(options.time_scale) and options.time_scale > 0.0):
        raise ConfigError(f"--time-scale {options.time_scale}: must be a positive number")
    return core, options


def check_listen(options: ProcessOptions) -> None:
    """Every address the plant will listen on can be bound now; raises ConfigError (one line) if not.

    pymodbus reports a port in use only as a RuntimeError without the address; this names it.
    Port 0 (any free port) is not checked.
    """
    import socket
    from urllib.parse import urlsplit

    wanted = [("Modbus", options.host, options.port), ("admin", "127.0.0.1", options.admin_port)]
    if options.opcua and options.opcua_endpoint:
        u = urlsplit(options.opcua_endpoint)
        if u.port:
            wanted.append(("OPC UA", u.hostname or "0.0.0.0", u.port))
    for what, host, port in wanted:
        if not port:
            continue
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
        except OSError as exc:
            raise ConfigError(f"plant: cannot listen on {what} {host}:{port}: {exc.strerror or exc}") from None
        family, kind, proto, _, addr = infos[0]
        with socket.socket(family, kind, proto) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as asyncio's servers do
            try:
                s.bind(addr)
            except OSError as exc:
                raise ConfigError(f"plant: cannot listen on {what} {host}:{port}: {exc.strerror or exc}") from None


async def _serve(core: PlantCore, options: ProcessOptions) -> int:
    process = PlantProcess(core, options)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        info = await process.start()
    except (OSError, RuntimeError) as exc:  # pymodbus: RuntimeError("Could not start listen ...")
        print(f"plant: cannot listen on {options.host}:{options.port} or its other ports: {exc}", file=sys.stderr)
        await process.stop()
        return 2
    print(json.dumps(info), flush=True)
    await stop.wait()
    await process.stop()
    print(json.dumps({"event": "stopped", "steps": core.step_count, "sim_time_s": core.time_s,
                      "overruns": process.overruns}), flush=True)
    return 0


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger().setLevel(args.log_level)  # also when a caller configured logging first
    logging.getLogger("pymodbus").setLevel(logging.WARNING)
    logging.getLogger("asyncua").setLevel(logging.ERROR)  # NoSecurity on loopback: its warnings are expected
    try:
        core, options = build(args)
        check_listen(options)
    except ConfigError as exc:
        print(one_line(str(exc)), file=sys.stderr)
        return 2
    return asyncio.run(_serve(core, options))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="oilpipe plant", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
