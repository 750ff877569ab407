"""Station PLC logic: run/stop, speed-command rate limit, heartbeat watchdog and local mode,
pressure overrides, interlocks, trip latch, local stop. Pure.

One :class:`StationPlcs` object holds the PLCs of all stations. Each control
cycle the plant process calls

1. :meth:`StationPlcs.scan_commands` at the start of the cycle, with the
   supervisor's commands present at that moment: run/stop, trip reset, mode
   requests and the heartbeat watchdog; it rate-limits the speed command,
   caps it with the pre-emptive pressure overrides, and returns the speed
   target and run state of each drive for the model step;
2. :meth:`StationPlcs.scan_interlocks` after the model step, with the
   station transmitters' new values: discharge-pressure cut-back (the
   reactive backstop above P_max) and the suction trip.

Write-backs (the PLC clearing a run coil on a trip or a local stop, a
trip-reset coil once done, a mode request when the watchdog takes a station
to local) are collected and handed out by :meth:`StationPlcs.take_write_backs`;
state changes worth an event-log line (override and cut-back start and end,
trips, local mode, local stop) by :meth:`StationPlcs.take_events`.

Thresholds come from the plant config (``limits.pressure_max_bar``,
``limits.station_dp_max_mpa``, each station's ``suction_pressure_min_bar``,
speed range, pump curve and position); the PLC's own settings from
:class:`PlcConfig` (``config/plc.toml``, section ``[plc]``).

Pressure overrides (each station knows only itself: its speed, suction and
discharge from its own safety transmitters, its pump curve a0, a1, the
density, its position x and the line length L). From the present state the
PLC infers the flow through its pumps,
``Q^2 = (a0 n^2 - (d - s) / (rho g)) / a1`` (clamped at 0), predicts the rise
at a candidate speed n', ``r(n') = rho g (a0 n'^2 - a1 Q^2)`` (floored at 0,
the bypass), and lets a rise change ``dr = r(n') - (d - s)`` show as the rigid
column does before the flow has moved: at the discharge with the share
(L - x) / L, at the suction as a drop with the share x / L (the head
station's suction is the supply tank: share 0). The target is capped at the
speed where the predicted discharge, dP or suction reaches its limit less
``override_margin_bar``.
"""

from __future__ import annotations

import enum
import ipaddress
import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator

from oilline.config import (
    G_M_S2,
    ConfigError,
    Frozen,
    PlantConfig,
    Station,
    default_config_dir,
    load_toml_model,
)
from oilline.hydraulics.line import Line
from oilline.hydraulics.steady import feasible_flow_range, steady_point_for_flow
from oilline.tagcodec import counter_newer

__all__ = [
    "PlcConfig",
    "PlcFile",
    "load_plc_config",
    "check_plc_config",
    "local_safe_speeds",
    "TripCause",
    "StationCommand",
    "SupervisorCommands",
    "StationInputs",
    "StationStatus",
    "DriveCommand",
    "WriteBack",
    "PlcEvent",
    "PressurePrediction",
    "OverrideCap",
    "predict_pressures",
    "override_cap",
    "StationPlcs",
    "station_inputs",
    "step_with_plcs",
]

Speed = Annotated[float, Field(ge=0.0, le=2.0)]
BAR_PA = 1e5
OverrideLimit = Literal["discharge", "dp", "suction"]


class PlcConfig(Frozen):
    """Settings of the station PLCs (the same for every station unless keyed by station name)."""

    watchdog_cycles: int = Field(
        3, ge=1, le=100_000, description="local mode when the heartbeat has not advanced for this many cycles"
    )
    watchdog_min_s: float = Field(
        0.5, ge=0.0, le=3600.0,
        description="on a clock (not in lockstep) the watchdog also waits at least this much wall time since the "
        "heartbeat last advanced: it expires after max(watchdog_cycles cycles, watchdog_min_s) [wall s]",
    )
    watchdog_armed_at_start: bool = Field(
        True, description="false: the watchdog arms at the first heartbeat seen (until then no supervisor has "
        "ever been there, and the stations keep their start mode); true: it runs from the start"
    )
    start_mode: Literal["remote", "local"] = Field("remote", description="mode of the stations at start")
    local_hold_s: float = Field(10.0, ge=0.0, le=3600.0, description="local mode: hold the last speed this long [s]")
    local_ramp_per_s: float = Field(
        0.005, gt=0.0, le=10.0, description="local mode: ramp of the target toward the safe speed [1/s]"
    )
    local_safe_speed: dict[str, Speed] = Field(
        default_factory=dict,
        description="local mode: safe relative speed per station name [-], overriding the line's "
        "(``local_safe_speed`` of each station in the plant configuration, or computed from the line)",
    )
    speed_rate_max_per_s: float = Field(
        0.0125,
        gt=0.0,
        le=10.0,
        description="remote mode: the speed target moves toward the supervisor's setpoint by at most this "
        "per second [1/s]; a stop, a trip and local mode's own ramp are not slowed by it",
    )
    pressure_overrides: bool = Field(
        True, description="pre-emptive discharge-, dP- and suction-pressure overrides (false: the cut-back alone)"
    )
    override_margin_bar: float = Field(
        0.2, ge=0.0, le=20.0, description="overrides cap the speed where a predicted pressure is its limit less this [bar]"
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
    allowed_writers: tuple[str, ...] = Field(
        ("127.0.0.1",),
        min_length=1,
        description="IP addresses or CIDR networks whose writes (Modbus, OPC UA) the PLC accepts; reads are open",
    )

    @field_validator("allowed_writers")
    @classmethod
    def _networks(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        for entry in v:
            try:
                ipaddress.ip_network(entry, strict=False)
            except ValueError:
                raise ValueError(f"{entry!r} is not an IP address or CIDR network (e.g. 10.0.0.0/8)") from None
        return v

    def writer_networks(self) -> list[ipaddress.IPv4Network | ipaddress.IPv6Network]:
        return [ipaddress.ip_network(e, strict=False) for e in self.allowed_writers]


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
    unknown = sorted(set(plc.local_safe_speed) - set(names))
    if unknown:
        raise ConfigError(
            f"{source}: invalid configuration\n  - plc.local_safe_speed: {unknown} are not stations of the "
            f"pipeline (its stations: {names})"
        )
    for s in plant.pipeline.stations:
        v = plc.local_safe_speed.get(s.name)
        if v is not None and not s.speed_min <= v <= s.speed_max:
            raise ConfigError(
                f"{source}: invalid configuration\n  - plc.local_safe_speed.{s.name} = {v}: "
                f"outside the station's speed range (allowed: ge {s.speed_min}, le {s.speed_max})"
            )
        if not 0.0 <= s.position_km < plant.pipeline.length_km:
            raise ConfigError(
                f"{source}: invalid configuration\n  - {s.name}.position_km = {s.position_km}: a station PLC "
                f"needs its station inside the line [0, {plant.pipeline.length_km}) km"
            )


def local_safe_speeds(plc: PlcConfig, plant: PlantConfig) -> tuple[float, ...]:
    """Each station's speed in local mode: the PLC's override, else the station's own setting, else the
    centre split at the middle of the line's feasible flow range at the design viscosity (every station
    running: a steady point inside every limit)."""
    stations = plant.pipeline.stations
    given = [plc.local_safe_speed.get(s.name, s.local_safe_speed) for s in stations]
    if all(v is not None for v in given):
        return tuple(float(v) for v in given)  # type: ignore[arg-type]
    line = Line.from_config(plant)
    nu = plant.pipeline.viscosity_m2_s
    lo, hi = feasible_flow_range(line, nu)
    point = steady_point_for_flow(line, 0.5 * (lo + hi), nu, "centre")
    return tuple(float(v) if v is not None else n for v, n in zip(given, point.speeds, strict=True))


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
    """A pressure override or the discharge cut-back limits the speed."""
    trip_cause: TripCause
    speed_target: float
    """Speed the PLC feeds the drive. [-]"""
    run_command: bool
    stopped_locally: bool = False
    """Stopped by the operator at the station; run commands refused until the local release."""
    override: OverrideLimit | None = None
    """The pressure override that caps the speed target now, if any."""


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


@dataclass(frozen=True)
class PlcEvent:
    """A state change of one station's PLC, for the plant's event log."""

    t_s: float
    kind: Literal[
        "override_start", "override_end", "cutback_start", "cutback_end", "trip", "trip_reset",
        "local_mode", "remote_mode", "local_stop", "local_release",
    ]
    station: int
    detail: dict[str, Any] = field(default_factory=dict)


# ---------------------------------------------------------------- pressure overrides (pure)


@dataclass(frozen=True)
class PressurePrediction:
    """What a station's PLC expects at a candidate speed, before the flow has moved. [bar]"""

    discharge_bar: float
    dp_bar: float
    suction_bar: float
    flow_m3_s: float
    """The flow inferred from the pump curve at the present state. [m^3/s]"""


@dataclass(frozen=True)
class OverrideCap:
    """Highest speed target the pressure predictions allow, and which limit sets it."""

    speed: float
    limit: OverrideLimit
    """The prediction that reaches its limit first (the dP bound always exists)."""


def _pump_state(inp: StationInputs, st: Station, rho: float) -> tuple[float, float]:
    """(rho g, Q^2) from the station's speed, suction and discharge and its pump curve."""
    rho_g = rho * G_M_S2
    a0, a1 = st.pump.a0_m, st.pump.a1_s2_m5
    head_now = (inp.discharge_bar - inp.suction_bar) * BAR_PA / rho_g
    q2 = (a0 * inp.speed * inp.speed - head_now) / a1 if a1 > 0.0 else 0.0
    return rho_g, max(q2, 0.0)


def _shares(st: Station, length_km: float) -> tuple[float, float]:
    """(discharge share (L - x) / L, suction share x / L) of a rise change, rigid column."""
    x = st.position_km / length_km
    return 1.0 - x, x


def predict_pressures(inp: StationInputs, st: Station, plant: PlantConfig, speed: float) -> PressurePrediction:
    """Discharge, dP and suction the PLC predicts for ``speed``, from its own transmitters alone.

    ``Q^2 = (a0 n^2 - (d - s) / (rho g)) / a1`` (clamped at 0); the rise at n' is
    ``rho g max(a0 n'^2 - a1 Q^2, 0)``; its change ``dr`` from the present d - s
    shows at the discharge with the share (L - x) / L and at the suction as a
    drop with the share x / L.
    """
    rho_g, q2 = _pump_state(inp, st, plant.pipeline.density_kg_m3)
    rise_new = rho_g * max(st.pump.a0_m * speed * speed - st.pump.a1_s2_m5 * q2, 0.0) / BAR_PA
    dr = rise_new - (inp.discharge_bar - inp.suction_bar)
    share_d, share_s = _shares(st, plant.pipeline.length_km)
    return PressurePrediction(
        discharge_bar=inp.discharge_bar + dr * share_d,
        dp_bar=rise_new,
        suction_bar=inp.suction_bar - dr * share_s,
        flow_m3_s=math.sqrt(q2),
    )


def override_cap(inp: StationInputs, st: Station, plant: PlantConfig, margin_bar: float) -> OverrideCap:
    """The speed at which the first predicted pressure reaches its limit less ``margin_bar``.

    Limits: discharge ``limits.pressure_max_bar``, dP ``limits.station_dp_max_mpa``,
    suction ``suction_pressure_min_bar`` (stations that have one). Each bounds the
    rise r(n'); the tightest bound gives the cap. Below a zero rise the pumps pass
    the flow through the bypass, so a bound at or below zero caps the speed at the
    one where the pumps just stop lifting this flow.
    """
    lim = plant.limits
    rho_g, q2 = _pump_state(inp, st, plant.pipeline.density_kg_m3)
    share_d, share_s = _shares(st, plant.pipeline.length_km)
    rise_now = inp.discharge_bar - inp.suction_bar
    bounds: list[tuple[float, OverrideLimit]] = [(lim.station_dp_max_mpa * 10.0 - margin_bar, "dp")]
    if share_d > 0.0:
        bounds.append((rise_now + (lim.pressure_max_bar - margin_bar - inp.discharge_bar) / share_d, "discharge"))
    if share_s > 0.0 and st.suction_pressure_min_bar is not None:
        bounds.append((rise_now + (inp.suction_bar - st.suction_pressure_min_bar - margin_bar) / share_s, "suction"))
    rise_max, which = min(bounds, key=lambda b: b[0])
    a0, a1 = st.pump.a0_m, st.pump.a1_s2_m5
    head = max(rise_max, 0.0) * BAR_PA / rho_g
    return OverrideCap(speed=math.sqrt((head + a1 * q2) / a0), limit=which)


# ---------------------------------------------------------------- the PLCs


@dataclass
class _Station:
    running: bool
    local: bool
    speed_limit: float
    tripped: bool = False
    trip_cause: TripCause = TripCause.NONE
    cutback: bool = False
    override: OverrideLimit | None = None
    stopped_locally: bool = False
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
    _hb_seen: bool = field(init=False, default=False)
    _hb_age: int = field(init=False, default=0)
    _hb_wall_s: float | None = field(init=False, default=None)
    _hb_wall_age_s: float = field(init=False, default=0.0)
    _write_backs: list[WriteBack] = field(init=False, default_factory=list)
    _events: deque[PlcEvent] = field(init=False, default_factory=lambda: deque(maxlen=1024))

    def __post_init__(self) -> None:
        check_plc_config(self.plc, self.plant)
        self._safe_speeds = local_safe_speeds(self.plc, self.plant)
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
        """Cycles since the heartbeat last advanced."""
        return self._hb_age

    @property
    def heartbeat_age_s(self) -> float:
        """Wall seconds since the heartbeat last advanced (inf on scans without a wall clock: lockstep)."""
        return self._hb_wall_age_s

    @property
    def watchdog_expired(self) -> bool:
        """The heartbeat has not advanced for ``watchdog_cycles`` scans, nor for ``watchdog_min_s`` wall seconds.

        The wall-time floor applies only to scans given a wall clock (a plant on its own clock); in
        lockstep the watchdog counts scans alone.
        """
        return self._hb_age >= self.plc.watchdog_cycles and self._hb_wall_age_s >= self.plc.watchdog_min_s - 1e-9

    def status(self) -> tuple[StationStatus, ...]:
        return tuple(
            StationStatus(
                running=s.running,
                tripped=s.tripped,
                local_mode=s.local,
                cutback_active=s.cutback or s.override is not None,
                trip_cause=s.trip_cause,
                speed_target=s.speed_target,
                run_command=s.run_command,
                stopped_locally=s.stopped_locally,
                override=s.override,
            )
            for s in self._st
        )

    def take_write_backs(self) -> list[WriteBack]:
        out, self._write_backs = self._write_backs, []
        return out

    def take_events(self) -> list[PlcEvent]:
        """State changes since the last call (at most the last 1024)."""
        out = list(self._events)
        self._events.clear()
        return out

    def _event(self, t_s: float, kind: str, station: int, **detail: Any) -> None:
        self._events.append(PlcEvent(t_s, kind, station, detail))  # type: ignore[arg-type]

    def _stop(self, k: int) -> None:
        """Stop the drive and clear its run coil (write-back)."""
        s = self._st[k]
        s.running = False
        s.suction_low_since_s = None
        if s.run_command:
            s.run_command = False
            self._write_backs.append(WriteBack(k, "run", False))

    def trip(self, station: int, cause: TripCause = TripCause.EXTERNAL, t_s: float = math.nan) -> None:
        """Latch a trip: the drive stops, the run coil is cleared, until a trip reset."""
        s = self._st[station]
        if not s.tripped:
            s.tripped = True
            s.trip_cause = cause
            self._event(t_s, "trip", station, cause=cause.name.lower())
        self._stop(station)

    def local_stop(self, station: int, t_s: float = math.nan, source: str = "") -> None:
        """The operator at the station stops it: latched until :meth:`local_release`.

        The drive stops, the PLC clears the run coil, and while latched it
        refuses a run command (clears the coil again), as on a trip.
        """
        s = self._st[station]
        if not s.stopped_locally:
            s.stopped_locally = True
            self._event(t_s, "local_stop", station, source=source)
        self._stop(station)

    def local_release(self, station: int, t_s: float = math.nan, source: str = "") -> None:
        """Clear the local-stop latch; the station starts on the next run command."""
        s = self._st[station]
        if s.stopped_locally:
            s.stopped_locally = False
            self._event(t_s, "local_release", station, source=source)

    # ---------------------------------------------------------------- scans
    def _heartbeat_advanced(self, heartbeat: int) -> bool:
        """Serial-number order: a repeated or older value counts as missing.

        Until the first new value any value other than the initial one counts
        (a supervisor may resume a counter from anywhere, e.g. after a plant restart).
        """
        if counter_newer(heartbeat, self._hb_last) or (not self._hb_seen and heartbeat != self._hb_last):
            self._hb_seen = True
            self._hb_last = heartbeat
            return True
        return False

    def scan_commands(
        self, t_s: float, dt_s: float, commands: SupervisorCommands, inputs: tuple[StationInputs, ...],
        wall_s: float | None = None,
    ) -> DriveCommand:
        """Start of a cycle: take the supervisor's commands; the drives' targets for this step.

        ``wall_s``: a monotonic wall clock at this scan (a plant on its own clock), for the watchdog's
        wall-time floor ``watchdog_min_s``; None (lockstep, the offline study): the watchdog counts scans.
        """
        if self._heartbeat_advanced(commands.heartbeat):
            self._hb_age = 0
            self._hb_wall_s = wall_s
            self._hb_wall_age_s = 0.0
        elif not self._hb_seen and not self.plc.watchdog_armed_at_start:
            pass  # not armed yet: no supervisor has been seen
        else:
            self._hb_age += 1
            if wall_s is None:
                self._hb_wall_age_s = math.inf  # no clock: the cycle count alone decides
            else:
                if self._hb_wall_s is None:  # the first scan on a clock starts the timer
                    self._hb_wall_s = wall_s
                self._hb_wall_age_s = wall_s - self._hb_wall_s
        watchdog_expired = self.watchdog_expired
        heartbeat_alive = self._hb_age == 0
        for k, (s, cmd, inp, cfg) in enumerate(
            zip(self._st, commands.stations, inputs, self.plant.pipeline.stations, strict=True)
        ):
            was_running = s.running
            if cmd.trip_reset:
                if s.tripped:
                    s.tripped = False
                    s.trip_cause = TripCause.NONE
                    self._event(t_s, "trip_reset", k)
                self._write_backs.append(WriteBack(k, "trip_reset", False))
            # Mode: remote -> local on the watchdog or when the supervisor releases the station.
            if not s.local and (watchdog_expired or not cmd.remote_requested):
                s.local = True
                s.local_since_s = t_s
                s.local_target = inp.speed
                self._event(t_s, "local_mode", k, reason="watchdog" if watchdog_expired else "released by supervisor")
                if watchdog_expired and cmd.remote_requested:
                    self._write_backs.append(WriteBack(k, "remote_request", False))
            elif s.local and heartbeat_alive and cmd.remote_requested:
                s.local = False
                self._event(t_s, "remote_mode", k)
            if s.tripped or s.stopped_locally:
                s.running = False
                if cmd.run:  # a run command while tripped or stopped locally is refused: the coil is cleared
                    self._write_backs.append(WriteBack(k, "run", False))
                s.run_command = False
            elif not s.local:
                s.running = cmd.run
                s.run_command = cmd.run
            if not s.running:
                target = 0.0  # a stop is the drive's own ramp-down, never slowed
            elif s.local:
                if t_s - s.local_since_s >= self.plc.local_hold_s - 1e-9:
                    safe = self._safe_speeds[k]
                    step = self.plc.local_ramp_per_s * dt_s
                    s.local_target += max(-step, min(step, safe - s.local_target))
                target = s.local_target
            else:
                # Rate limit: from the target fed last scan, or from the drive's speed at a start.
                base = s.speed_target if was_running else inp.speed
                step = self.plc.speed_rate_max_per_s * dt_s
                target = base + max(-step, min(step, cmd.speed_setpoint - base))
            target = max(min(target, s.speed_limit, cfg.speed_max), 0.0)
            override: OverrideLimit | None = None
            if s.running and self.plc.pressure_overrides:
                cap = override_cap(inp, cfg, self.plant, self.plc.override_margin_bar)
                if target > cap.speed:
                    target, override = cap.speed, cap.limit
            if override != s.override:
                if s.override is not None:
                    self._event(t_s, "override_end", k, limit=s.override)
                if override is not None:
                    self._event(t_s, "override_start", k, limit=override, speed_cap=round(target, 6))
                s.override = override
            s.speed_target = target if s.running else 0.0
        return DriveCommand(
            speed_targets=tuple(s.speed_target for s in self._st),
            running=tuple(s.running for s in self._st),
        )

    def scan_interlocks(self, t_s: float, dt_s: float, inputs: tuple[StationInputs, ...]) -> None:
        """End of a cycle: discharge-pressure cut-back and the suction trip, on the new values."""
        p_max = self.plant.limits.pressure_max_bar
        for k, (s, inp, cfg) in enumerate(zip(self._st, inputs, self.plant.pipeline.stations, strict=True)):
            if inp.discharge_bar > p_max:
                if not s.cutback:
                    self._event(t_s, "cutback_start", k, discharge_bar=round(inp.discharge_bar, 3))
                s.cutback = True
                s.speed_limit = max(min(s.speed_limit, inp.speed - self.plc.cutback_step), 0.0)
            elif s.cutback and inp.discharge_bar < p_max - self.plc.cutback_hysteresis_bar:
                s.speed_limit = min(s.speed_limit + self.plc.cutback_release_per_cycle, cfg.speed_max)
                if s.speed_limit >= cfg.speed_max:
                    s.cutback = False
                    self._event(t_s, "cutback_end", k)
            limit = cfg.suction_pressure_min_bar
            if limit is None or not s.running or s.tripped:
                s.suction_low_since_s = None
                continue
            if inp.suction_bar < limit:
                if s.suction_low_since_s is None:
                    s.suction_low_since_s = t_s
                if t_s - s.suction_low_since_s >= self.plc.suction_trip_delay_s - 1e-9:
                    self.trip(k, TripCause.SUCTION_LOW, t_s)
            else:
                s.suction_low_since_s = None


def station_inputs(out) -> tuple[StationInputs, ...]:
    """The station transmitters the PLCs see, from a plant's outputs (``PlantOutputs``)."""
    return tuple(
        StationInputs(speed=n, suction_bar=s, discharge_bar=d)
        for n, s, d in zip(out.speeds, out.suction_bar, out.discharge_bar, strict=True)
    )


def step_with_plcs(plant, plcs: StationPlcs, commands: SupervisorCommands, dt_s: float, viscosity_m2_s: float,
                   wall_s: float | None = None):
    """One cycle of the station side: PLC command scan, model step, returns the new outputs.

    The same sequence for the plant process and the offline study, so the two
    cannot drift apart; call :meth:`StationPlcs.scan_interlocks` on the result
    after any events of the cycle. ``wall_s``: the wall clock of a plant on its
    own clock (the watchdog's floor), None in lockstep.
    """
    t0 = plant.outputs.time_s
    drive = plcs.scan_commands(t0, dt_s, commands, station_inputs(plant.outputs), wall_s)
    for k, running in enumerate(drive.running):
        plant.set_running(k, running)
    plant.set_viscosity(viscosity_m2_s)
    return plant.step(drive.speed_targets, dt_s)
