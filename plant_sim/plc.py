"""Station PLC logic: run/stop, heartbeat watchdog and local mode, interlocks, trip latch. Pure.

One :class:`StationPlcs` object holds the PLCs of all stations. Each control
cycle the plant process calls

1. :meth:`StationPlcs.scan_commands` at the start of the cycle, with the
   supervisor's commands present at that moment: run/stop, trip reset, mode
   requests and the heartbeat watchdog; it returns the speed target and
   run state of each drive for the model step;
2. :meth:`StationPlcs.scan_interlocks` after the model step, with the
   station transmitters' new values: discharge-pressure cut-back and the
   suction trip.

Write-backs (the PLC clearing a run coil on a trip, a trip-reset coil once
done, a mode request when the watchdog takes a station to local) are
collected and handed out by :meth:`StationPlcs.take_write_backs`.

Thresholds come from the plant config (``limits.pressure_max_bar``, each
station's ``suction_pressure_min_bar`` and speed range); the PLC's own
settings from :class:`PlcConfig` (``config/plc.toml``, section ``[plc]``).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field

from oilpipe.config import ConfigError, Frozen, PlantConfig, default_config_dir, load_toml_model

__all__ = [
    "PlcConfig",
    "PlcFile",
    "load_plc_config",
    "check_plc_config",
    "TripCause",
    "StationCommand",
    "SupervisorCommands",
    "StationInputs",
    "StationStatus",
    "DriveCommand",
    "WriteBack",
    "StationPlcs",
    "station_inputs",
    "step_with_plcs",
]

Speed = Annotated[float, Field(ge=0.0, le=2.0)]


class PlcConfig(Frozen):
    """Settings of the station PLCs (the same for every station unless keyed by station name)."""

    watchdog_cycles: int = Field(
        3, ge=1, le=100_000, description="local mode when the heartbeat is unchanged for this many cycles"
    )
    start_mode: Literal["remote", "local"] = Field("remote", description="mode of the stations at start")
    local_hold_s: float = Field(10.0, ge=0.0, le=3600.0, description="local mode: hold the last speed this long [s]")
    local_ramp_per_s: float = Field(
        0.005, gt=0.0, le=10.0, description="local mode: ramp of the target toward the safe speed [1/s]"
    )
    local_safe_speed: dict[str, Speed] = Field(
        default_factory=lambda: {"NPS1": 0.85, "NPS2": 0.5},
        description="local mode: safe relative speed per station name [-]",
    )
    cutback_step: float = Field(
        0.02, gt=0.0, le=1.0, description="speed limit set this far below the actual speed per cycle above P_max [-]"
    )
    cutback_release_per_cycle: float = Field(
        0.005, gt=0.0, le=1.0, description="rise of the speed limit per cycle once below P_max - hysteresis [-]"
    )
    cutback_hysteresis_bar: float = Field(0.5, ge=0.0, le=50.0, description="release below P_max minus this [bar]")
    suction_trip_delay_s: float = Field(
        4.0, ge=0.0, le=600.0, description="suction below its limit this long (while running) trips the station [s]"
    )


class PlcFile(Frozen):
    """``config/plc.toml``: the ``[plc]`` section."""

    plc: PlcConfig = PlcConfig()


def load_plc_config(path: Path | str | None = None) -> PlcConfig:
    """``config/plc.toml`` (or the given file); defaults when the default file is absent."""
    if path is None:
        candidate = default_config_dir() / "plc.toml"
        if not candidate.exists():
            return PlcConfig()
        path = candidate
    return load_toml_model(PlcFile, path).plc


def check_plc_config(plc: PlcConfig, plant: PlantConfig, source: str = "plc") -> None:
    """Cross-check the PLC settings against the plant's stations; raises :class:`ConfigError`."""
    names = [s.name for s in plant.pipeline.stations]
    keys = sorted(plc.local_safe_speed)
    if keys != sorted(names):
        raise ConfigError(
            f"{source}: invalid configuration\n  - plc.local_safe_speed: stations {keys} "
            f"do not match the pipeline's stations {names}"
        )
    for s in plant.pipeline.stations:
        v = plc.local_safe_speed[s.name]
        if not s.speed_min <= v <= s.speed_max:
            raise ConfigError(
                f"{source}: invalid configuration\n  - plc.local_safe_speed.{s.name} = {v}: "
                f"outside the station's speed range (allowed: ge {s.speed_min}, le {s.speed_max})"
            )


class TripCause(enum.IntEnum):
    """Codes of the ``<station>_trip_cause`` tags."""

    NONE = 0
    SUCTION_LOW = 1
    EXTERNAL = 2


@dataclass(frozen=True)
class StationCommand:
    """What the supervisor asks of one station this cycle (coils and holding registers)."""

    run: bool = False
    trip_reset: bool = False
    speed_setpoint: float = 0.0
    remote_requested: bool = True


@dataclass(frozen=True)
class SupervisorCommands:
    heartbeat: int
    stations: tuple[StationCommand, ...]


@dataclass(frozen=True)
class StationInputs:
    """The station's own (safety) transmitters. Pressures absolute. [bar]"""

    speed: float
    suction_bar: float
    discharge_bar: float


@dataclass(frozen=True)
class StationStatus:
    running: bool
    tripped: bool
    local_mode: bool
    cutback_active: bool
    trip_cause: TripCause
    speed_target: float
    """Speed the PLC feeds the drive. [-]"""
    run_command: bool


@dataclass(frozen=True)
class DriveCommand:
    """What the PLCs hand the model for one step."""

    speed_targets: tuple[float, ...]
    running: tuple[bool, ...]


@dataclass(frozen=True)
class WriteBack:
    """The PLC changes one of its command tags: ``field`` of station ``station``."""

    station: int
    field: Literal["run", "trip_reset", "remote_request"]
    value: bool


@dataclass
class _Station:
    running: bool
    local: bool
    speed_limit: float
    tripped: bool = False
    trip_cause: TripCause = TripCause.NONE
    cutback: bool = False
    local_since_s: float = 0.0
    local_target: float = 0.0
    suction_low_since_s: float | None = None
    speed_target: float = 0.0
    run_command: bool = False


@dataclass
class StationPlcs:
    """The PLCs of every station, with their latched state."""

    plc: PlcConfig
    plant: PlantConfig
    initial_running: tuple[bool, ...]
    initial_speeds: tuple[float, ...]
    initial_heartbeat: int = 0
    _st: list[_Station] = field(init=False)
    _hb_last: int = field(init=False, default=0)
    _hb_age: int = field(init=False, default=0)
    _write_backs: list[WriteBack] = field(init=False, default_factory=list)

    def __post_init__(self) -> None:
        check_plc_config(self.plc, self.plant)
        stations = self.plant.pipeline.stations
        if not len(self.initial_running) == len(self.initial_speeds) == len(stations):
            raise ValueError("initial_running and initial_speeds need one entry per station")
        local = self.plc.start_mode == "local"
        self._hb_last = self.initial_heartbeat
        self._st = [
            _Station(
                running=r,
                local=local,
                speed_limit=s.speed_max,
                speed_target=n,
                local_target=n,
                run_command=r,
            )
            for r, n, s in zip(self.initial_running, self.initial_speeds, stations, strict=True)
        ]

    # ---------------------------------------------------------------- state
    @property
    def heartbeat_age_cycles(self) -> int:
        """Cycles since the heartbeat last changed."""
        return self._hb_age

    def status(self) -> tuple[StationStatus, ...]:
        return tuple(
            StationStatus(
                running=s.running,
                tripped=s.tripped,
                local_mode=s.local,
                cutback_active=s.cutback,
                trip_cause=s.trip_cause,
                speed_target=s.speed_target,
                run_command=s.run_command,
            )
            for s in self._st
        )

    def take_write_backs(self) -> list[WriteBack]:
        out, self._write_backs = self._write_backs, []
        return out

    def trip(self, station: int, cause: TripCause = TripCause.EXTERNAL) -> None:
        """Latch a trip: the drive stops, the run coil is cleared, until a trip reset."""
        s = self._st[station]
        if not s.tripped:
            s.tripped = True
            s.trip_cause = cause
        s.running = False
        s.suction_low_since_s = None
        if s.run_command:
            s.run_command = False
            self._write_backs.append(WriteBack(station, "run", False))

    # ---------------------------------------------------------------- scans
    def scan_commands(
        self, t_s: float, dt_s: float, commands: SupervisorCommands, inputs: tuple[StationInputs, ...]
    ) -> DriveCommand:
        """Start of a cycle: take the supervisor's commands; the drives' targets for this step."""
        if commands.heartbeat != self._hb_last:
            self._hb_age = 0
            self._hb_last = commands.heartbeat
        else:
            self._hb_age += 1
        watchdog_expired = self._hb_age >= self.plc.watchdog_cycles
        heartbeat_alive = self._hb_age == 0
        for k, (s, cmd, inp, cfg) in enumerate(
            zip(self._st, commands.stations, inputs, self.plant.pipeline.stations, strict=True)
        ):
            if cmd.trip_reset:
                if s.tripped:
                    s.tripped = False
                    s.trip_cause = TripCause.NONE
                self._write_backs.append(WriteBack(k, "trip_reset", False))
            # Mode: remote -> local on the watchdog or when the supervisor releases the station.
            if not s.local and (watchdog_expired or not cmd.remote_requested):
                s.local = True
                s.local_since_s = t_s
                s.local_target = inp.speed
                if watchdog_expired and cmd.remote_requested:
                    self._write_backs.append(WriteBack(k, "remote_request", False))
            elif s.local and heartbeat_alive and cmd.remote_requested:
                s.local = False
            if s.tripped:
                s.running = False
                if cmd.run:  # a run command while tripped is refused: the coil is cleared
                    self._write_backs.append(WriteBack(k, "run", False))
                s.run_command = False
            elif not s.local:
                s.running = cmd.run
                s.run_command = cmd.run
            if s.local:
                if t_s - s.local_since_s >= self.plc.local_hold_s - 1e-9:
                    safe = self.plc.local_safe_speed[cfg.name]
                    step = self.plc.local_ramp_per_s * dt_s
                    s.local_target += max(-step, min(step, safe - s.local_target))
                target = s.local_target
            else:
                target = cmd.speed_setpoint
            target = min(target, s.speed_limit, cfg.speed_max)
            s.speed_target = max(target, 0.0) if s.running else 0.0
        return DriveCommand(
            speed_targets=tuple(s.speed_target for s in self._st),
            running=tuple(s.running for s in self._st),
        )

    def scan_interlocks(self, t_s: float, dt_s: float, inputs: tuple[StationInputs, ...]) -> None:
        """End of a cycle: discharge-pressure cut-back and the suction trip, on the new values."""
        p_max = self.plant.limits.pressure_max_bar
        for k, (s, inp, cfg) in enumerate(zip(self._st, inputs, self.plant.pipeline.stations, strict=True)):
            if inp.discharge_bar > p_max:
                s.cutback = True
                s.speed_limit = max(min(s.speed_limit, inp.speed - self.plc.cutback_step), 0.0)
            elif s.cutback and inp.discharge_bar < p_max - self.plc.cutback_hysteresis_bar:
                s.speed_limit = min(s.speed_limit + self.plc.cutback_release_per_cycle, cfg.speed_max)
                if s.speed_limit >= cfg.speed_max:
                    s.cutback = False
            limit = cfg.suction_pressure_min_bar
            if limit is None or not s.running or s.tripped:
                s.suction_low_since_s = None
                continue
            if inp.suction_bar < limit:
                if s.suction_low_since_s is None:
                    s.suction_low_since_s = t_s
                if t_s - s.suction_low_since_s >= self.plc.suction_trip_delay_s - 1e-9:
                    self.trip(k, TripCause.SUCTION_LOW)
            else:
                s.suction_low_since_s = None


def station_inputs(out) -> tuple[StationInputs, ...]:
    """The station transmitters the PLCs see, from a plant's outputs (``PlantOutputs``)."""
    return tuple(
        StationInputs(speed=n, suction_bar=s, discharge_bar=d)
        for n, s, d in zip(out.speeds, out.suction_bar, out.discharge_bar, strict=True)
    )


def step_with_plcs(plant, plcs: StationPlcs, commands: SupervisorCommands, dt_s: float, viscosity_m2_s: float):
    """One cycle of the station side: PLC command scan, model step, returns the new outputs.

    The same sequence for the plant process and the offline study, so the two
    cannot drift apart; call :meth:`StationPlcs.scan_interlocks` on the result
    after any events of the cycle.
    """
    t0 = plant.outputs.time_s
    drive = plcs.scan_commands(t0, dt_s, commands, station_inputs(plant.outputs))
    for k, running in enumerate(drive.running):
        plant.set_running(k, running)
    plant.set_viscosity(viscosity_m2_s)
    return plant.step(drive.speed_targets, dt_s)
