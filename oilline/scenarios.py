"""Scenario files: what happens to the plant and the operators over one run.

A scenario is a TOML file validated by :class:`Scenario`. Built-in scenarios
live in ``config/scenarios/NAME.toml``; ``load_scenario`` takes a name or a
path. Schedules are step functions of time; events fire once at ``t_s``.

Example (``config/scenarios/paper.toml`` is the full study)::

    name = "example"
    duration_s = 600.0
    startup_s = 1800.0
    setpoint = [{ t_s = 0.0, flow_m3_s = 0.55 }]
    viscosity = [{ t_s = 0.0, m2_s = 4e-6 }, { t_s = 300.0, m2_s = 5.5e-6 }]

    [noise]
    flow_sigma_m3_s = 0.005
    seed = 1

    [[events]]
    kind = "sensor_fault"
    t_s = 120.0
    end_s = 180.0
    tag = "flow_m3_s"
    fault = "freeze"
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, model_validator

from oilline.config import (
    ConfigError,
    Frozen,
    PlantConfig,
    default_config_dir,
    load_plant_config,
    load_toml_model,
)

__all__ = [
    "SetpointStep",
    "ViscosityStep",
    "NoiseConfig",
    "SensorFaultEvent",
    "StationTripEvent",
    "LocalStopEvent",
    "ModeEvent",
    "ManualSpeedEvent",
    "LineupEvent",
    "CommandEvent",
    "PlantFaultEvent",
    "Event",
    "Scenario",
    "FAULT_KINDS",
    "builtin_scenarios",
    "load_scenario",
    "scenario_plant_config",
    "step_value",
]

FAULT_KINDS = ("freeze", "bias", "drift", "spike", "nan", "dropout", "out_of_range")


class SetpointStep(Frozen):
    t_s: float = Field(ge=0.0)
    flow_m3_s: float = Field(ge=0.0, le=5.0)


class ViscosityStep(Frozen):
    t_s: float = Field(ge=0.0)
    m2_s: float = Field(gt=1e-7, le=1e-2)


class NoiseConfig(Frozen):
    flow_sigma_m3_s: float = Field(0.005, ge=0.0, le=1.0, description="flow-meter noise, 1 sigma [m^3/s]")
    pressure_sigma_bar: float = Field(0.02, ge=0.0, le=10.0, description="pressure-transmitter noise [bar]")
    speed_sigma: float = Field(0.0, ge=0.0, le=0.1, description="speed-feedback noise [-]")
    seed: int = Field(1, ge=0, le=2**32 - 1)


class SensorFaultEvent(Frozen):
    """A sensor misbehaves between ``t_s`` and ``end_s`` (None: to the end of the run).

    ``magnitude`` is in the tag's unit: the offset for ``bias`` and ``spike``,
    the rate per second for ``drift``; ignored by the others.
    """

    kind: Literal["sensor_fault"] = "sensor_fault"
    t_s: float = Field(ge=0.0)
    end_s: float | None = Field(None, ge=0.0)
    tag: str = Field(min_length=1)
    fault: Literal["freeze", "bias", "drift", "spike", "nan", "dropout", "out_of_range"]
    magnitude: float = 0.0

    @model_validator(mode="after")
    def _order(self) -> SensorFaultEvent:
        if self.end_s is not None and self.end_s < self.t_s:
            raise ValueError(f"end_s ({self.end_s}) must not be before t_s ({self.t_s})")
        return self


class StationTripEvent(Frozen):
    kind: Literal["station_trip"] = "station_trip"
    t_s: float = Field(ge=0.0)
    station: str = Field(min_length=1)


class LocalStopEvent(Frozen):
    """The operator at a station stops it locally at ``t_s``; ``end_s`` releases it (None: never).

    The station's PLC latches the stop, clears the run coil and refuses run
    commands until the release; after the release the station starts on the
    supervisor's next run command.
    """

    kind: Literal["local_stop"] = "local_stop"
    t_s: float = Field(ge=0.0)
    station: str = Field(min_length=1)
    end_s: float | None = Field(None, ge=0.0, description="local release; None: stays stopped")

    @model_validator(mode="after")
    def _order(self) -> LocalStopEvent:
        if self.end_s is not None and self.end_s < self.t_s:
            raise ValueError(f"end_s ({self.end_s}) must not be before t_s ({self.t_s})")
        return self


class ModeEvent(Frozen):
    """An operator asks the controller for a mode: auto, manual or fallback (PID)."""

    kind: Literal["mode"] = "mode"
    t_s: float = Field(ge=0.0)
    mode: Literal["auto", "manual", "fallback"]


class ManualSpeedEvent(Frozen):
    kind: Literal["manual_speed"] = "manual_speed"
    t_s: float = Field(ge=0.0)
    station: str = Field(min_length=1)
    speed: float = Field(ge=0.0, le=2.0)


class CommandEvent(Frozen):
    """An operator command: ``start`` the pipeline from rest or ``stop`` it to zero flow."""

    kind: Literal["command"] = "command"
    t_s: float = Field(ge=0.0)
    command: Literal["start", "stop"]


class LineupEvent(Frozen):
    """An operator applies a station line-up: the advised one (``stations`` empty) or the stations named.

    The controller starts the planned change at the next cycle, or refuses it
    (nothing advised, a station that cannot run, a line-up that holds no flow
    within the limits); a refusal is recorded, the run goes on.
    """

    kind: Literal["lineup"] = "lineup"
    t_s: float = Field(ge=0.0)
    stations: tuple[str, ...] = ()


class PlantFaultEvent(Frozen):
    """A fault of the plant process itself (HIL only): it stops answering, or answers late."""

    kind: Literal["plant_fault"] = "plant_fault"
    t_s: float = Field(ge=0.0)
    end_s: float | None = Field(None, ge=0.0)
    fault: Literal["no_answer", "latency"]
    latency_s: float = Field(0.0, ge=0.0, le=60.0)


Event = Annotated[
    SensorFaultEvent
    | StationTripEvent
    | LocalStopEvent
    | ModeEvent
    | ManualSpeedEvent
    | CommandEvent
    | LineupEvent
    | PlantFaultEvent,
    Field(discriminator="kind"),
]


class Scenario(Frozen):
    name: str = Field(min_length=1, max_length=64)
    description: str = ""
    duration_s: float = Field(gt=0.0, le=30 * 86400.0)
    cycle_s: float = Field(2.0, gt=0.0, le=60.0)
    plant_model: Literal["lumped", "moc"] = "lumped"
    controller_config: str | None = Field(
        None, description="controller TOML designed for this scenario's plant (relative to config/); None: the default"
    )
    plant_config: str | None = Field(
        None, description="the line this scenario runs on: a plant TOML relative to config/ (lines/trunk-520.toml, "
                          "for instance); None: config/pipeline.toml, the study's line"
    )
    startup_s: float = Field(
        1800.0, ge=0.0, description="pressurisation: the start-up ramp reaches the operating point by then [s]"
    )
    start_from_rest: bool = Field(True, description="False: start in steady operation at the first setpoint")
    setpoint: tuple[SetpointStep, ...] = (SetpointStep(t_s=0.0, flow_m3_s=0.55),)
    viscosity: tuple[ViscosityStep, ...] = (ViscosityStep(t_s=0.0, m2_s=4e-6),)
    noise: NoiseConfig = NoiseConfig()
    events: tuple[Event, ...] = ()

    @model_validator(mode="after")
    def _schedules(self) -> Scenario:
        for name, sched in (("setpoint", self.setpoint), ("viscosity", self.viscosity)):
            if not sched or sched[0].t_s != 0.0:
                raise ValueError(f"{name}: the schedule must start with an entry at t_s = 0")
            times = [s.t_s for s in sched]
            if times != sorted(times):
                raise ValueError(f"{name}: t_s must increase, got {times}")
        if self.start_from_rest and self.startup_s >= self.duration_s:
            raise ValueError(f"startup_s ({self.startup_s}) must be shorter than duration_s ({self.duration_s})")
        for e in self.events:
            if e.t_s > self.duration_s:
                raise ValueError(f"event {e.kind} at t_s = {e.t_s} lies after duration_s = {self.duration_s}")
        return self

    @property
    def cycles(self) -> int:
        return int(round(self.duration_s / self.cycle_s))

    def setpoint_at(self, t_s: float) -> float:
        return step_value([(s.t_s, s.flow_m3_s) for s in self.setpoint], t_s)

    def viscosity_at(self, t_s: float) -> float:
        return step_value([(s.t_s, s.m2_s) for s in self.viscosity], t_s)

    @property
    def operation_start_s(self) -> float:
        """Start of the operating phase, from which the error integrals count. [s]"""
        return self.startup_s if self.start_from_rest else 0.0


def scenario_plant_config(scenario: Scenario, override: str | Path | None = None) -> PlantConfig:
    """The plant config a scenario runs on: ``override`` (a path), else the scenario's own line, else the default."""
    if override is not None:
        path: Path | None = Path(override)
    elif scenario.plant_config is not None:
        path = default_config_dir() / scenario.plant_config
    else:
        path = None
    return load_plant_config(path)


def step_value(schedule: list[tuple[float, float]], t_s: float) -> float:
    value = schedule[0][1]
    for t, v in schedule:
        if t <= t_s + 1e-9:
            value = v
        else:
            break
    return value


def scenarios_dir() -> Path:
    return default_config_dir() / "scenarios"


def builtin_scenarios() -> list[str]:
    return sorted(p.stem for p in scenarios_dir().glob("*.toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name, or a scenario file by path."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        candidate = scenarios_dir() / f"{name_or_path}.toml"
        if not candidate.exists():
            raise ConfigError(
                f"unknown scenario {str(name_or_path)!r}: not a file, and the built-in ones are "
                f"{', '.join(builtin_scenarios())}"
            )
        path = candidate
    return load_toml_model(Scenario, path)
