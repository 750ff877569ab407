"""The controller's design model: linearised flow dynamics (12) and the affine pressure map.

Two pieces of plant knowledge, both from the configuration (geometry, pump
curves, nominal viscosity), never from the plant object:

1. ``DesignModel``: the discrete first-order flow model around a point
   (Q_lin, n_lin), each station an input,

       dQ(k+1) = a dQ(k) + b_old . dn(k) + b_new . dn(k+1) + c + d(k),

   where dn(k) is the speed deviation at the start of the cycle and dn(k+1)
   at its end: the drives ramp the speed across the cycle (``plant_sim``
   interpolates speeds linearly within a step), which the exact
   discretisation of a linear ramp splits into b_old and b_new
   (``input_hold = "ramp"``); ``"zoh"`` is the study's step input
   (b_old = 0). c is the free drift at a point that is not steady (start-up
   tracking); 0 at an operating point. d is the disturbance state.

2. ``PressureMap``: every monitored pressure as c + sum_k a_k r_k in the
   stations' rises. In the rigid-column model (``oilline.hydraulics.line``)
   the friction and the inertial term are both spread uniformly along the
   line and their sum equals sum(r) - static, so the friction cancels out of
   every pressure: pressures depend on the speeds and the flow (through the
   pump curves) only, not on the viscosity. This is exact for the lumped
   model, transient or steady.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from oilline.hydraulics.line import BAR, Line, driving_pressure_pa

__all__ = [
    "DesignModel",
    "ramp_split",
    "linearise_exact",
    "linearise_study",
    "study_single_input_model",
    "PressureRow",
    "PressureMap",
    "viscosity_from_balance",
]

Array = NDArray[np.float64]


def ramp_split(a: float, cycle_s: float, time_constant_s: float, hold: Literal["ramp", "zoh"]) -> tuple[float, float]:
    """Shares of the per-cycle input gain K (1 - a) that act through the start and the end speed.

    For dq/dt = (K u - q) / T with u ramping linearly from u0 to u1 over one
    cycle, q(k+1) = a q(k) + K (w_old u0 + w_new u1) with
    w_new = (1 - a) - (T / dt) (1 - a - a dt / T) and w_old = (1 - a) - w_new.
    Returns (w_old, w_new); for ``zoh`` (0, 1 - a).
    """
    if hold == "zoh":
        return 0.0, 1.0 - a
    r = cycle_s / time_constant_s
    w_new = (1.0 - a) - (1.0 - a - a * r) / r
    return (1.0 - a) - w_new, w_new


def _frozen(v: Array) -> Array:
    # The model's derived arrays are computed once and shared by every caller: nobody may change them.
    v.flags.writeable = False
    return v


@dataclass(frozen=True)
class DesignModel:
    """Discrete linear flow model around (Q_lin, n_lin). Flows [m^3/s], speeds relative [-]."""

    flow_m3_s: float
    """Q_lin: flow of the linearisation point. [m^3/s]"""
    speeds: tuple[float, ...]
    """n_lin: station speeds of the linearisation point. [-]"""
    viscosity_m2_s: float
    """Viscosity the model was linearised at. [m^2/s]"""
    cycle_s: float
    time_constant_s: float
    """T of the continuous model. [s]"""
    input_rate_m3_s2: tuple[float, ...]
    """dQ/dt per unit speed of each station, (d r_k / d n_k) / (rho L / A). [m^3/s^2]"""
    drift_m3_s2: float = 0.0
    """dQ/dt at the linearisation point itself (0 when it is steady). [m^3/s^2]"""
    hold: Literal["ramp", "zoh"] = "ramp"
    source: Literal["exact", "study"] = "exact"

    @cached_property
    def a(self) -> float:
        """exp(-dt / T). [-]"""
        return math.exp(-self.cycle_s / self.time_constant_s)

    @cached_property
    def static_gain(self) -> Array:
        """K_k: steady flow change per unit speed of station k, T * input_rate. [m^3/s]"""
        return _frozen(self.time_constant_s * np.asarray(self.input_rate_m3_s2))

    @cached_property
    def b_old(self) -> Array:
        w_old, _ = ramp_split(self.a, self.cycle_s, self.time_constant_s, self.hold)
        return _frozen(self.static_gain * w_old)

    @cached_property
    def b_new(self) -> Array:
        _, w_new = ramp_split(self.a, self.cycle_s, self.time_constant_s, self.hold)
        return _frozen(self.static_gain * w_new)

    @cached_property
    def b(self) -> Array:
        """Per-cycle gain of a held speed change, K (1 - a), per station. [m^3/s]"""
        return _frozen(self.static_gain * (1.0 - self.a))

    @cached_property
    def c(self) -> float:
        """Free drift over one cycle at the linearisation point. [m^3/s]"""
        return self.drift_m3_s2 * self.time_constant_s * (1.0 - self.a)

    @property
    def is_operating_point(self) -> bool:
        return self.drift_m3_s2 == 0.0

    def with_a(self, a: float) -> DesignModel:
        """The same model with an identified pole a; b follows from T and the pump characteristic."""
        if not 0.0 < a < 1.0:
            raise ValueError(f"a must lie in (0, 1), got {a}")
        return replace(self, time_constant_s=-self.cycle_s / math.log(a))

    def predict(self, dq: float, speeds_old, speeds_new, d: float = 0.0) -> float:
        """One cycle of the model: dQ(k+1) from dQ(k) and the absolute speeds at both ends. [m^3/s]"""
        n0 = np.asarray(self.speeds)
        return float(
            self.a * dq + self.b_old @ (np.asarray(speeds_old, dtype=float) - n0)
            + self.b_new @ (np.asarray(speeds_new, dtype=float) - n0) + self.c + d
        )


def _balance_slopes(line: Line, flow_m3_s: float, speeds, viscosity_m2_s: float) -> tuple[float, Array, float]:
    """d(driving)/dQ [Pa s/m^3], d(driving)/dn_k [Pa] by central differences, and the driving pressure [Pa]."""
    h_q = 1e-4 * max(abs(flow_m3_s), 0.05)
    n = np.asarray(speeds, dtype=float)
    f0 = driving_pressure_pa(line, flow_m3_s, n, viscosity_m2_s)
    fq = (driving_pressure_pa(line, flow_m3_s + h_q, n, viscosity_m2_s)
          - driving_pressure_pa(line, max(flow_m3_s - h_q, 0.0), n, viscosity_m2_s)) / (
        flow_m3_s + h_q - max(flow_m3_s - h_q, 0.0))
    fn = np.empty(n.size)
    for k in range(n.size):
        # d r_k / d n_k = 2 rho g a0 n_k exactly (H = a0 n^2 - a1 Q^2); taken from the same function for consistency.
        e = np.zeros(n.size)
        e[k] = 1e-5
        fn[k] = (driving_pressure_pa(line, flow_m3_s, n + e, viscosity_m2_s)
                 - driving_pressure_pa(line, flow_m3_s, n - e, viscosity_m2_s)) / 2e-5
    return fq, fn, f0


def linearise_exact(line: Line, flow_m3_s: float, speeds, viscosity_m2_s: float, cycle_s: float,
                    hold: Literal["ramp", "zoh"] = "ramp", steady: bool = True) -> DesignModel:
    """Exact linearisation of (12) at (Q, n): T = (rho L / A) / (-d driving / dQ), inputs d r_k / d n_k.

    The slope of the friction term includes the Reynolds dependence of
    lambda (Colebrook), and both stations' -2 rho g a1 Q. With ``steady``
    the point is taken as steady (drift 0); otherwise its own dQ/dt is kept
    as the drift term c (start-up tracking).
    """
    inertance = line.pipeline.inertance_pa_s2_m3
    fq, fn, f0 = _balance_slopes(line, flow_m3_s, speeds, viscosity_m2_s)
    if not fq < 0.0:
        raise ValueError(f"no positive time constant at Q = {flow_m3_s} m^3/s (slope {fq})")
    return DesignModel(
        flow_m3_s=float(flow_m3_s),
        speeds=tuple(float(v) for v in speeds),
        viscosity_m2_s=float(viscosity_m2_s),
        cycle_s=float(cycle_s),
        time_constant_s=float(inertance / -fq),
        input_rate_m3_s2=tuple(float(v) / inertance for v in fn),
        drift_m3_s2=0.0 if steady else float(f0 / inertance),
        hold=hold,
        source="exact",
    )


def linearise_study(line: Line, flow_m3_s: float, speeds, viscosity_m2_s: float, cycle_s: float,
                    hold: Literal["ramp", "zoh"] = "zoh") -> DesignModel:
    """The study's formula (19): B_q = 4 rho g a1 Q0 + 4 K_h L |Q0|, B_n,k = 2 rho g a0 n0_k.

    T_ob = rho L / (A B_q), K_ob,k = B_n,k / B_q. Compared with the exact
    slope, 4 K_h L Q0 is twice d(K_h L Q^2)/dQ, and the Reynolds dependence
    of lambda is left out; at 0.55 m^3/s it gives T_ob = 14.8 s against the
    exact 28 s. The study evaluated B_n at n0 = 0.9285 (K_ob = 0.305);
    here n0_k are the speeds of the operating point, one gain per station.
    """
    p = line.pipeline
    rho_g = line.rho_g
    q0 = float(flow_m3_s)
    kh_l = abs(line.friction_gradient_pa_m(q0, viscosity_m2_s)) / max(q0 * q0, 1e-12) * p.length_m
    a1 = np.array([s.pump.a1_s2_m5 for s in p.stations])
    a0 = np.array([s.pump.a0_m for s in p.stations])
    # (19) has one a1 term for the pair of stations: 4 rho g a1 Q0 = sum over two stations of 2 rho g a1 Q0.
    b_q = 2.0 * rho_g * float(a1.sum()) * q0 + 4.0 * kh_l * abs(q0)
    b_n = 2.0 * rho_g * a0 * np.asarray(speeds, dtype=float)
    inertance = p.inertance_pa_s2_m3
    return DesignModel(
        flow_m3_s=q0,
        speeds=tuple(float(v) for v in speeds),
        viscosity_m2_s=float(viscosity_m2_s),
        cycle_s=float(cycle_s),
        time_constant_s=float(inertance / b_q),
        input_rate_m3_s2=tuple(float(v) / inertance for v in b_n),
        hold=hold,
        source="study",
    )


def study_single_input_model(a: float = 0.8739, b: float = 0.0385) -> tuple[Array, Array, Array]:
    """The study's printed design (section 5.2): A_d = [[a, 1], [0, 1]], B_d = [b, 0], C_d = [1, 0]."""
    return np.array([[a, 1.0], [0.0, 1.0]]), np.array([[b], [0.0]]), np.array([[1.0, 0.0]])


@dataclass(frozen=True)
class PressureRow:
    """One monitored pressure P = const + sum_k coef_k r_k and its limits. [bar]"""

    name: str
    group: str
    """Slack group: rows of a group share one slack variable."""
    const_bar: float
    coef: tuple[float, ...]
    """The row's coefficient of each station's rise, in station order. [-]"""
    lower_bar: float
    """-inf: no lower limit."""
    upper_bar: float
    """+inf: no upper limit."""
    x_km: float | None = None
    tag: str | None = None
    """Measured tag whose reading corrects this row's bias, if any."""

    def value_bar(self, *rises_bar: float) -> float:
        v = self.const_bar
        for c, r in zip(self.coef, rises_bar, strict=True):
            v = v + c * r
        return v


class PressureMap:
    """Affine map from the stations' rises to every limited pressure of the line, for any number of stations.

    Rows: the head station's discharge (P_max), each further station's
    suction (its minimum) and discharge (P_max), every station's dP
    (station_dp_max), and every line
    node: P_min where the config applies it, P_max everywhere. Margins are
    subtracted from the limits here, so every consumer sees the same
    backed-off limit.

    Parameters
    ----------
    line : Line
        Geometry and limits (config knowledge).
    pressure_margin_bar, suction_margin_bar : float
        Back-off from the limits. [bar]
    """

    def __init__(self, line: Line, pressure_margin_bar: float = 0.0, suction_margin_bar: float = 0.0):
        p, lim = line.pipeline, line.limits
        self.line = line
        N = self.n_stations = len(p.stations)
        L = p.length_m
        x, z = line.x_m, line.z_m
        idx = line.station_index
        static_bar = line.static_back_pressure_pa / BAR
        rho_g_bar = line.rho_g / BAR
        p_max = lim.pressure_max_bar - pressure_margin_bar
        p_min = lim.line_pressure_min_bar + pressure_margin_bar
        dp_max = lim.station_dp_max_mpa * 10.0 - pressure_margin_bar
        p_in, p_tank = p.inlet_pressure_bar, p.tank_pressure_bar
        rows: list[PressureRow] = []
        names = [st.name.lower() for st in p.stations]
        rows.append(PressureRow(f"{names[0]}_discharge", "p_max", p_in, (1.0,) + (0.0,) * (N - 1), -math.inf, p_max,
                                0.0, f"{names[0]}_discharge_pressure_bar"))
        for k in range(1, N):
            # Downstream of station k: P(x) = P_tank + (L - x)/L (sum r - static) + rho g (z_L - z) - sum_{j>k} r_j.
            i = idx[k]
            share = 1.0 - float(x[i] / L)
            c = p_tank - share * static_bar + rho_g_bar * (float(z[-1]) - float(z[i]))
            s_min = p.stations[k].suction_pressure_min_bar
            rows.append(PressureRow(f"{names[k]}_suction", "suction_min", c,
                                    tuple(share - 1.0 if j >= k else share for j in range(N)),
                                    (s_min + suction_margin_bar) if s_min is not None else -math.inf, p_max,
                                    float(x[i] / 1e3), f"{names[k]}_suction_pressure_bar"))
            rows.append(PressureRow(f"{names[k]}_discharge", "p_max", c,
                                    tuple(share - 1.0 if j > k else share for j in range(N)), -math.inf, p_max,
                                    float(x[i] / 1e3), f"{names[k]}_discharge_pressure_bar"))
        for k in range(N):
            rows.append(PressureRow(f"{names[k]}_dp", "station_dp", 0.0,
                                    tuple(1.0 if j == k else 0.0 for j in range(N)), -math.inf, dp_max))
        route = {round(km * 1e3): km for km in p.route_points_km}
        stations_at = set(idx)
        self._nodes: list[PressureRow] = []
        for i in range(1, len(x) - 1):
            if i in stations_at:
                continue  # a station node is covered by its suction and discharge rows
            share = (L - float(x[i])) / L
            const = p_tank - share * static_bar + rho_g_bar * (float(z[-1]) - float(z[i]))
            coef = tuple(share - 1.0 if idx[j] > i else share for j in range(N))
            lower = p_min if bool(line.p_min_mask[i]) else -math.inf
            km = route.get(round(float(x[i])))
            tag = _route_tag(km) if km is not None else None
            self._nodes.append(PressureRow(f"line_{x[i] / 1e3:g}km", "line", const, coef, lower,
                                           p_max, float(x[i] / 1e3), tag))
        self.station_rows = tuple(rows)
        self.node_rows = tuple(self._nodes)
        self.measured_rows = tuple(r for r in (*self.station_rows, *self.node_rows) if r.tag is not None)
        """The rows a transmitter measures (their bias is corrected from it), in row order."""
        self._node_c = np.array([r.const_bar for r in self._nodes])
        self._node_k = np.array([r.coef for r in self._nodes]).reshape(len(self._nodes), N)
        self._node_lo = np.array([r.lower_bar for r in self._nodes])
        self._node_hi = np.array([r.upper_bar for r in self._nodes])
        self._st_table = tuple((r, r.const_bar, r.coef, r.lower_bar, r.upper_bar, tuple(abs(c) for c in r.coef))
                               for r in rows)
        lo_ok, hi_ok = np.isfinite(self._node_lo), np.isfinite(self._node_hi)
        lo_i, hi_i = np.flatnonzero(lo_ok), np.flatnonzero(hi_ok)
        self._lim_node = np.concatenate([lo_i, hi_i])
        self._lim_sign = np.concatenate([np.ones(lo_i.size), -np.ones(hi_i.size)])
        self._lim_value = np.concatenate([self._node_lo[lo_i], self._node_hi[hi_i]])
        self._lim_n_lo = lo_i.size
        sg, nd = self._lim_sign, self._lim_node
        self._lim_x = (np.column_stack([sg * (self._node_c[nd] - self._lim_value)]
                                       + [sg * self._node_k[nd, j] for j in range(N)])
                       if nd.size else np.zeros((0, N + 1)))
        self._lim_x_abs = np.abs(self._lim_x[:, 1:])
        self._lim_tol = 1e-6 * (1.0 + np.abs(self._lim_value))
        self._node_reach = np.abs(self._node_k)
        self._corners = _box_points(N)

    def select(self, rises_bar, spread_bar) -> list[PressureRow]:
        """The rows that can bind while the rises stay within +-spread of ``rises_bar`` (one per station). [bar]"""
        N = self.n_stations
        r = [float(v) for v in np.ravel(rises_bar)]
        if np.ndim(spread_bar) == 0 or np.size(spread_bar) == 1:
            s = [float(np.ravel(spread_bar)[0])] * N
        else:
            s = [float(v) for v in np.ravel(spread_bar)]
        out = []
        for row, c, a, lo, hi, ra in self._st_table:
            v = c + a[0] * r[0]
            reach = ra[0] * s[0]
            for j in range(1, N):
                v = v + a[j] * r[j]
                reach = reach + ra[j] * s[j]
            if v - lo <= reach or hi - v <= reach:
                out.append(row)
        first = (self._lim_x @ np.array([1.0, *r])
                 - self._lim_x_abs @ np.array([abs(sj) + sj for sj in s]) <= self._lim_tol)
        near = np.flatnonzero(first)
        if near.size == 0:
            return out
        nd = self._lim_node[near]
        K, C = self._node_k, self._corners
        v = self._node_c[nd, None] + K[nd, 0, None] * (r[0] + C[0] * s[0])
        reach = self._node_reach[nd, 0] * s[0]
        for j in range(1, N):
            v = v + K[nd, j, None] * (r[j] + C[j] * s[j])
            reach = reach + self._node_reach[nd, j] * s[j]
        margin = self._lim_sign[near, None] * (v - self._lim_value[near, None])
        can_bind = margin.min(axis=1) <= reach
        masked = np.where(can_bind[:, None], margin, np.inf)
        split = int(np.searchsorted(near, self._lim_n_lo))
        chosen: set[int] = set()
        for part in (slice(0, split), slice(split, None)):
            if can_bind[part].any():
                chosen.update(nd[part][np.argmin(masked[part], axis=0)].tolist())
        return out + [self._nodes[i] for i in sorted(chosen)]


def _box_points(n: int) -> np.ndarray:
    """The centre, the 2n face centres and the 2^n corners of the box of rises, in units of the spread: (n, points).
    For n = 2 the nine points of {-1, 0, 1}^2 in the order the two-station code listed them."""
    pts = [np.zeros(n)]
    for j in range(n):
        for sgn in (-1.0, 1.0):
            e = np.zeros(n)
            e[j] = sgn
            pts.append(e)
    if n > 1:
        for m in range(2 ** n):
            pts.append(np.array([1.0 if (m >> (n - 1 - j)) & 1 else -1.0 for j in range(n)]))
    return np.array(pts).T.copy()


def _route_tag(km: float) -> str:
    # Same spelling as plant_sim.sensors.route_tag (kept local: the controller does not import the simulator).
    return f"route_{km:g}km_pressure_bar".replace(".", "p")


def viscosity_from_balance(line: Line, flow_m3_s: float, speeds, viscosity_floor: float = 1e-7,
                           viscosity_ceiling: float = 1e-2) -> float | None:
    """Viscosity at which (12) balances at a steady flow with the given speeds. [m^2/s]

    The friction loss needed is sum(r) - static; lambda follows, and the
    Colebrook-White equation is solved explicitly for Re:
    Re = 2.51 / (sqrt(lambda) (10^(-1 / (2 sqrt(lambda))) - eps / (3.7 D))).
    None when the flow is not turbulent or the loss is below the rough-pipe
    limit (the data say nothing about the viscosity there).
    """
    p = line.pipeline
    q = float(flow_m3_s)
    if q <= 0.0:
        return None
    rises = line.station_rises_pa(speeds, q)
    loss_pa = sum(rises) - line.static_back_pressure_pa
    if loss_pa <= 0.0:
        return None
    area = p.area_m2
    lam = loss_pa / p.length_m * 2.0 * p.diameter_m * area**2 / (p.density_kg_m3 * q * q)
    root = math.sqrt(lam)
    denom = root * (10.0 ** (-1.0 / (2.0 * root)) - p.roughness_m / (3.7 * p.diameter_m))
    if denom <= 0.0:
        return None
    re = 2.51 / denom
    if re < 4000.0:
        return None
    nu = q * p.diameter_m / (area * re)
    return min(max(nu, viscosity_floor), viscosity_ceiling)
