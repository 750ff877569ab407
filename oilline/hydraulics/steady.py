"""Steady states of the lumped line: speeds -> flow, and flow -> speeds under the limits.

The load split among stations in series is not free: each station's suction
(and the line upstream of it) sets a floor on what the stations before it
must deliver, the speed ranges and pressure limits set ceilings. The
feasible set of the stations' rises is computed exactly
(``oilline.hydraulics.split``), and a rule picks a point in it (see
docs/physics.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from oilline.hydraulics.line import BAR, Line, driving_pressure_pa, pressure_profile
from oilline.hydraulics.pump import speed_for_pressure_rise
from oilline.hydraulics.split import (
    SplitRule,
    choose_split,
    largest_margin_pa,
    rise_set,
    station_power_w,
)

__all__ = [
    "SplitRule",
    "SteadyPoint",
    "steady_flow",
    "steady_point_for_flow",
    "feasible_flow_range",
    "max_feasible_flow",
    "bisect",
]


def bisect(fn, lo: float, hi: float, tol: float = 1e-12, max_iter: int = 200) -> float:
    """Root of a function that changes sign on [lo, hi] (fn(lo) > 0 > fn(hi) or reverse)."""
    f_lo = fn(lo)
    for _ in range(max_iter):
        mid = 0.5 * (lo + hi)
        f_mid = fn(mid)
        if (f_mid > 0.0) == (f_lo > 0.0):
            lo, f_lo = mid, f_mid
        else:
            hi = mid
        if abs(hi - lo) < tol:
            break
    return 0.5 * (lo + hi)


def illinois(fn, lo: float, hi: float, tol: float = 1e-12, max_iter: int = 100) -> float:
    """Root of ``fn`` bracketed by [lo, hi]: regula falsi with the Illinois modification.

    Superlinear on the smooth, monotone balance of (12), and it never leaves
    the bracket, so it is as safe as bisection at a fraction of the calls.
    """
    f_lo, f_hi = fn(lo), fn(hi)
    if f_lo == 0.0:
        return lo
    if f_hi == 0.0:
        return hi
    side = 0
    x = lo
    for _ in range(max_iter):
        x = (lo * f_hi - hi * f_lo) / (f_hi - f_lo)
        fx = fn(x)
        if fx == 0.0 or abs(hi - lo) < tol:
            return x
        if (fx > 0.0) == (f_hi > 0.0):
            hi, f_hi = x, fx
            if side == -1:
                f_lo *= 0.5
            side = -1
        else:
            lo, f_lo = x, fx
            if side == 1:
                f_hi *= 0.5
            side = 1
        if abs(hi - lo) < tol or abs(fx) < 1e-9:
            return x
    return x


def steady_flow(line: Line, speeds, viscosity_m2_s: float) -> float:
    """Flow at which (12) is in balance for fixed speeds; 0 if the pumps cannot open the check valve. [m^3/s]"""
    if driving_pressure_pa(line, 0.0, speeds, viscosity_m2_s) <= 0.0:
        return 0.0
    # Beyond the largest shut-off flow every station is on its bypass and the balance is negative.
    q_hi = max(
        math.sqrt(s.pump.a0_m / s.pump.a1_s2_m5) * float(n) if s.pump.a1_s2_m5 > 0 else 10.0
        for n, s in zip(speeds, line.pipeline.stations, strict=True)
    ) + 1e-3
    while driving_pressure_pa(line, q_hi, speeds, viscosity_m2_s) > 0.0:
        q_hi *= 2.0
    return illinois(lambda q: driving_pressure_pa(line, q, speeds, viscosity_m2_s), 0.0, q_hi)


@dataclass(frozen=True)
class SteadyPoint:
    """A steady operating point. Pressures absolute. [bar]"""

    flow_m3_s: float
    viscosity_m2_s: float
    speeds: tuple[float, ...]
    rises_bar: tuple[float, ...]
    suction_bar: tuple[float, ...]
    discharge_bar: tuple[float, ...]
    min_line_bar: float
    feasible: bool
    margin_bar: float
    """Smallest margin of the split to any limit it can move (negative: no split meets every limit)."""
    binding: str
    """Which limits bound the split, for reports."""
    power_kw: tuple[float, ...]
    """Each station's electric power (pump and drive efficiency). [kW]"""

    @property
    def specific_energy_kwh_m3(self) -> float:
        """Electric energy per cubic metre delivered. [kWh/m^3]"""
        return sum(self.power_kw) / (self.flow_m3_s * 3600.0) if self.flow_m3_s > 0.0 else math.nan


def steady_point_for_flow(
    line: Line,
    flow_m3_s: float,
    viscosity_m2_s: float,
    rule: SplitRule = "centre",
    suction_margin_bar: float = 0.5,
) -> SteadyPoint:
    """Speeds that hold a steady flow, split between the stations by ``rule`` inside the feasible set.

    ``centre`` takes the largest margin to every limit, ``upstream`` loads the
    head station first, ``downstream`` the tail station, ``energy`` the least
    electric power (``oilline.hydraulics.split``). If no split meets every
    limit, the point is marked infeasible and the nearest split is returned
    (clipped to the speed range), so callers can still report it.
    """
    p = line.pipeline
    rho = p.density_kg_m3
    rs = rise_set(line, flow_m3_s, viscosity_m2_s, suction_margin_bar)
    split = choose_split(line, rs, rule)
    speeds = tuple(
        min(max(speed_for_pressure_rise(r, flow_m3_s, s.pump, rho), s.speed_min), s.speed_max)
        for r, s in zip(split.rises_pa, p.stations, strict=True)
    )
    prof = pressure_profile(line, flow_m3_s, 0.0, speeds, viscosity_m2_s)
    return SteadyPoint(
        flow_m3_s=flow_m3_s,
        viscosity_m2_s=viscosity_m2_s,
        speeds=speeds,
        rises_bar=tuple(float(r / BAR) for r in split.rises_pa),
        suction_bar=prof.suction_bar,
        discharge_bar=prof.discharge_bar,
        min_line_bar=prof.min_line_bar,
        feasible=split.feasible,
        margin_bar=split.margin_pa / BAR,
        binding=split.binding,
        power_kw=tuple(
            station_power_w(s, r, flow_m3_s, rho) / 1e3 for r, s in zip(split.rises_pa, p.stations, strict=True)
        ),
    )


def _band_margin_pa(line: Line, flow_m3_s: float, viscosity_m2_s: float, suction_margin_bar: float) -> float:
    """Twice the largest smallest margin of any split (the band's width with two stations); -1e12 if a fixed row breaks."""
    width = 2.0 * largest_margin_pa(rise_set(line, flow_m3_s, viscosity_m2_s, suction_margin_bar))
    return width if math.isfinite(width) else -1e12


def feasible_flow_range(
    line: Line, viscosity_m2_s: float, suction_margin_bar: float = 0.5, q_max: float = 3.0, samples: int = 300
) -> tuple[float, float]:
    """Lowest and highest steady flow that every station running can hold within every limit. [m^3/s]

    Below the range a downstream station at its minimum speed already adds too
    much (or the delivery section falls under P_min); above it a speed or
    pressure ceiling binds. Raises ``ValueError`` when no flow is feasible.
    """
    grid = [q_max * (i + 1) / samples for i in range(samples)]
    ok = [q for q in grid if _band_margin_pa(line, q, viscosity_m2_s, suction_margin_bar) >= 0.0]
    if not ok:
        raise ValueError("no steady flow meets every limit with every station running")
    step = q_max / samples
    fn = lambda q: _band_margin_pa(line, q, viscosity_m2_s, suction_margin_bar)  # noqa: E731
    lo = ok[0] if ok[0] <= step else bisect(fn, ok[0], ok[0] - step, tol=1e-9)
    hi = ok[-1] if ok[-1] >= q_max else bisect(fn, ok[-1], ok[-1] + step, tol=1e-9)
    return lo, hi


def max_feasible_flow(line: Line, viscosity_m2_s: float, suction_margin_bar: float = 0.5) -> float:
    """Largest steady flow for which some split meets every limit. [m^3/s]"""
    return feasible_flow_range(line, viscosity_m2_s, suction_margin_bar)[1]
