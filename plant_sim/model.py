"""The simulated plant: line hydraulics, station drives and check valves.

``LumpedPlant.step(speed_setpoints, dt_s)`` is the one step verb shared with
the transient (MOC) plant, so a scenario, the offline study and the plant
process drive either model the same way. Outputs are the true values; the
sensors (``plant_sim.sensors``) add noise and faults.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from oilline.config import PlantConfig
from oilline.hydraulics.line import Line, Profile, flow_derivative_m3_s2, pressure_profile
from oilline.hydraulics.lumped import step_flow

__all__ = ["PlantOutputs", "Plant", "LumpedPlant", "ramp_speeds"]


@dataclass(frozen=True)
class PlantOutputs:
    """True state of the plant after a step. Pressures absolute. [bar]"""

    time_s: float
    flow_m3_s: float
    """Flow at the flow meter. [m^3/s]"""
    speeds: tuple[float, ...]
    """Actual relative speed of each station. [-]"""
    running: tuple[bool, ...]
    suction_bar: tuple[float, ...]
    discharge_bar: tuple[float, ...]
    route_pressure_bar: tuple[float, ...]
    """Pressure at each configured route point. [bar]"""
    tank_pressure_bar: float
    min_line_bar: float
    """Lowest pressure where the line minimum applies. [bar]"""
    min_line_x_km: float
    max_pressure_bar: float
    viscosity_m2_s: float
    slack_line: bool
    """The unfloored profile fell below atmospheric pressure somewhere."""
    profile: Profile
    head_flow_m3_s: float = math.nan
    """Flow at the head-station meter, the NPS-1 outlet (0 km): the column's flow in the lumped
    model, the flow at the first grid node downstream of NPS-1 in the MOC. NaN where unknown
    (outputs rebuilt from a record that lacks it). [m^3/s]"""

    @property
    def station_dp_mpa(self) -> tuple[float, ...]:
        return tuple((d - s) / 10.0 for s, d in zip(self.suction_bar, self.discharge_bar, strict=True))


class Plant(Protocol):
    """What every plant model offers: one step verb and the commands a station PLC takes."""

    config: PlantConfig

    def step(self, speed_setpoints: tuple[float, ...], dt_s: float) -> PlantOutputs: ...

    def set_viscosity(self, viscosity_m2_s: float) -> None: ...

    def set_running(self, station: int, running: bool) -> None: ...

    @property
    def outputs(self) -> PlantOutputs: ...


def ramp_speeds(actual: tuple[float, ...], setpoints, running, max_step: float) -> tuple[float, ...]:
    """Drive ramp: each speed moves toward its setpoint (0 when stopped) by at most ``max_step``."""
    out = []
    for n, sp, run in zip(actual, setpoints, running, strict=True):
        target = float(sp) if run else 0.0
        out.append(n + max(-max_step, min(max_step, target - n)))
    return tuple(out)


class LumpedPlant:
    """The study's rigid-column model (12) with pressure profile (9)-(10)."""

    def __init__(self, config: PlantConfig, flow_m3_s: float = 0.0, speeds: tuple[float, ...] | None = None):
        self.config = config
        self.line = Line.from_config(config)
        n_st = len(config.pipeline.stations)
        self._speeds = tuple(speeds) if speeds is not None else (0.0,) * n_st
        self._running = tuple(s > 0.0 for s in self._speeds)
        self._flow = float(flow_m3_s)
        self._nu = config.pipeline.viscosity_m2_s
        self._time = 0.0
        self._outputs = self._evaluate()

    @property
    def outputs(self) -> PlantOutputs:
        return self._outputs

    def set_viscosity(self, viscosity_m2_s: float) -> None:
        if not viscosity_m2_s > 0.0:
            raise ValueError(f"viscosity must be positive, got {viscosity_m2_s}")
        if viscosity_m2_s != self._nu:
            self._nu = float(viscosity_m2_s)
            self._outputs = self._evaluate()  # the profile depends on the viscosity at once

    def set_running(self, station: int, running: bool) -> None:
        r = list(self._running)
        r[station] = bool(running)
        self._running = tuple(r)

    def step(self, speed_setpoints: tuple[float, ...], dt_s: float) -> PlantOutputs:
        new_speeds = ramp_speeds(self._speeds, speed_setpoints, self._running, self.config.drives.accel_per_s * dt_s)
        self._flow = step_flow(
            self.line, self._flow, self._speeds, new_speeds, self._nu, dt_s, self.config.numerics.substeps_per_cycle
        )
        self._speeds = new_speeds
        self._time += dt_s
        self._outputs = self._evaluate()
        return self._outputs

    def _evaluate(self) -> PlantOutputs:
        line, q, n, nu = self.line, self._flow, self._speeds, self._nu
        prof = pressure_profile(line, q, flow_derivative_m3_s2(line, q, n, nu), n, nu)
        p = self.config.pipeline
        return PlantOutputs(
            time_s=self._time,
            flow_m3_s=q,
            speeds=n,
            running=self._running,
            suction_bar=prof.suction_bar,
            discharge_bar=prof.discharge_bar,
            route_pressure_bar=tuple(prof.at_km(x) for x in p.route_points_km),
            tank_pressure_bar=float(prof.pressure_bar[-1]),
            min_line_bar=prof.min_line_bar,
            min_line_x_km=prof.min_line_x_km,
            max_pressure_bar=prof.max_bar,
            viscosity_m2_s=nu,
            slack_line=prof.floored,
            profile=prof,
            head_flow_m3_s=q,  # rigid column: one flow along the whole line
        )

