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
    "builtin_lines",
    "line_config_path",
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
    """Station head H = a0 n^2 - a1 Q^2 (affinity law in n, n relative speed), and its efficiency.

    The efficiency follows the affinity law too: at speed n the pumps run at the point of the rated curve
    with flow Q / n, whose efficiency is the parabola through 0 and the best efficiency point,
    eta(q) = eta_best q / q_best (2 - q / q_best), floored at ``efficiency_min`` so that the power of a
    point far from the best one stays finite. The study gives no efficiency data: the defaults are those
    of a mainline oil pump of this size (best point at 1 m3/s, 87 %).
    """

    a0_m: float = Field(554.5, gt=0.0, le=5000.0, description="shut-off head at n = 1 [m]")
    a1_s2_m5: float = Field(200.0, ge=0.0, le=1e5, description="head loss coefficient [m/(m^3/s)^2]")
    best_efficiency_flow_m3_s: float = Field(
        1.0, gt=0.0, le=20.0, description="flow of the best efficiency point at n = 1 [m^3/s]"
    )
    best_efficiency: float = Field(0.87, gt=0.0, le=1.0, description="pump efficiency at the best point [-]")
    efficiency_min: float = Field(0.1, gt=0.0, le=1.0, description="floor of the efficiency curve [-]")

    @model_validator(mode="after")
    def _efficiency_floor(self) -> PumpCurve:
        if self.efficiency_min > self.best_efficiency:
            raise ValueError(
                f"efficiency_min ({self.efficiency_min}) must not exceed best_efficiency ({self.best_efficiency})"
            )
        return self

    def efficiency(self, speed: float, flow_m3_s: float) -> float:
        """Pump efficiency at relative speed n and flow Q. [-]"""
        if speed <= 0.0:
            return self.efficiency_min
        q = flow_m3_s / (speed * self.best_efficiency_flow_m3_s)
        return max(self.best_efficiency * q * (2.0 - q), self.efficiency_min)

    def in_series(self, count: int) -> PumpCurve:
        """The curve of ``count`` of these pumps in series: heads add, the flow and the efficiency are each pump's."""
        return self.model_copy(update={"a0_m": self.a0_m * count, "a1_s2_m5": self.a1_s2_m5 * count})


class Station(Frozen):
    """A pumping station: its position, its pumps, its speed range and suction limit.

    ``pump`` is the station's curve (all its pumps in series together). A station given as
    ``pump_unit`` (one pump's curve) and ``pumps_in_series`` gets ``pump = pump_unit.in_series(count)``;
    give one form or the other.
    """

    name: str = Field(min_length=1, max_length=32, pattern=r"^[A-Za-z0-9_-]+$")
    position_km: float = Field(ge=0.0, le=10000.0)
    pump: PumpCurve = PumpCurve()
    pump_unit: PumpCurve | None = Field(None, description="one pump's curve, with pumps_in_series")
    pumps_in_series: int = Field(1, ge=1, le=10, description="pumps in series, with pump_unit [-]")
    drive_efficiency: float = Field(
        0.96, gt=0.0, le=1.0, description="motor and variable-speed drive efficiency, electric to shaft [-]"
    )
    local_safe_speed: float | None = Field(
        None, ge=0.0, le=2.0,
        description="local mode: the speed the station PLC ramps to without a supervisor [-]; None: computed from "
        "the line (the centre split at the middle of the feasible flow range, design viscosity)",
    )
    speed_min: float = Field(0.5, ge=0.0, le=2.0, description="lowest relative speed of a running station [-]")
    speed_max: float = Field(1.1, gt=0.0, le=2.0, description="highest relative speed [-]")
    suction_pressure_min_bar: float | None = Field(
        None, ge=0.0, le=100.0, description="lowest suction pressure while running [bar]; None: no limit"
    )

    @model_validator(mode="before")
    @classmethod
    def _series_pumps(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        unit = data.get("pump_unit")
        if unit is None:
            if data.get("pumps_in_series", 1) != 1:
                raise ValueError("pumps_in_series needs pump_unit, the curve of one pump")
            return data
        if "pump" in data:
            raise ValueError("give either pump (the station's curve) or pump_unit with pumps_in_series, not both")
        count = data.get("pumps_in_series", 1)
        unit_curve = unit if isinstance(unit, PumpCurve) else PumpCurve.model_validate(unit)
        if isinstance(count, int) and 1 <= count <= 10:
            return {**data, "pump": unit_curve.in_series(count)}
        return data

    @model_validator(mode="after")
    def _speed_range(self) -> Station:
        if self.speed_min >= self.speed_max:
            raise ValueError(
                f"speed_min ({self.speed_min}) must be below speed_max ({self.speed_max})"
            )
        v = self.local_safe_speed
        if v is not None and not self.speed_min <= v <= self.speed_max:
            raise ValueError(
                f"local_safe_speed = {v}: outside the station's speed range [{self.speed_min}, {self.speed_max}]"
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
    elevation_profile: tuple[tuple[float, float], ...] = Field(
        (), description="surveyed route profile as (km, m) points from 0 to length_km; replaces elevation"
    )
    inlet_pressure_bar: float = Field(1.0, ge=0.0, le=100.0, description="NPS-1 suction (supply tank) [bar abs]")
    tank_pressure_bar: float = Field(1.5, ge=0.0, le=100.0, description="tank-farm back pressure at x = L [bar abs]")
    atmospheric_pressure_bar: float = Field(1.0, ge=0.0, le=2.0, description="floor of the computed profile [bar abs]")
    stations: tuple[Station, ...] = (
        Station(name="NPS1", position_km=0.0, local_safe_speed=0.85),
        Station(name="NPS2", position_km=100.0, suction_pressure_min_bar=8.0, local_safe_speed=0.5),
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
        self._check_profile()
        return self

    def _check_profile(self) -> None:
        prof = self.elevation_profile
        if not prof:
            return
        if "elevation" in self.model_fields_set:
            raise ValueError("give either elevation (harmonics) or elevation_profile (surveyed points), not both")
        km = [k for k, _ in prof]
        if len(prof) < 2:
            raise ValueError("elevation_profile: at least two (km, m) points are required")
        if km[0] != 0.0 or abs(km[-1] - self.length_km) > 1e-9:
            raise ValueError(
                f"elevation_profile: the points must run from 0 to length_km = {self.length_km} km (got {km[0]} to {km[-1]})"
            )
        if any(b <= a for a, b in zip(km, km[1:], strict=False)):
            raise ValueError(f"elevation_profile: the km values {km} must increase strictly")
        for k, z in prof:
            if not -500.0 <= z <= 9000.0:
                raise ValueError(f"elevation_profile: elevation {z} m at {k} km is outside [-500, 9000] m")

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
        if self.elevation_profile:
            km, m = zip(*self.elevation_profile, strict=True)
            z = np.interp(x, np.asarray(km) * 1e3, np.asarray(m, dtype=float))
            return float(z) if z.ndim == 0 else z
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


def builtin_lines() -> dict[str, Path]:
    """The lines the project ships, by name: ``study`` (``pipeline.toml``, the study's two-station line) and every
    ``lines/<name>.toml``."""
    root = default_config_dir()
    out = {"study": root / "pipeline.toml"}
    out.update({f.stem: f for f in sorted((root / "lines").glob("*.toml"))})
    return out


def line_config_path(name: str) -> Path:
    """The plant configuration file of a built-in line; a :class:`ConfigError` naming the choices otherwise."""
    lines = builtin_lines()
    if name not in lines:
        raise ConfigError(f"line {name!r}: no such built-in line (choose from {', '.join(lines)})")
    return lines[name]
