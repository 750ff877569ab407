"""Configuration models: the pipeline, its limits and the controllers' tuning.

Every model is a frozen pydantic model with ``extra="forbid"``, so a misspelt
key is an error, not a silent default. Defaults are the study's values
(Kuchmystenko et al., section 4); units are in the field names.

A wrong file raises :class:`ConfigError`, whose message names the file, the
field, the value and the allowed range.
"""

from __future__ import annotations

import math
import os
import tomllib
from pathlib import Path
from typing import Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

__all__ = [
    "ConfigError",
    "one_line",
    "Frozen",
    "ElevationTerm",
    "PumpCurve",
    "Station",
    "PipelineConfig",
    "LimitsConfig",
    "NumericsConfig",
    "DriveConfig",
    "MocConfig",
    "PlantConfig",
    "default_config_dir",
    "load_toml_model",
    "load_plant_config",
]

G_M_S2 = 9.81


class ConfigError(ValueError):
    """A configuration file could not be read or does not validate."""


def one_line(text: str) -> str:
    """A possibly multi-line message as one line ("a\\n  - b\\n  - c" -> "a: b; c"): how every command and
    process reports a configuration error on stderr."""
    lines = [ln.strip().removeprefix("- ").strip() for ln in str(text).splitlines() if ln.strip()]
    if not lines:
        return ""
    head, rest = lines[0], lines[1:]
    if not rest:
        return head
    return f"{head.rstrip(':')}: " + "; ".join(rest)


class Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class ElevationTerm(Frozen):
    """One harmonic of the route profile z(x) = sum amplitude * sin(harmonic * pi * x / L)."""

    amplitude_m: float = Field(ge=-1000.0, le=1000.0)
    harmonic: int = Field(ge=1, le=100)


class PumpCurve(Frozen):
    """Station head H = a0 n^2 - a1 Q^2 (affinity law in n, n relative speed)."""

    a0_m: float = Field(554.5, gt=0.0, le=5000.0, description="shut-off head at n = 1 [m]")
    a1_s2_m5: float = Field(200.0, ge=0.0, le=1e5, description="head loss coefficient [m/(m^3/s)^2]")


class Station(Frozen):
    name: str = Field(min_length=1, max_length=32, pattern=r"^[A-Za-z0-9_-]+$")
    position_km: float = Field(ge=0.0, le=10000.0)
    pump: PumpCurve = PumpCurve()
    speed_min: float = Field(0.5, ge=0.0, le=2.0, description="lowest relative speed of a running station [-]")
    speed_max: float = Field(1.1, gt=0.0, le=2.0, description="highest relative speed [-]")
    suction_pressure_min_bar: float | None = Field(
        None, ge=0.0, le=100.0, description="lowest suction pressure while running [bar]; None: no limit"
    )

    @model_validator(mode="after")
    def _speed_range(self) -> Station:
        if self.speed_min >= self.speed_max:
            raise ValueError(
                f"speed_min ({self.speed_min}) must be below speed_max ({self.speed_max})"
            )
        return self


class PipelineConfig(Frozen):
    length_km: float = Field(200.0, gt=0.0, le=10000.0)
    diameter_m: float = Field(0.72, gt=0.01, le=5.0, description="internal diameter [m]")
    roughness_mm: float = Field(0.046, ge=0.0, le=10.0, description="absolute roughness [mm]")
    density_kg_m3: float = Field(870.0, ge=500.0, le=1200.0)
    viscosity_m2_s: float = Field(4e-6, gt=1e-7, le=1e-2, description="kinematic viscosity [m^2/s]")
    wave_speed_m_s: float = Field(1198.0, gt=100.0, le=2000.0, description="acoustic wave speed [m/s]")
    elevation: tuple[ElevationTerm, ...] = (
        ElevationTerm(amplitude_m=20.0, harmonic=1),
        ElevationTerm(amplitude_m=5.0, harmonic=2),
    )
    inlet_pressure_bar: float = Field(1.0, ge=0.0, le=100.0, description="NPS-1 suction (supply tank) [bar abs]")
    tank_pressure_bar: float = Field(1.5, ge=0.0, le=100.0, description="tank-farm back pressure at x = L [bar abs]")
    atmospheric_pressure_bar: float = Field(1.0, ge=0.0, le=2.0, description="floor of the computed profile [bar abs]")
    stations: tuple[Station, ...] = (
        Station(name="NPS1", position_km=0.0),
        Station(name="NPS2", position_km=100.0, suction_pressure_min_bar=8.0),
    )
    flow_meter_position_km: float = Field(200.0, ge=0.0, le=10000.0)
    route_points_km: tuple[float, ...] = Field(
        (76.0,), description="extra pressure transmitters along the route [km]"
    )

    @model_validator(mode="after")
    def _geometry(self) -> PipelineConfig:
        if not self.stations:
            raise ValueError("stations: at least one station is required")
        positions = [s.position_km for s in self.stations]
        if positions[0] != 0.0:
            raise ValueError(f"stations[0].position_km = {positions[0]}: the first station must sit at 0 km")
        if any(b <= a for a, b in zip(positions, positions[1:], strict=False)):
            raise ValueError(f"stations: positions {positions} must increase strictly")
        if positions[-1] >= self.length_km:
            raise ValueError(
                f"stations[-1].position_km = {positions[-1]} must be below length_km = {self.length_km}"
            )
        names = [s.name for s in self.stations]
        if len(set(names)) != len(names):
            raise ValueError(f"stations: names {names} must be unique")
        for p in (self.flow_meter_position_km, *self.route_points_km):
            if not 0.0 <= p <= self.length_km:
                raise ValueError(f"position {p} km lies outside the line [0, {self.length_km}] km")
        return self

    @property
    def length_m(self) -> float:
        return self.length_km * 1e3

    @property
    def area_m2(self) -> float:
        return math.pi * self.diameter_m**2 / 4.0

    @property
    def roughness_m(self) -> float:
        return self.roughness_mm * 1e-3

    @property
    def inertance_pa_s2_m3(self) -> float:
        """rho L / A: pressure needed to accelerate the whole column by 1 m^3/s per s."""
        return self.density_kg_m3 * self.length_m / self.area_m2

    def elevation_m(self, x_m: Any) -> Any:
        """Route elevation z(x) [m] at positions x [m] (float or array)."""
        import numpy as np

        x = np.asarray(x_m, dtype=float)
        z = np.zeros_like(x)
        for term in self.elevation:
            z = z + term.amplitude_m * np.sin(term.harmonic * math.pi * x / self.length_m)
        return float(z) if z.ndim == 0 else z


class LimitsConfig(Frozen):
    """Technological limits, eq. (1)-(3) and (27) of the study.

    ``line_pressure_min_bar`` applies on the line nodes in
    ``[line_pressure_min_from_km, line_pressure_min_to_km]`` while the
    pipeline is in operation. The study states it "for all x in [0, L]",
    which its own boundary values contradict (1 bar suction at NPS-1,
    1.5 bar in the tank farm); the last stretch before the tank farm is the
    delivery section, whose pressure the tank sets and no station can hold up.
    During start-up and stop (line not yet or no longer pressurised) the
    lower limit is ``line_pressure_min_transient_bar``.
    """

    line_pressure_min_bar: float = Field(2.0, ge=0.0, le=100.0)
    line_pressure_min_transient_bar: float = Field(1.0, ge=0.0, le=100.0)
    line_pressure_min_from_km: float = Field(0.0, ge=0.0)
    line_pressure_min_to_km: float = Field(190.0, ge=0.0)
    pressure_max_bar: float = Field(40.0, gt=0.0, le=300.0)
    station_dp_max_mpa: float = Field(3.5, gt=0.0, le=30.0)
    pressure_rate_max_bar_s: float = Field(0.5, gt=0.0, le=100.0)
    flow_min_m3_s: float = Field(0.4, ge=0.0, le=10.0)
    flow_max_m3_s: float = Field(1.2, gt=0.0, le=10.0)
    speed_rate_max_per_cycle: float = Field(0.02, gt=0.0, le=1.0, description="|dn| per control cycle [-]")

    @model_validator(mode="after")
    def _ranges(self) -> LimitsConfig:
        if self.line_pressure_min_from_km > self.line_pressure_min_to_km:
            raise ValueError("line_pressure_min_from_km must not exceed line_pressure_min_to_km")
        if self.line_pressure_min_bar >= self.pressure_max_bar:
            raise ValueError("line_pressure_min_bar must be below pressure_max_bar")
        if self.flow_min_m3_s >= self.flow_max_m3_s:
            raise ValueError("flow_min_m3_s must be below flow_max_m3_s")
        return self


class NumericsConfig(Frozen):
    profile_step_km: float = Field(1.0, gt=0.0, le=50.0, description="pressure-profile node spacing [km]")
    substeps_per_cycle: int = Field(2, ge=1, le=1000, description="RK4 sub-steps per control cycle")
    colebrook_tolerance: float = Field(1e-10, gt=0.0, le=1e-3)


class MocConfig(Frozen):
    """Grid and options of the transient (MOC) plant.

    The grid runs at Courant number 1. Its time step is ``time_step_s``, or
    follows from ``reaches_per_section`` (reaches in the longest section).
    With ``sync_cycle_s`` set, the step is rounded so that a whole number of
    steps fills that control cycle, and each section's wave speed is adjusted
    so that its reaches stay at Courant 1 (the classical wave-speed
    adjustment); the adjustment must stay within
    ``max_wave_speed_adjustment``. With the defaults the study line gets
    167 reaches per 100 km section, 0.5 s steps and c = 1197.6 m/s
    (L/c = 167 s exactly, -0.033 % from 1198 m/s).
    """

    reaches_per_section: int | None = Field(
        None, ge=1, le=100_000, description="reaches in the longest section [-]; None: from time_step_s"
    )
    time_step_s: float = Field(0.5, gt=0.0, le=60.0, description="target MOC time step [s]")
    sync_cycle_s: float | None = Field(
        2.0, gt=0.0, le=60.0, description="cycle the step must divide [s]; None: no wave-speed adjustment"
    )
    max_wave_speed_adjustment: float = Field(
        0.005, ge=0.0, le=0.2, description="largest relative change of c allowed to fit the grid [-]"
    )
    unsteady_friction: Literal["quasi_steady", "brunone"] = "quasi_steady"
    brunone_k: float | None = Field(
        None, ge=0.0, le=1.0, description="Brunone coefficient [-]; None: Vardy's sqrt(C*)/2 from Re"
    )
    cavitation: Literal["dvcm", "flag"] = "dvcm"
    vapour_pressure_bar: float = Field(
        0.3, ge=0.0, le=10.0, description="vapour pressure of the oil [bar abs] (assumed; the study gives none)"
    )
    event_merge_gap_s: float = Field(
        2.0, ge=0.0, le=3600.0, description="a node back at vapour pressure within this gap continues its event [s]"
    )


class DriveConfig(Frozen):
    """Variable-speed drives of the stations (the station PLC's speed ramp)."""

    accel_per_s: float = Field(
        0.05, gt=0.0, le=10.0, description="largest change of actual speed per second [1/s]"
    )


class PlantConfig(Frozen):
    """Everything the hydraulic model needs: line, limits, numerics, drives."""

    pipeline: PipelineConfig = PipelineConfig()
    drives: DriveConfig = DriveConfig()
    moc: MocConfig = MocConfig()
    limits: LimitsConfig = LimitsConfig()
    numerics: NumericsConfig = NumericsConfig()
    plant_model: Literal["lumped", "moc"] = "lumped"


def default_config_dir() -> Path:
    """The directory holding the project's TOML files.

    ``OILPIPE_CONFIG_DIR`` wins; otherwise ``config/`` beside the packages (a
    source checkout, an editable install); otherwise the defaults the package
    ships (``oilline/defaults/``, a copy of ``config/`` made when the wheel is
    built): an installed package works without the repository.
    """
    env = os.environ.get("OILPIPE_CONFIG_DIR")
    if env:
        return Path(env)
    checkout = Path(__file__).resolve().parents[1] / "config"
    if checkout.is_dir():
        return checkout
    return Path(__file__).resolve().parent / "defaults"


M = TypeVar("M", bound=BaseModel)


def format_validation_error(source: str, err: ValidationError) -> str:
    lines = [f"{source}: invalid configuration"]
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
        value = e.get("input")
        msg = e["msg"]
        ctx = e.get("ctx") or {}
        bounds = ", ".join(f"{k} {v}" for k, v in ctx.items() if k in ("ge", "gt", "le", "lt"))
        detail = f"  - {loc} = {value!r}: {msg}"
        if bounds:
            detail += f" (allowed: {bounds})"
        lines.append(detail)
    return "\n".join(lines)


def read_toml(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError as exc:
        raise ConfigError(f"{path}: file not found") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc


def validate_model(model: type[M], data: dict[str, Any], source: str) -> M:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(source, exc)) from None


def load_toml_model(model: type[M], path: Path | str) -> M:
    path = Path(path)
    return validate_model(model, read_toml(path), str(path))


def load_plant_config(path: Path | str | None = None) -> PlantConfig:
    """Load the plant configuration; without a path, ``config/pipeline.toml`` if present."""
    if path is None:
        candidate = default_config_dir() / "pipeline.toml"
        if not candidate.exists():
            return PlantConfig()
        path = candidate
    return load_toml_model(PlantConfig, path)
