"""Station line-ups: which stations run, and the steady flows each line-up can hold within every limit.

A line-up is a set of running stations; the others pass the flow through
their bypass check valves (no rise). At a steady flow Q and viscosity nu
the rises must sum to the friction over the line plus the static back
pressure, and every pressure is affine in the rises:

    P(x) = P_in + sum_{k upstream of x} r_k - G(Q, nu) x - rho g (z(x) - z_0),

with G the friction gradient. A flow is feasible for a line-up when some
rises, each within its station's speed range, keep every running
station's discharge below P_max, its rise below dP max and its suction
above its minimum (with a margin), and the line within [P_min, P_max] on
the route. One running station has a single rise, two have one free rise
(their sum is fixed): both checks are intervals, vectorised over the flow
grid, and take microseconds, so a range is computed inside a cycle even at
60x real time. With three or more, every limit still bounds one prefix sum
of the rises (the stations are in series) or one rise, so the reachable
values of each prefix sum are an interval carried from the head station to
the last (``_chain_feasible``): exact, vectorised over the flows, and the
same set as the linear program's (a test checks it). The split the line-up
map hands the PID is the linear program's optimum (HiGHS,
``scipy.optimize.linprog``), the split with the largest margin to its
nearest limit.

Computed per 5 % of viscosity and cached in the process.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linprog

from oilline.config import G_M_S2, PlantConfig
from oilline.hydraulics.friction import friction_gradient_array_pa_m
from oilline.hydraulics.line import Line
from oilline.hydraulics.pump import speed_for_pressure_rise
from oilline.hydraulics.steady import steady_flow

__all__ = ["Lineup", "LineupRange", "LineupAnalysis", "LineupMap", "lineup_name"]

BAR = 1e5
_SHARED: dict[tuple, dict] = {}
VISCOSITY_BUCKET = 1.05
"""Feasible ranges are computed once per 5 % of viscosity."""
Lineup = tuple[int, ...]
"""Indices of the running stations, ascending."""


def lineup_name(names: Sequence[str], lineup: Lineup) -> str:
    """``NPS1+NPS2``, ``NPS1``; ``none`` for the empty line-up."""
    return "+".join(names[k] for k in lineup) or "none"


@dataclass(frozen=True)
class LineupRange:
    """The steady flows a line-up holds within every limit at one viscosity."""

    lineup: Lineup
    name: str
    flow_min_m3_s: float
    flow_max_m3_s: float

    def contains(self, flow_m3_s: float, tol: float = 1e-9) -> bool:
        return self.flow_min_m3_s - tol <= flow_m3_s <= self.flow_max_m3_s + tol

    def clip(self, flow_m3_s: float) -> float:
        return min(max(flow_m3_s, self.flow_min_m3_s), self.flow_max_m3_s)


class LineupAnalysis:
    """Feasible steady flow ranges and operating points of every line-up of a line. Pure."""

    def __init__(self, plant: PlantConfig, suction_margin_bar: float = 0.5, pressure_margin_bar: float = 0.3,
                 flow_step_m3_s: float = 0.005):
        self.plant = plant
        self.line = Line.from_config(plant)
        p = plant.pipeline
        lim = plant.limits
        self.names = [s.name for s in p.stations]
        self.n = len(p.stations)
        self._rho_g = p.density_kg_m3 * G_M_S2
        self._x = self.line.x_m
        self._static = self.line.static_back_pressure_pa / BAR
        self._length = p.length_m
        self._station_x = np.array([s.position_km * 1e3 for s in p.stations])
        self._idx = np.array(self.line.station_index)
        self._mask = np.asarray(self.line.p_min_mask, dtype=bool)
        self._p_max = lim.pressure_max_bar - pressure_margin_bar
        self._dp_max = lim.station_dp_max_mpa * 10.0 - pressure_margin_bar
        self._p_min = lim.line_pressure_min_bar
        self._s_min = [None if s.suction_pressure_min_bar is None else s.suction_pressure_min_bar + suction_margin_bar
                       for s in p.stations]
        self._curves = [s.pump for s in p.stations]
        self._n_min = np.array([s.speed_min for s in p.stations])
        self._n_max = np.array([s.speed_max for s in p.stations])
        self.flow_step = flow_step_m3_s
        q_cap = max(math.sqrt(c.a0_m / c.a1_s2_m5) * n if c.a1_s2_m5 > 0 else 5.0
                    for c, n in zip(self._curves, self._n_max, strict=True))
        self._q_grid = np.arange(flow_step_m3_s, min(q_cap, 5.0), flow_step_m3_s)
        # upstream[i, k]: station k's rise counts at node i (its discharge side and beyond).
        self._upstream = (self._station_x[None, :] <= self._x[:, None] + 1e-6).astype(float)
        # Shared by every analysis of the same line and margins in this process: a campaign's runs (and a
        # controller's restarts) compute each line-up's range at a viscosity once.
        key = (plant.model_dump_json(), float(suction_margin_bar), float(pressure_margin_bar), float(flow_step_m3_s))
        shared = _SHARED.setdefault(key, {"ranges": {}, "maps": {}})
        self._cache: dict[tuple[Lineup, float], LineupRange | None] = shared["ranges"]
        self.range_cache = self._cache
        self.map_cache: dict[tuple[Lineup, int, int], tuple[NDArray, NDArray]] = shared["maps"]
        self._rows_cache: dict[Lineup, tuple[NDArray, NDArray, NDArray]] = {}
        self._chain_cache: dict[Lineup, tuple[NDArray, ...]] = {}

    def lineups(self) -> list[Lineup]:
        """Every non-empty line-up, the full one first, then by size."""
        out = []
        for size in range(self.n, 0, -1):
            out += list(itertools.combinations(range(self.n), size))
        return out

    def _friction_bar_m(self, q: NDArray, nu: float) -> NDArray:
        p = self.plant.pipeline
        return friction_gradient_array_pa_m(q, nu, p.diameter_m, p.roughness_m, p.density_kg_m3) / BAR

    def _rise_bounds_bar(self, k: int, q: float) -> tuple[float, float]:
        c = self._curves[k]
        lo = max(c.a0_m * self._n_min[k] ** 2 - c.a1_s2_m5 * q * q, 0.0) * self._rho_g / BAR
        hi = max(c.a0_m * self._n_max[k] ** 2 - c.a1_s2_m5 * q * q, 0.0) * self._rho_g / BAR
        return lo, hi

    # ---------------------------------------------------------------- one flow
    def point(self, lineup: Lineup, flow_m3_s: float, viscosity_m2_s: float) -> tuple[float, ...] | None:
        """Speeds of every station (0 off the line-up) holding ``flow_m3_s`` with the largest margin; None if
        no split holds every limit."""
        lineup = tuple(lineup)
        res = (self._solve_pair(lineup, flow_m3_s, viscosity_m2_s) if len(lineup) == 2
               else self._solve(lineup, flow_m3_s, viscosity_m2_s))
        return None if res is None else res[1]

    def _rows(self, lineup: Lineup) -> tuple[NDArray, NDArray, NDArray]:
        """Every limit of a line-up as rows ``A r <= const + S @ base``: ``r`` the running stations' rises,
        ``base`` the pressure at each node without any rise (it alone depends on the flow)."""
        key = tuple(lineup)
        if key not in self._rows_cache:
            m, nodes = len(lineup), len(self._x)
            up = self._upstream[:, list(lineup)]
            A, S, const = [], [], []

            def row(a: NDArray, s_node: int | None, s_sign: float, c: float) -> None:
                s_row = np.zeros(nodes)
                if s_node is not None:
                    s_row[s_node] = s_sign
                A.append(a)
                S.append(s_row)
                const.append(c)

            for j, k in enumerate(lineup):
                i = int(self._idx[k])
                row(up[i], i, -1.0, self._p_max)  # discharge of k <= P_max
                row(np.eye(m)[j], None, 0.0, self._dp_max)  # rise of k <= dP max
                s_min = self._s_min[k]
                if s_min is not None and k > 0:
                    row(-(up[i] - np.eye(m)[j]), i, 1.0, -s_min)  # suction of k >= its minimum
            for node in np.flatnonzero(self._mask):
                row(-up[node], int(node), 1.0, -self._p_min)  # line >= P_min on the route
            for i in range(nodes):
                row(up[i], i, -1.0, self._p_max)  # line <= P_max everywhere
            self._rows_cache[key] = (np.array(A), np.array(S), np.array(const))
        return self._rows_cache[key]

    def _base_bar(self, q: NDArray, nu: float) -> tuple[NDArray, NDArray]:
        """(pressure at every node without any rise [nodes x flows], the rises' sum each flow needs)."""
        g = self._friction_bar_m(q, nu)
        return self.line.rise_free_pressure_pa(g * BAR) / BAR, g * self._length + self._static

    def _solve(self, lineup: Lineup, q: float, nu: float) -> tuple[float, tuple[float, ...]] | None:
        """(margin [bar], speeds) of the max-min-margin split at flow q, or None if infeasible."""
        if not lineup or q <= 0.0:
            return None
        base, total = self._base_bar(np.array([q]), nu)
        A, S, const = self._rows(lineup)
        m = len(lineup)
        # Variables [r_k for k in lineup] + [t]; maximise t: every limit holds with margin t (bar).
        a_ub = np.hstack([A, np.ones((len(A), 1))])
        b_ub = const + S @ base[:, 0]
        bounds = [self._rise_bounds_bar(k, q) for k in lineup] + [(None, 50.0)]
        c = np.zeros(m + 1)
        c[-1] = -1.0
        a_eq = np.zeros((1, m + 1))
        a_eq[0, :m] = 1.0
        try:
            res = linprog(c, A_ub=a_ub, b_ub=b_ub, A_eq=a_eq, b_eq=[float(total[0])], bounds=bounds,
                          method="highs")
        except ValueError:
            return None
        if not res.success or res.x[-1] < 0.0:
            return None
        return float(res.x[-1]), self._speeds(lineup, res.x[:m], q)

    def _speeds(self, lineup: Lineup, rises_bar, q: float) -> tuple[float, ...]:
        speeds = [0.0] * self.n
        rho = self.plant.pipeline.density_kg_m3
        for j, k in enumerate(lineup):
            speeds[k] = min(max(speed_for_pressure_rise(float(rises_bar[j]) * BAR, q, self._curves[k], rho),
                                float(self._n_min[k])), float(self._n_max[k]))
        return tuple(speeds)

    def _solve_pair(self, lineup: Lineup, q: float, nu: float) -> tuple[float, tuple[float, ...]] | None:
        """The linear program's answer for two running stations without a solver: with the sum fixed, the
        margin is a concave piecewise-linear function of the first rise (the smallest slack over every
        limit), maximised over the rise's interval by golden-section search. Unlike the solver's vertex, a
        tie is broken by the centre of the best splits."""
        if q <= 0.0:
            return None
        base, total = self._base_bar(np.array([q]), nu)
        A, S, const = self._rows(lineup)
        b = const + S @ base[:, 0]
        a = A[:, 0] - A[:, 1]
        rhs = b - A[:, 1] * float(total[0])
        (lo0, hi0), (lo1, hi1) = self._rise_bounds_bar(lineup[0], q), self._rise_bounds_bar(lineup[1], q)
        lower, upper = max(lo0, total[0] - hi1), min(hi0, total[0] - lo1)
        if lower > upper + 1e-9:
            return None

        def margin(r1: float) -> float:
            return float(np.min(rhs - a * r1))

        inv_phi = (math.sqrt(5.0) - 1.0) / 2.0
        x0, x1 = lower, upper
        c, d = x1 - inv_phi * (x1 - x0), x0 + inv_phi * (x1 - x0)
        fc, fd = margin(c), margin(d)
        while x1 - x0 > 1e-9:
            if fc >= fd:
                x1, d, fd = d, c, fc
                c = x1 - inv_phi * (x1 - x0)
                fc = margin(c)
            else:
                x0, c, fc = c, d, fd
                d = x0 + inv_phi * (x1 - x0)
                fd = margin(d)
        t = margin(0.5 * (x0 + x1))
        if t < -1e-9:
            return None
        # Where the nearest limit does not depend on the split (a pressure below both stations), the best
        # margin holds on an interval of splits: take its centre, the split farthest from the other limits.
        hold = rhs - max(t, 0.0) + 1e-9
        pos, neg = a > 1e-12, a < -1e-12
        hi_t = min(upper, float(np.min(hold[pos] / a[pos]))) if np.any(pos) else upper
        lo_t = max(lower, float(np.max(hold[neg] / a[neg]))) if np.any(neg) else lower
        r1 = 0.5 * (lo_t + hi_t) if lo_t <= hi_t else 0.5 * (x0 + x1)
        t = min(margin(r1), 50.0)
        return t, self._speeds(lineup, (r1, float(total[0]) - r1), q)

    def _pair_feasible(self, lineup: Lineup, q: NDArray, nu: float) -> NDArray[np.bool_]:
        """Two running stations, every flow of ``q`` at once: the rises' sum is fixed, so the first rise
        alone is free and every limit is an interval on it; feasible where the intervals meet. The same
        set as the linear program's (margin >= 0), without a solver: microseconds, not a cycle's budget."""
        base, total = self._base_bar(q, nu)
        A, S, const = self._rows(lineup)
        b = const[:, None] + S @ base  # rows x flows
        a = A[:, 0] - A[:, 1]
        rhs = b - A[:, 1][:, None] * total[None, :]  # a r1 <= rhs
        k0, k1 = lineup
        c0, c1 = self._curves[k0], self._curves[k1]
        scale = self._rho_g / BAR
        lo0 = np.maximum(c0.a0_m * self._n_min[k0] ** 2 - c0.a1_s2_m5 * q * q, 0.0) * scale
        hi0 = np.maximum(c0.a0_m * self._n_max[k0] ** 2 - c0.a1_s2_m5 * q * q, 0.0) * scale
        lo1 = np.maximum(c1.a0_m * self._n_min[k1] ** 2 - c1.a1_s2_m5 * q * q, 0.0) * scale
        hi1 = np.maximum(c1.a0_m * self._n_max[k1] ** 2 - c1.a1_s2_m5 * q * q, 0.0) * scale
        lower = np.maximum(lo0, total - hi1)
        upper = np.minimum(hi0, total - lo1)
        pos, neg, zero = a > 1e-12, a < -1e-12, np.abs(a) <= 1e-12
        if np.any(pos):
            upper = np.minimum(upper, np.min(rhs[pos] / a[pos, None], axis=0))
        if np.any(neg):
            lower = np.maximum(lower, np.max(rhs[neg] / a[neg, None], axis=0))
        ok = lower <= upper + 1e-9
        if np.any(zero):
            ok &= np.all(rhs[zero] >= -1e-9, axis=0)
        return ok & (q > 0.0)

    # ---------------------------------------------------------------- the range
    @staticmethod
    def bucket(viscosity_m2_s: float) -> int:
        """The 5 % viscosity bucket the ranges and maps are computed for."""
        return round(math.log(viscosity_m2_s) / math.log(VISCOSITY_BUCKET))

    def feasible_range(self, lineup: Lineup, viscosity_m2_s: float) -> LineupRange | None:
        """The interval of steady flows the line-up holds within every limit, or None.

        Cached per 5 % of viscosity (computed at the bucket's centre): 5 % of
        viscosity moves a range's ends by well under 1 %, and a line-up
        decision needs no finer.
        """
        bucket = self.bucket(viscosity_m2_s)
        key = (tuple(lineup), bucket)
        if key not in self._cache:
            self._cache[key] = self._range(tuple(lineup), VISCOSITY_BUCKET**bucket)
        return self._cache[key]

    def cached_ranges(self, viscosity_m2_s: float) -> dict[Lineup, LineupRange | None] | None:
        """Every line-up's range at this viscosity if all are computed already, else None (computes nothing)."""
        bucket = self.bucket(viscosity_m2_s)
        keys = [(lu, bucket) for lu in self.lineups()]
        if not all(k in self._cache for k in keys):
            return None
        return {k[0]: self._cache[k] for k in keys}

    def ranges(self, viscosity_m2_s: float) -> dict[Lineup, LineupRange | None]:
        return {lu: self.feasible_range(lu, viscosity_m2_s) for lu in self.lineups()}

    def _range(self, lineup: Lineup, nu: float, solver: bool = False) -> LineupRange | None:
        """``solver``: two stations by the linear program too (bench/bench_lineup.py compares the two)."""
        q = self._q_grid
        step = 1
        if len(lineup) == 1:
            ok = self._single_feasible(lineup[0], q, nu)

            def feasible(x: float) -> bool:
                return bool(self._single_feasible(lineup[0], np.array([x]), nu)[0])
        elif len(lineup) == 2 and not solver:
            ok = self._pair_feasible(lineup, q, nu)

            def feasible(x: float) -> bool:
                return bool(self._pair_feasible(lineup, np.array([x]), nu)[0])
        elif len(lineup) == 2:
            # bench/bench_lineup.py: the linear program, a coarse scan (every 10th grid flow) and bisection.
            step = 10
            coarse = q[::step]
            ok_c = np.array([self._solve(lineup, float(x), nu) is not None for x in coarse])
            ok = np.zeros(len(q), dtype=bool)
            for i in np.flatnonzero(ok_c):
                ok[i * step] = True

            def feasible(x: float) -> bool:
                return self._solve(lineup, x, nu) is not None
        else:
            ok = self._chain_feasible(lineup, q, nu)

            def feasible(x: float) -> bool:
                return bool(self._chain_feasible(lineup, np.array([x]), nu)[0])
        idx = np.flatnonzero(ok)
        if len(idx) == 0:
            return None
        # The longest run of feasible flows, its ends refined by bisection.
        gaps = np.flatnonzero(np.diff(idx) > step) + 1
        run = max(np.split(idx, gaps), key=len)
        first, last = run[0], run[-1]
        lo = q[first] if first - step < 0 else _edge(feasible, q[first - step], q[first])
        hi = q[last] if last + step >= len(q) else _edge(feasible, q[last + step], q[last])
        return LineupRange(lineup, lineup_name(self.names, lineup), float(lo), float(hi))

    def _chain(self, lineup: Lineup) -> tuple[NDArray, ...]:
        """What each row of ``_rows`` bounds: the running stations are in series, so every row is a bound on one
        prefix sum of the rises, S_l = r_0 + ... + r_(l-1) (``prefix`` l >= 1, ``sign`` +1 upper, -1 lower), on
        one station's rise (``station`` j > 0, an upper bound), or on nothing (``prefix`` 0: a constant check); and
        the one node whose rise-free pressure it reads (``weight`` times it; 0 for none), with its constant."""
        key = tuple(lineup)
        if key in self._chain_cache:
            return self._chain_cache[key]
        A, S, const = self._rows(lineup)
        node = np.argmax(np.abs(S), axis=1)
        weight = S[np.arange(len(S)), node]
        if np.any(np.count_nonzero(S, axis=1) > 1):
            raise ValueError(f"a row of line-up {lineup} reads more than one node")
        prefix = np.full(len(A), -1)
        sign = np.zeros(len(A))
        station = np.full(len(A), -1)
        for i, a in enumerate(A):
            nz = np.flatnonzero(a)
            if len(nz) == 0:
                prefix[i] = 0
            elif len(nz) == 1 and a[nz[0]] > 0 and nz[0] > 0:
                station[i] = nz[0]
            elif np.array_equal(nz, np.arange(len(nz))) and np.all(a[nz] == a[0]):
                prefix[i], sign[i] = len(nz), float(np.sign(a[0]))
            else:  # not a chain: never built by _rows
                raise ValueError(f"row {i} of line-up {lineup} is not a bound on a prefix of the rises")
        out = (prefix, sign, station, node, weight, const)
        self._chain_cache[key] = out
        return out

    def _chain_feasible(self, lineup: Lineup, q: NDArray, nu: float) -> NDArray[np.bool_]:
        """Any number of running stations, every flow of ``q`` at once, without a solver.

        The rows bound prefix sums of the rises (``_chain``), each rise lies in its station's interval, and the
        last prefix sum is the balance's total: the reachable values of each prefix sum are an interval, carried
        forward (add the next station's interval, cut by that prefix's bounds). Feasible where every interval is
        non-empty and the last one holds the total: the same set as the linear program's (margin >= 0)."""
        base, total = self._base_bar(q, nu)
        prefix, sign, station, node, weight, const = self._chain(lineup)
        b = const[:, None] + weight[:, None] * base[node]  # rows x flows: each row reads at most one node
        m = len(lineup)
        ok = (q > 0.0) & np.all(b[prefix == 0] >= -1e-9, axis=0)
        lo_r = np.empty((m, len(q)))
        hi_r = np.empty((m, len(q)))
        for j, k in enumerate(lineup):
            c = self._curves[k]
            scale = self._rho_g / BAR
            lo_r[j] = np.maximum(c.a0_m * self._n_min[k] ** 2 - c.a1_s2_m5 * q * q, 0.0) * scale
            hi_r[j] = np.maximum(c.a0_m * self._n_max[k] ** 2 - c.a1_s2_m5 * q * q, 0.0) * scale
            rows = station == j
            if rows.any():
                hi_r[j] = np.minimum(hi_r[j], b[rows].min(axis=0))
        lo_s = np.zeros(len(q))
        hi_s = np.zeros(len(q))
        for length in range(1, m + 1):
            lo_s, hi_s = lo_s + lo_r[length - 1], hi_s + hi_r[length - 1]
            up, down = (prefix == length) & (sign > 0), (prefix == length) & (sign < 0)
            if up.any():
                hi_s = np.minimum(hi_s, b[up].min(axis=0))
            if down.any():
                lo_s = np.maximum(lo_s, (-b[down]).max(axis=0))
            ok &= lo_s <= hi_s + 1e-9
        return ok & (lo_s <= total + 1e-9) & (total <= hi_s + 1e-9)

    def _single_feasible(self, k: int, q: NDArray, nu: float) -> NDArray[np.bool_]:
        """One running station: its rise is the whole balance; every limit checked on the flow grid."""
        g = self._friction_bar_m(q, nu)
        rise = g * self._length + self._static
        c = self._curves[k]
        head = rise * BAR / self._rho_g + c.a1_s2_m5 * q * q
        n = np.sqrt(np.maximum(head, 0.0) / c.a0_m)
        ok = (n >= self._n_min[k] - 1e-12) & (n <= self._n_max[k] + 1e-12) & (rise <= self._dp_max) & (rise > 0)
        up = self._upstream[:, k]
        p = self.line.rise_free_pressure_pa(g * BAR) / BAR + np.outer(up, rise)  # nodes x flows
        ok &= np.all(p <= self._p_max + 1e-12, axis=0)
        if np.any(self._mask):
            ok &= np.all(p[self._mask] >= self._p_min - 1e-12, axis=0)
        s_min = self._s_min[k]
        if s_min is not None and k > 0:
            ok &= p[self._idx[k]] - rise >= s_min - 1e-12
        return ok


def _edge(feasible, out: float, inside: float, tol: float = 1e-5) -> float:
    """The boundary between an infeasible and a feasible flow, by bisection (returns a feasible flow)."""
    for _ in range(40):
        if abs(inside - out) < tol:
            break
        mid = 0.5 * (inside + out)
        if feasible(mid):
            inside = mid
        else:
            out = mid
    return inside


class LineupMap:
    """Flow demand -> speeds on one line-up at one viscosity: the PID's map once the line-up has changed.

    Tabulated over the line-up's feasible range from the max-margin split
    (``LineupAnalysis.point``); a demand outside the range is clipped to it.
    Like the ranges, computed at the centre of the viscosity's 5 % bucket
    (so the table and the range are of the same oil) and shared in the
    process. The same interface as ``controller.split.SplitMap``.
    """

    def __init__(self, analysis: LineupAnalysis, lineup: Lineup, viscosity_m2_s: float, points: int = 41):
        rng = analysis.feasible_range(lineup, viscosity_m2_s)
        if rng is None:
            raise ValueError(f"line-up {lineup_name(analysis.names, lineup)} holds no flow within the limits")
        bucket = analysis.bucket(viscosity_m2_s)
        nu = VISCOSITY_BUCKET**bucket
        self.analysis = analysis
        self.lineup = lineup
        self.range = rng
        self.viscosity_m2_s = nu
        self.flow_min_m3_s, self.flow_max_m3_s = rng.flow_min_m3_s, rng.flow_max_m3_s
        key = (tuple(lineup), bucket, int(points))
        if key not in analysis.map_cache:
            q = np.linspace(self.flow_min_m3_s, self.flow_max_m3_s, points)
            pts = [analysis.point(lineup, float(x), nu) for x in q]
            keep = [i for i, p in enumerate(pts) if p is not None]
            analysis.map_cache[key] = (q[keep], np.array([pts[i] for i in keep]))
        self._q, self._speeds = analysis.map_cache[key]
        self.line = analysis.line

    def speeds(self, flow_m3_s: float) -> tuple[float, ...]:
        q = self.clip(flow_m3_s)
        return tuple(float(np.interp(q, self._q, self._speeds[:, k])) for k in range(self._speeds.shape[1]))

    def clip(self, flow_m3_s: float) -> float:
        return min(max(flow_m3_s, self.flow_min_m3_s), self.flow_max_m3_s)

    def flow_for_speeds(self, speeds) -> float:
        return steady_flow(self.line, tuple(float(v) for v in speeds), self.viscosity_m2_s)
