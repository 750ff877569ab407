"""The load split among N stations in series at one steady flow.

At a steady flow every pressure on the line is affine in the stations' pressure rises r (one per station):
a node's pressure is its rise-free value (the inlet pressure less friction and lift from the head) plus
the rises of the stations upstream of it. So every limit is one linear row of r, and the rises that
hold the flow within every limit are a polytope

    A r <= b,    sum(r) = total (the rise the balance (12) needs at this flow).

A row of this set (:class:`RiseSet`) is a station's speed range, its pressure-rise limit, its suction
minimum, or one pipe section's line-pressure minimum and maximum. The rows of the last section involve
the sum of all rises: the split cannot move them, the flow alone decides them.

A split rule picks one point of the set:

- ``centre``: the largest smallest margin, in Pa, to every limit the split can move (the Chebyshev
  centre of the set); ties go to the point closest to equal rises. With two stations this is the middle
  of the first station's feasible band.
- ``upstream`` / ``downstream``: the head station (or the tail station) loaded as far as allowed, then
  the next one, and so on.
- ``energy``: the least total electric power, sum of rho g Q H_k / (eta_pump,k eta_drive,k), with the
  pumps' efficiency curves (``PumpCurve.efficiency``).

With two stations the set is an interval of the head station's rise and every rule is solved in closed
form (``energy`` by a scan and a bounded scalar search); with more, by linear programs (HiGHS, through
scipy) and SLSQP.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linprog, minimize, minimize_scalar

from oilline.config import Station
from oilline.hydraulics.line import BAR, Line
from oilline.hydraulics.pump import speed_for_pressure_rise, station_pressure_rise_pa

__all__ = [
    "SplitRule",
    "RiseSet",
    "Split",
    "rise_set",
    "choose_split",
    "largest_margin_pa",
    "station_power_w",
    "split_power_w",
]

SplitRule = Literal["centre", "upstream", "downstream", "energy"]

_ENERGY_SCAN_POINTS = 65


@dataclass(frozen=True)
class RiseSet:
    """The station rises that hold one steady flow within every limit: ``lhs @ r <= rhs``, ``sum(r) = total``. [Pa]"""

    flow_m3_s: float
    total_pa: float
    lhs: NDArray[np.float64]
    """One row per limit, one column per station; entries 0, 1 or -1."""
    rhs: NDArray[np.float64]
    names: tuple[str, ...]

    @property
    def stations(self) -> int:
        return self.lhs.shape[1]

    def reduced(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The rows in the first N-1 rises, the last one eliminated by the sum: ``lhs' @ r[:-1] <= rhs'``."""
        last = self.lhs[:, -1]
        return self.lhs[:, :-1] - last[:, None], self.rhs - last * self.total_pa

    def slack_pa(self, rises) -> NDArray[np.float64]:
        """Every row's margin at a split (negative: the limit is broken). [Pa]"""
        return self.rhs - self.lhs @ np.asarray(rises, dtype=float)


@dataclass(frozen=True)
class Split:
    """A chosen split of the rises. [Pa]"""

    rises_pa: tuple[float, ...]
    feasible: bool
    margin_pa: float
    """Smallest margin to any limit the split can move; negative when the set is empty."""
    binding: str
    """The limits that bound the choice, for reports."""


def rise_set(line: Line, flow_m3_s: float, viscosity_m2_s: float, suction_margin_bar: float = 0.0) -> RiseSet:
    """Every limit as a row of the station rises at a steady flow (see the module's docstring)."""
    p = line.pipeline
    lim = line.limits
    rho = p.density_kg_m3
    stations = p.stations
    count = len(stations)
    grad = line.friction_gradient_pa_m(flow_m3_s, viscosity_m2_s)
    total = grad * p.length_m + line.static_back_pressure_pa
    base = line.rise_free_pressure_pa(grad)
    dp_max = lim.station_dp_max_mpa * 1e6
    p_min = lim.line_pressure_min_bar * BAR
    p_max = lim.pressure_max_bar * BAR
    index = line.station_index
    rows: list[NDArray[np.float64]] = []
    rhs: list[float] = []
    names: list[str] = []

    def add(coef: NDArray[np.float64], bound: float, name: str) -> None:
        rows.append(coef)
        rhs.append(bound)
        names.append(name)

    for k, st in enumerate(stations):
        own = np.zeros(count)
        own[k] = 1.0
        add(-own, -station_pressure_rise_pa(st.speed_min, flow_m3_s, st.pump, rho), f"{st.name} speed min")
        add(own, station_pressure_rise_pa(st.speed_max, flow_m3_s, st.pump, rho), f"{st.name} speed max")
        add(own, dp_max, f"{st.name} dP max")
        upstream = (np.arange(count) < k).astype(float)
        if k > 0 and st.suction_pressure_min_bar is not None:
            floor = (st.suction_pressure_min_bar + suction_margin_bar) * BAR
            add(-upstream, float(base[index[k]]) - floor, f"{st.name} suction")
        # The section from this station's discharge to the next station's suction.
        through = (np.arange(count) <= k).astype(float)
        end = index[k + 1] if k + 1 < count else len(base)
        section = slice(index[k], end)
        nxt = stations[k + 1].name if k + 1 < count else "the delivery point"
        add(through, p_max - float(base[section].max()), f"{st.name} P_max (line to {nxt})")
        mask = line.p_min_mask[section]
        if mask.any():
            add(-through, float(base[section][mask].min()) - p_min, f"line P_min {st.name} to {nxt}")
    return RiseSet(flow_m3_s, float(total), np.array(rows), np.array(rhs), tuple(names))


def station_power_w(station: Station, rise_pa: float, flow_m3_s: float, density_kg_m3: float) -> float:
    """Electric power a station draws to add ``rise_pa`` at ``flow_m3_s``: hydraulic power over pump and drive efficiency. [W]"""
    if rise_pa <= 0.0 or flow_m3_s <= 0.0:
        return 0.0
    speed = speed_for_pressure_rise(rise_pa, flow_m3_s, station.pump, density_kg_m3)
    eta = station.pump.efficiency(speed, flow_m3_s) * station.drive_efficiency
    return flow_m3_s * rise_pa / eta


def split_power_w(line: Line, rises_pa, flow_m3_s: float) -> float:
    """Total electric power of a split. [W]"""
    rho = line.pipeline.density_kg_m3
    return sum(
        station_power_w(st, float(r), flow_m3_s, rho) for st, r in zip(line.pipeline.stations, rises_pa, strict=True)
    )


def choose_split(line: Line, rs: RiseSet, rule: SplitRule) -> Split:
    """The split ``rule`` picks in ``rs``; the nearest one (marked infeasible) when the set is empty."""
    if rs.stations == 1:
        slack = rs.slack_pa([rs.total_pa])
        worst = int(np.argmin(slack))
        return Split((rs.total_pa,), bool(slack[worst] >= 0.0), float(slack[worst]), rs.names[worst])
    if rs.stations == 2:
        return _interval_split(line, rs, rule)
    return _polytope_split(line, rs, rule)


def largest_margin_pa(rs: RiseSet) -> float:
    """The largest smallest margin any split has to the limits it can move (negative: the set is empty); -inf when
    a row the split cannot move is broken. [Pa]"""
    if rs.stations == 1:
        return float(rs.slack_pa([rs.total_pa]).min())
    if rs.stations == 2:
        lo, hi, _, _ = _interval(rs)
        return 0.5 * (hi - lo) if math.isfinite(hi - lo) else -math.inf
    coef, bound, fixed, _ = _movable(rs)
    if not np.all(fixed >= 0.0):
        return -math.inf
    return _chebyshev_radius(rs, coef, bound)


def _chebyshev_radius(rs: RiseSet, coef, bound) -> float:
    """max t with every movable row's margin >= t (variables y = r[:-1], t)."""
    dims = coef.shape[1]
    lp = linprog(
        c=np.r_[np.zeros(dims), -1.0],
        A_ub=np.c_[coef, np.ones(len(coef))],
        b_ub=bound,
        bounds=[(None, None)] * (dims + 1),
        method="highs",
    )
    if lp.status != 0:
        raise ValueError(f"the split's linear program failed at {rs.flow_m3_s} m3/s: {lp.message}")
    return float(lp.x[-1])


# Two stations: an interval of the head station's rise ---------------------------------------------


def _interval(rs: RiseSet) -> tuple[float, float, str, str]:
    """[lo, hi] of the head station's rise, and the limits that set each end (hi = -inf: a fixed row is broken)."""
    coef, bound = rs.reduced()
    lo, hi = -math.inf, math.inf
    lo_name = hi_name = ""
    for c, b, name in zip(coef[:, 0], bound, rs.names, strict=True):
        if c > 0.0:
            v = b / c
            if v < hi:
                hi, hi_name = v, name
        elif c < 0.0:
            v = b / c
            if v > lo:
                lo, lo_name = v, name
    for c, b, name in zip(coef[:, 0], bound, rs.names, strict=True):
        if c == 0.0 and b < 0.0:
            hi, hi_name = -math.inf, name
            break
    return lo, hi, lo_name, hi_name


def _interval_split(line: Line, rs: RiseSet, rule: SplitRule) -> Split:
    lo, hi, lo_name, hi_name = _interval(rs)
    feasible = bool(lo <= hi)
    binding = f"{lo_name} / {hi_name}"
    if not feasible:
        r1 = lo if math.isfinite(lo) else 0.5 * rs.total_pa
    elif rule == "centre":
        r1 = 0.5 * (lo + hi)
    elif rule == "upstream":
        r1 = hi
    elif rule == "downstream":
        r1 = lo
    else:
        r1 = _least_power_on_interval(line, rs, lo, hi)
    margin = 0.5 * (hi - lo) if math.isfinite(hi - lo) else -math.inf
    return Split((float(r1), float(rs.total_pa - r1)), feasible, margin, binding)


def _least_power_on_interval(line: Line, rs: RiseSet, lo: float, hi: float) -> float:
    """The head station's rise of least total power on [lo, hi]: a scan for the best basin, then Brent in it."""
    if hi - lo <= 0.0:
        return lo

    def power(r1: float) -> float:
        return split_power_w(line, (r1, rs.total_pa - r1), rs.flow_m3_s)

    grid = np.linspace(lo, hi, _ENERGY_SCAN_POINTS)
    values = [power(float(r)) for r in grid]
    best = int(np.argmin(values))
    a, b = float(grid[max(best - 1, 0)]), float(grid[min(best + 1, len(grid) - 1)])
    res = minimize_scalar(power, bounds=(a, b), method="bounded", options={"xatol": 1e-6 * max(hi - lo, 1.0)})
    return float(res.x) if res.success and power(float(res.x)) <= values[best] else float(grid[best])


# Three stations and more: a polytope ------------------------------------------------------------------


def _movable(rs: RiseSet) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """The rows the split moves, and the fixed rows' reduced bounds (rows of the last section)."""
    coef, bound = rs.reduced()
    moves = np.any(coef != 0.0, axis=1)
    return coef[moves], bound[moves], bound[~moves], moves


def _polytope_split(line: Line, rs: RiseSet, rule: SplitRule) -> Split:
    coef, bound, fixed, moves = _movable(rs)
    dims = coef.shape[1]
    fixed_ok = bool(np.all(fixed >= 0.0))
    radius = _chebyshev_radius(rs, coef, bound)
    feasible = fixed_ok and radius >= 0.0
    y = _closest_to_equal(rs, coef, bound, radius)
    if feasible and rule == "upstream":
        y = _lexicographic(coef, bound, y, range(dims + 1), rs.total_pa)
    elif feasible and rule == "downstream":
        y = _lexicographic(coef, bound, y, range(dims, -1, -1), rs.total_pa)
    elif feasible and rule == "energy":
        y = _least_power_in_polytope(line, rs, coef, bound, y)
    rises = (*map(float, y), float(rs.total_pa - y.sum()))
    slack = rs.slack_pa(rises)
    order = np.argsort(slack[moves])
    binding = "; ".join(np.asarray(rs.names)[moves][order[:dims]])
    if not fixed_ok:
        binding = "; ".join(n for n, s, m in zip(rs.names, slack, moves, strict=True) if not m and s < 0.0)
    return Split(rises, feasible, radius if fixed_ok else -math.inf, binding)


def _closest_to_equal(rs: RiseSet, coef, bound, radius: float) -> NDArray[np.float64]:
    """Among the points with every margin >= ``radius``, the one closest to equal rises (the centre's tie-break)."""
    dims = coef.shape[1]
    target = np.full(dims + 1, rs.total_pa / (dims + 1))
    floor = radius - 1e-9 * max(abs(radius), BAR)
    scale = BAR

    def distance(y):
        r = np.r_[y, rs.total_pa - y.sum()] - target
        return float(r @ r) / scale**2

    def gradient(y):
        r = np.r_[y, rs.total_pa - y.sum()] - target
        return 2.0 * (r[:-1] - r[-1]) / scale**2

    start = _chebyshev_point(coef, bound, radius)
    res = minimize(
        distance, start, jac=gradient, method="SLSQP",
        constraints=[{"type": "ineq", "fun": lambda y: (bound - coef @ y - floor) / scale, "jac": lambda y: -coef / scale}],
        options={"ftol": 1e-14, "maxiter": 200},
    )
    y = res.x if res.success and np.all(bound - coef @ res.x >= floor - 1e-6 * scale) else start
    return np.asarray(y, dtype=float)


def _chebyshev_point(coef, bound, radius: float) -> NDArray[np.float64]:
    """A point with every margin at least ``radius`` (the LP's own answer, re-solved for determinism)."""
    dims = coef.shape[1]
    lp = linprog(np.zeros(dims), A_ub=coef, b_ub=bound - radius, bounds=[(None, None)] * dims, method="highs")
    return np.asarray(lp.x, dtype=float)


def _lexicographic(coef, bound, start, order, total: float) -> NDArray[np.float64]:
    """Load the stations in ``order`` as far as the rows allow, one after the other (one LP each)."""
    dims = coef.shape[1]
    a_ub, b_ub = coef.copy(), bound.copy()
    y = start
    for k in order:
        # Station k's rise: y_k for k < dims, total - sum(y) for the last.
        c = -np.eye(dims)[k] if k < dims else np.ones(dims)
        lp = linprog(c, A_ub=a_ub, b_ub=b_ub, bounds=[(None, None)] * dims, method="highs")
        if lp.status != 0:
            break
        y = np.asarray(lp.x, dtype=float)
        best = float(c @ y)
        # Keep it: c @ y <= best (a hair of slack so the next LP stays feasible).
        a_ub = np.vstack([a_ub, c])
        b_ub = np.r_[b_ub, best + 1e-9 * max(abs(best), BAR)]
    return y


def _least_power_in_polytope(line: Line, rs: RiseSet, coef, bound, start) -> NDArray[np.float64]:
    """The split of least total power: SLSQP (in bar) from the centre and from each station loaded first."""

    def power_mw(z):
        y = z * BAR
        return split_power_w(line, (*y, rs.total_pa - y.sum()), rs.flow_m3_s) / 1e6

    dims = coef.shape[1]
    starts = [start] + [_lexicographic(coef, bound, start, [k], rs.total_pa) for k in range(dims + 1)]
    best, best_power = start, power_mw(start / BAR)
    rows = {"type": "ineq", "fun": lambda z: bound / BAR - coef @ z, "jac": lambda z: -coef}
    for y0 in starts:
        candidates = [y0]
        res = minimize(power_mw, y0 / BAR, method="SLSQP", constraints=[rows], options={"ftol": 1e-12, "maxiter": 300})
        candidates.append(np.asarray(res.x, dtype=float) * BAR)
        for y in candidates:
            if np.all(bound - coef @ y >= -1e-3) and power_mw(y / BAR) < best_power:
                best, best_power = y, power_mw(y / BAR)
    return best
