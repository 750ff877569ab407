"""The lumped pipeline: flow dynamics (12) and the pressure profile (9)-(10).

The whole column moves with one flow Q(t) (rigid-column model). Its
acceleration is set by the balance

    (rho L / A) dQ/dt = sum_k dP_k(n_k, Q) - F(Q, nu) - rho g (z(L) - z(0)) - (P_tank - P_in)

and the same acceleration term is spread along the line in the pressure
profile, so the profile integrated backwards from the tank farm meets the
NPS-1 suction pressure exactly, steady or not.

Every function here is pure: ``Line`` holds the geometry, the state is
passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from oilline.config import G_M_S2, LimitsConfig, NumericsConfig, PipelineConfig
from oilline.hydraulics.friction import friction_gradient_pa_m
from oilline.hydraulics.pump import station_pressure_rise_pa

__all__ = ["Line", "Profile", "driving_pressure_pa", "flow_derivative_m3_s2", "pressure_profile"]

BAR = 1e5


@dataclass(frozen=True)
class Line:
    """Geometry and fixed parameters of the line, with the profile grid precomputed."""

    pipeline: PipelineConfig
    numerics: NumericsConfig = field(default_factory=NumericsConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    x_m: NDArray[np.float64] = field(init=False, repr=False)
    z_m: NDArray[np.float64] = field(init=False, repr=False)
    station_index: tuple[int, ...] = field(init=False)
    p_min_mask: NDArray[np.bool_] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        p = self.pipeline
        step = self.numerics.profile_step_km * 1e3
        n = max(int(math.ceil(p.length_m / step - 1e-9)), 1)
        grid = np.linspace(0.0, p.length_m, n + 1)
        # Stations, route points and the meter get their own nodes so their pressures are exact.
        extra = [s.position_km * 1e3 for s in p.stations] + [r * 1e3 for r in p.route_points_km]
        # A surveyed profile's points too: its crests are where the line pressure is lowest.
        extra += [km * 1e3 for km, _ in p.elevation_profile]
        grid = np.unique(np.concatenate([grid, np.asarray(extra, dtype=float)]))
        object.__setattr__(self, "x_m", grid)
        object.__setattr__(self, "z_m", np.asarray(p.elevation_m(grid), dtype=float))
        idx = tuple(int(np.argmin(np.abs(grid - s.position_km * 1e3))) for s in p.stations)
        object.__setattr__(self, "station_index", idx)
        lo, hi = self.limits.line_pressure_min_from_km * 1e3, self.limits.line_pressure_min_to_km * 1e3
        object.__setattr__(self, "p_min_mask", (grid >= lo - 1e-6) & (grid <= hi + 1e-6))
        lift = self.rho_g * (float(self.z_m[-1]) - float(self.z_m[0]))
        object.__setattr__(self, "static_back_pressure_pa", (p.tank_pressure_bar - p.inlet_pressure_bar) * BAR + lift)

    @classmethod
    def from_config(cls, cfg) -> Line:  # cfg: PlantConfig
        return cls(cfg.pipeline, cfg.numerics, cfg.limits)

    # Convenience scalars -------------------------------------------------
    @property
    def rho_g(self) -> float:
        return self.pipeline.density_kg_m3 * G_M_S2

    static_back_pressure_pa: float = field(init=False)
    """Pressure the stations must overcome at zero flow: tank minus inlet plus lift. [Pa]"""

    def friction_gradient_pa_m(self, flow_m3_s: float, viscosity_m2_s: float) -> float:
        p = self.pipeline
        return friction_gradient_pa_m(
            flow_m3_s, viscosity_m2_s, p.diameter_m, p.roughness_m, p.density_kg_m3,
            self.numerics.colebrook_tolerance,
        )

    def rise_free_pressure_pa(self, gradient_pa_m):
        """Steady pressure at every node with no station adding anything: the inlet pressure less friction
        and lift from the head. [Pa] ``gradient_pa_m`` a scalar (-> nodes) or an array of flows' gradients
        (-> nodes x flows). A station's suction (or discharge) is this at its node plus the rises of the
        running stations upstream of (or up to) it: the one place that sum is written."""
        g = np.asarray(gradient_pa_m, dtype=float)
        lift = self.rho_g * (self.z_m - self.z_m[0])
        p_in = self.pipeline.inlet_pressure_bar * BAR
        if g.ndim == 0:
            return p_in - float(g) * self.x_m - lift
        return p_in - np.outer(self.x_m, g) - lift[:, None]

    def station_rises_pa(self, speeds: tuple[float, ...] | NDArray[np.float64], flow_m3_s: float) -> list[float]:
        rho = self.pipeline.density_kg_m3
        return [
            station_pressure_rise_pa(float(n), flow_m3_s, s.pump, rho)
            for n, s in zip(speeds, self.pipeline.stations, strict=True)
        ]


def driving_pressure_pa(line: Line, flow_m3_s: float, speeds, viscosity_m2_s: float) -> float:
    """Right-hand side of (12): net pressure that accelerates the column. [Pa]"""
    rises = line.station_rises_pa(speeds, flow_m3_s)
    friction = line.friction_gradient_pa_m(flow_m3_s, viscosity_m2_s) * line.pipeline.length_m
    return sum(rises) - friction - line.static_back_pressure_pa


def flow_derivative_m3_s2(line: Line, flow_m3_s: float, speeds, viscosity_m2_s: float) -> float:
    """dQ/dt of (12) with the station check valves: the column never runs backwards. [m^3/s^2]"""
    acc = driving_pressure_pa(line, flow_m3_s, speeds, viscosity_m2_s) / line.pipeline.inertance_pa_s2_m3
    if flow_m3_s <= 0.0 and acc < 0.0:
        return 0.0
    return acc


@dataclass(frozen=True)
class Profile:
    """Pressures along the line at one instant. Pressures absolute. [bar]"""

    x_km: NDArray[np.float64]
    pressure_bar: NDArray[np.float64]
    """Line pressure at each node; at a station node, the discharge side."""
    suction_bar: tuple[float, ...]
    discharge_bar: tuple[float, ...]
    floored: bool
    """True where the unfloored profile fell below atmospheric (slack line)."""
    min_line_bar: float
    """Lowest pressure over the nodes where the line-pressure minimum applies."""
    min_line_x_km: float
    max_bar: float

    def at_km(self, x_km: float) -> float:
        return float(np.interp(x_km, self.x_km, self.pressure_bar))


def pressure_profile(
    line: Line, flow_m3_s: float, flow_rate_m3_s2: float, speeds, viscosity_m2_s: float
) -> Profile:
    """Pressure profile by backward integration from the tank farm, eq. (9)-(10).

    Parameters
    ----------
    flow_m3_s : float
        Flow of the column. [m^3/s]
    flow_rate_m3_s2 : float
        Its time derivative; its share of inertia is spread along the line. [m^3/s^2]
    speeds : sequence of float
        Relative speed of each station. [-]
    """
    p = line.pipeline
    rho_g = line.rho_g
    gradient = line.friction_gradient_pa_m(flow_m3_s, viscosity_m2_s) + p.density_kg_m3 / p.area_m2 * flow_rate_m3_s2
    x = line.x_m
    z = line.z_m
    pressure = p.tank_pressure_bar * BAR + gradient * (p.length_m - x) + rho_g * (z[-1] - z)
    rises = line.station_rises_pa(speeds, flow_m3_s)
    suction: list[float] = []
    discharge: list[float] = []
    # Walking upstream, each station's rise is taken off everything before it.
    for k in range(len(p.stations) - 1, -1, -1):
        i = line.station_index[k]
        discharge.append(float(pressure[i]))
        suction.append(float(pressure[i] - rises[k]))
        pressure[:i] -= rises[k]
    suction.reverse()
    discharge.reverse()
    # NPS-1 draws from the supply tank: its suction is the boundary value, its discharge follows.
    suction[0] = p.inlet_pressure_bar * BAR
    floor = p.atmospheric_pressure_bar * BAR
    floored = bool(np.any(pressure < floor))
    pressure = np.maximum(pressure, floor)
    suction = [max(s, floor) if k else s for k, s in enumerate(suction)]
    discharge = [max(d, floor) for d in discharge]
    mask = line.p_min_mask
    masked = np.where(mask, pressure, np.inf)
    i_min = int(np.argmin(masked))
    return Profile(
        x_km=x / 1e3,
        pressure_bar=pressure / BAR,
        suction_bar=tuple(s / BAR for s in suction),
        discharge_bar=tuple(d / BAR for d in discharge),
        floored=floored,
        min_line_bar=float(masked[i_min] / BAR),
        min_line_x_km=float(x[i_min] / 1e3),
        max_bar=float(pressure.max() / BAR),
    )
