"""Steady states of the lumped line: speeds -> flow, and flow -> speeds under the limits.

The load split between two stations in series is not free: NPS-2 suction
(and the line upstream of it) set a floor on what NPS-1 must deliver, the
speed range of NPS-2 and both stations' pressure limits set ceilings. The
feasible band of NPS-1's pressure rise is computed exactly here, and a rule
picks a point in it (see ``physics-check.md``, consequence 2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from oilline.hydraulics.line import BAR, Line, driving_pressure_pa, pressure_profile
from oilline.hydraulics.pump import speed_for_pressure_rise, station_pressure_rise_pa

__all__ = [
    "SplitRule",
    "SteadyPoint",
    "steady_flow",
    "rise_band_pa",
    "steady_point_for_flow",
    "feasible_flow_range",
    "max_feasible_flow",
    "bisect",
]

SplitRule = Literal["centre", "upstream", "downstream"]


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
    speeds: tuple[float, float]
    rises_bar: tuple[float, float]
    nps1_rise_band_bar: tuple[float, float]
    suction_bar: tuple[float, ...]
    discharge_bar: tuple[float, ...]
    min_line_bar: float
    feasible: bool
    binding: str
    """Which limit bounds the band from below and from above, for reports."""


def _require_two(line: Line) -> None:
    if len(line.pipeline.stations) != 2:
        raise ValueError("the load split is defined for a line with exactly two stations")


def rise_band_pa(
    line: Line, flow_m3_s: float, viscosity_m2_s: float, suction_margin_bar: float = 0.0
) -> tuple[float, float, float, str]:
    """Feasible band [lo, hi] of NPS-1's pressure rise at a steady flow, and the total rise needed.

    Returns ``(lo, hi, total, binding)``; the band is empty (lo > hi) when no
    split meets every limit at this flow. [Pa]
    """
    _require_two(line)
    p = line.pipeline
    lim = line.limits
    rho = p.density_kg_m3
    s1, s2 = p.stations
    grad = line.friction_gradient_pa_m(flow_m3_s, viscosity_m2_s)
    total = grad * p.length_m + line.static_back_pressure_pa
    p_in = p.inlet_pressure_bar * BAR
    i2 = line.station_index[1]
    x, z = line.x_m, line.z_m
    # Pressure on segment 1 is p_in + r1 - grad x - rho g (z - z0): each node gives a floor on r1.
    seg1 = slice(0, i2)
    need_seg1 = lim.line_pressure_min_bar * BAR - p_in + grad * x[seg1] + line.rho_g * (z[seg1] - z[0])
    mask1 = line.p_min_mask[seg1]
    lows = {"line P_min upstream of NPS-2": float(need_seg1[mask1].max()) if mask1.any() else -math.inf}
    drop1 = grad * x[i2] + line.rho_g * (z[i2] - z[0])
    if s2.suction_pressure_min_bar is not None:
        lows["NPS-2 suction"] = (s2.suction_pressure_min_bar + suction_margin_bar) * BAR - p_in + drop1
    rmin = [station_pressure_rise_pa(s.speed_min, flow_m3_s, s.pump, rho) for s in (s1, s2)]
    rmax = [station_pressure_rise_pa(s.speed_max, flow_m3_s, s.pump, rho) for s in (s1, s2)]
    dp_max = lim.station_dp_max_mpa * 1e6
    lows["NPS-1 speed min"] = rmin[0]
    lows["NPS-2 speed max"] = total - rmax[1]
    lows["NPS-2 dP max"] = total - dp_max
    highs = {
        "NPS-1 speed max": rmax[0],
        "NPS-1 dP max": dp_max,
        "NPS-1 P_max": lim.pressure_max_bar * BAR - p_in,
        "NPS-2 speed min": total - rmin[1],
    }
    lo_name = max(lows, key=lows.__getitem__)
    hi_name = min(highs, key=highs.__getitem__)
    lo, hi = float(lows[lo_name]), float(highs[hi_name])
    # Split-independent limits: NPS-2 discharge and segment 2 depend on the flow alone.
    seg2 = slice(i2, None)
    p_seg2 = p.tank_pressure_bar * BAR + grad * (p.length_m - x[seg2]) + line.rho_g * (z[-1] - z[seg2])
    mask2 = line.p_min_mask[seg2]
    if p_seg2[0] > lim.pressure_max_bar * BAR:
        hi, hi_name = -math.inf, "NPS-2 P_max"
    if mask2.any() and p_seg2[mask2].min() < lim.line_pressure_min_bar * BAR:
        hi, hi_name = -math.inf, "line P_min downstream of NPS-2"
    return lo, hi, float(total), f"{lo_name} / {hi_name}"


def steady_point_for_flow(
    line: Line,
    flow_m3_s: float,
    viscosity_m2_s: float,
    rule: SplitRule = "centre",
    suction_margin_bar: float = 0.5,
) -> SteadyPoint:
    """Speeds that hold a steady flow, split between the stations by ``rule`` inside the feasible band.

    ``centre`` takes the middle of the band (largest margin to both ends),
    ``upstream`` loads NPS-1 as far as allowed, ``downstream`` NPS-2. If the
    band is empty, the point is marked infeasible and the nearest split is
    returned (clipped to the speed range), so callers can still report it.
    """
    p = line.pipeline
    rho = p.density_kg_m3
    lo, hi, total, binding = rise_band_pa(line, flow_m3_s, viscosity_m2_s, suction_margin_bar)
    feasible = bool(lo <= hi)
    if feasible:
        r1 = {"centre": 0.5 * (lo + hi), "upstream": hi, "downstream": lo}[rule]
    else:
        r1 = lo if math.isfinite(lo) else 0.5 * total
    r2 = total - r1
    s1, s2 = p.stations
    n1 = speed_for_pressure_rise(r1, flow_m3_s, s1.pump, rho)
    n2 = speed_for_pressure_rise(r2, flow_m3_s, s2.pump, rho)
    n1 = min(max(n1, s1.speed_min), s1.speed_max)
    n2 = min(max(n2, s2.speed_min), s2.speed_max)
    prof = pressure_profile(line, flow_m3_s, 0.0, (n1, n2), viscosity_m2_s)
    return SteadyPoint(
        flow_m3_s=flow_m3_s,
        viscosity_m2_s=viscosity_m2_s,
        speeds=(n1, n2),
        rises_bar=(float(r1 / BAR), float(r2 / BAR)),
        nps1_rise_band_bar=(lo / BAR, hi / BAR),
        suction_bar=prof.suction_bar,
        discharge_bar=prof.discharge_bar,
        min_line_bar=prof.min_line_bar,
        feasible=feasible,
        binding=binding,
    )


def _band_margin_pa(line: Line, flow_m3_s: float, viscosity_m2_s: float, suction_margin_bar: float) -> float:
    lo, hi, _, _ = rise_band_pa(line, flow_m3_s, viscosity_m2_s, suction_margin_bar)
    width = hi - lo
    return width if math.isfinite(width) else -1e12


def feasible_flow_range(
    line: Line, viscosity_m2_s: float, suction_margin_bar: float = 0.5, q_max: float = 3.0, samples: int = 300
) -> tuple[float, float]:
    """Lowest and highest steady flow that both stations running can hold within every limit. [m^3/s]

    Below the range NPS-2 at its minimum speed already adds too much (or the
    delivery section falls under P_min); above it a speed or pressure ceiling
    binds. Raises ``ValueError`` when no flow is feasible.
    """
    grid = [q_max * (i + 1) / samples for i in range(samples)]
    ok = [q for q in grid if _band_margin_pa(line, q, viscosity_m2_s, suction_margin_bar) >= 0.0]
    if not ok:
        raise ValueError("no steady flow meets every limit with both stations running")
    step = q_max / samples
    fn = lambda q: _band_margin_pa(line, q, viscosity_m2_s, suction_margin_bar)  # noqa: E731
    lo = ok[0] if ok[0] <= step else bisect(fn, ok[0], ok[0] - step, tol=1e-9)
    hi = ok[-1] if ok[-1] >= q_max else bisect(fn, ok[-1], ok[-1] + step, tol=1e-9)
    return lo, hi


def max_feasible_flow(line: Line, viscosity_m2_s: float, suction_margin_bar: float = 0.5) -> float:
    """Largest steady flow for which some split meets every limit. [m^3/s]"""
    return feasible_flow_range(line, viscosity_m2_s, suction_margin_bar)[1]
