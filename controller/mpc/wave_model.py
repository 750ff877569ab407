"""The wave design model: the line's linearised water-hammer equations as a discrete state-space model.

On this line the acoustic time (L/c = 167 s) is longer than the rigid-column
time constant (28 s), so the lumped model (12) is the wrong design model
for a controller whose flow meter sits at the tank farm: a station's speed
change reaches the meter only after the wave travel time |x_meter -
x_station| / c (83.5 s from NPS-2, 167 s from NPS-1), then mostly at once
with the wave front, and the line's reflections shape what follows (see
docs/transient-model.md). The delays and the shapes are properties of the
geometry, the wave speed, the friction law and the pump curves, all of them
configuration, so the controller can compute them: this module linearises
the momentum and continuity equations

    dP/dt + (rho c^2 / A) dQ/dx = 0
    (rho / A) dQ/dt + dP/dx + G'(Q0) dQ + g_d = 0

around a steady operating point (Q0, n0, nu) and discretises them by the
method of characteristics at Courant number 1 on a coarse design grid (one
reach per ``cycle_s / substeps`` of wave travel; the wave speed of each
section is adjusted to fit a whole number of reaches, -0.6 % on the study
line with one step per 2 s cycle, which makes the delays 84 s and 168 s).
Boundaries, linearised: NPS-1 draws from the supply tank (fixed pressure),
each station adds r_k = 2 rho g a0 n0_k dn_k - 2 rho g a1 Q0 dQ, the tank
farm holds its pressure. No check valves, no cavitation: the model is for
operation, where the pumps run and the line is full.

The state is x = [p (nodes), q (nodes), g_d] in deviations from the steady
operating point. g_d is a uniform extra friction gradient [Pa/m], the
disturbance state of the offset-free design: a viscosity change is, to
first order, exactly such a term (it changes G(Q0) everywhere at once), and
any other slow mismatch of the steady flow balance is absorbed by it too.
One control cycle maps

    x(k+1) = F x(k) + G_old (n(k) - n0) + G_new (n(k+1) - n0)

with the speeds ramping linearly over the cycle, as the drives do.
Outputs are rows on x: the metered flow at ``flow_meter_position_km`` and
the pressure deviation at any position or station side.

The model is design knowledge only (configuration and the chosen operating
point); it never sees the plant. Its steady state is the linearised steady
balance of the lumped model, so the static gains agree with
``controller.mpc.design_model.linearise_exact``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from oilline.hydraulics.line import Line

__all__ = ["WaveGrid", "WaveModel"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class WaveGrid:
    """The design grid: sections between junctions (stations, tank farm), Courant 1 at ``dt_s``."""

    bounds_m: tuple[float, ...]
    """Section boundaries: station positions and the line's end. [m]"""
    reaches: tuple[int, ...]
    dt_s: float
    wave_speed_m_s: tuple[float, ...]
    """Wave speed of each section after the adjustment to whole reaches. [m/s]"""
    section_start: tuple[int, ...]
    """First node of each section (a station's discharge side)."""
    section_end: tuple[int, ...]
    """Last node of each section (the next station's suction, or the tank farm)."""
    x_m: Array

    @property
    def n_nodes(self) -> int:
        return int(self.x_m.size)

    @property
    def delays_s(self) -> tuple[float, ...]:
        """Wave travel time of each section on the design grid. [s]"""
        return tuple(n * self.dt_s for n in self.reaches)

    @classmethod
    def build(cls, bounds_m, wave_speed_m_s: float, dt_s: float) -> WaveGrid:
        bounds = tuple(float(b) for b in bounds_m)
        reaches, speeds, starts, ends, xs = [], [], [], [], []
        node = 0
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            length = b - a
            n = max(int(round(length / (wave_speed_m_s * dt_s))), 1)
            reaches.append(n)
            speeds.append(length / (n * dt_s))
            starts.append(node)
            ends.append(node + n)
            xs.append(np.linspace(a, b, n + 1))
            node += n + 1
        return cls(bounds, tuple(reaches), float(dt_s), tuple(speeds), tuple(starts), tuple(ends),
                   np.concatenate(xs))


class WaveModel:
    """Linear wave model of the line around a steady operating point, one control cycle per step.

    Parameters
    ----------
    line : Line
        Geometry, pump curves, wave speed (configuration).
    flow_m3_s : float
        Steady flow of the operating point. [m^3/s]
    speeds : sequence of float
        Station speeds of the operating point. [-]
    viscosity_m2_s : float
        Viscosity the friction slope is evaluated at. [m^2/s]
    cycle_s : float
        Control cycle. [s]
    substeps : int
        MOC steps per cycle on the design grid (1: one reach per cycle of wave travel).
    """

    def __init__(self, line: Line, flow_m3_s: float, speeds, viscosity_m2_s: float, cycle_s: float,
                 substeps: int = 1):
        p = line.pipeline
        if len(p.stations) < 1 or p.stations[0].position_km != 0.0:
            raise ValueError("the wave model needs the first station at x = 0")
        self.line = line
        self.flow_m3_s = float(flow_m3_s)
        self.speeds = tuple(float(v) for v in speeds)
        self.viscosity_m2_s = float(viscosity_m2_s)
        self.cycle_s = float(cycle_s)
        self.substeps = int(substeps)
        bounds = [s.position_km * 1e3 for s in p.stations] + [p.length_m]
        self.grid = WaveGrid.build(bounds, p.wave_speed_m_s, cycle_s / self.substeps)
        g = self.grid
        n = g.n_nodes
        self.n_nodes = n
        self.n_states = 2 * n + 1
        self.n_inputs = len(p.stations)
        self._B = np.array([p.density_kg_m3 * c / p.area_m2 for c in g.wave_speed_m_s])
        self._dx = np.array([(b - a) / r for a, b, r in zip(g.bounds_m[:-1], g.bounds_m[1:], g.reaches, strict=True)])
        q0 = self.flow_m3_s
        h = 1e-4 * max(abs(q0), 0.05)
        nu = self.viscosity_m2_s
        self.friction_slope = (line.friction_gradient_pa_m(q0 + h, nu) - line.friction_gradient_pa_m(q0 - h, nu)) / (2 * h)
        """dG/dQ at the operating point, Reynolds dependence included. [Pa/m per m^3/s]"""
        rho_g = line.rho_g
        self.rise_gain_pa = np.array([2.0 * rho_g * s.pump.a0_m * v for s, v in zip(p.stations, self.speeds, strict=True)])
        """d r_k / d n_k at the operating point. [Pa per unit speed]"""
        self.rise_flow_slope_pa = np.array([2.0 * rho_g * s.pump.a1_s2_m5 * q0 for s in p.stations])
        """-d r_k / dQ at the operating point. [Pa s/m^3]"""
        self._build()
        self.meter_row = self.flow_row(p.flow_meter_position_km)
        self.static_gain = self._static_gain()

    # ------------------------------------------------------------------ numerics
    def _substep(self, X: Array, DN: Array) -> Array:
        """One linear MOC step for many columns at once: X (n_states, m), DN (n_inputs, m) at the step's end."""
        g = self.grid
        n = self.n_nodes
        P, Q, gd = X[:n], X[n:2 * n], X[2 * n]
        Pn = np.empty_like(P)
        Qn = np.empty_like(Q)
        R = self.friction_slope
        cp_end, cm_start = [], []
        for s in range(len(g.reaches)):
            a, b = g.section_start[s], g.section_end[s]
            B, dx = self._B[s], self._dx[s]
            # C+ from the node upstream, C- from the node downstream (friction at the foot, as the plant).
            cp = P[a:b] + B * Q[a:b] - dx * (R * Q[a:b] + gd)        # arriving at a+1..b
            cm = P[a + 1:b + 1] - B * Q[a + 1:b + 1] + dx * (R * Q[a + 1:b + 1] + gd)  # arriving at a..b-1
            # Interior nodes a+1..b-1 see cp[0:-1] and cm[1:].
            Pn[a + 1:b] = 0.5 * (cp[:-1] + cm[1:])
            Qn[a + 1:b] = (cp[:-1] - cm[1:]) / (2.0 * B)
            cp_end.append(cp[-1])
            cm_start.append(cm[0])
        # NPS-1: supply tank (fixed pressure) + rise; C- from node 1.
        B0 = self._B[0]
        G1, H1 = self.rise_gain_pa[0], self.rise_flow_slope_pa[0]
        q = (G1 * DN[0] - cm_start[0]) / (B0 + H1)
        Qn[0] = q
        Pn[0] = cm_start[0] + B0 * q
        # Stations between sections: C+ into the suction node, C- into the discharge node, one flow.
        for k in range(1, len(g.reaches)):
            e, st = g.section_end[k - 1], g.section_start[k]
            Bu, Bd = self._B[k - 1], self._B[k]
            Gk, Hk = self.rise_gain_pa[k], self.rise_flow_slope_pa[k]
            q = (cp_end[k - 1] - cm_start[k] + Gk * DN[k]) / (Bu + Bd + Hk)
            Qn[e] = q
            Qn[st] = q
            Pn[e] = cp_end[k - 1] - Bu * q
            Pn[st] = cm_start[k] + Bd * q
        # Tank farm: fixed pressure.
        last = g.section_end[-1]
        Pn[last] = 0.0
        Qn[last] = cp_end[-1] / self._B[-1]
        return np.concatenate([Pn, Qn, gd[None, :]], axis=0)

    def _cycle(self, X: Array, DN_old: Array, DN_new: Array) -> Array:
        for j in range(1, self.substeps + 1):
            f = j / self.substeps
            X = self._substep(X, DN_old + f * (DN_new - DN_old))
        return X

    def _build(self) -> None:
        ns, nu_ = self.n_states, self.n_inputs
        Z = np.zeros((nu_, ns))
        self.F = self._cycle(np.eye(ns), Z, Z)
        E = np.eye(nu_)
        Zx = np.zeros((ns, nu_))
        Zu = np.zeros((nu_, nu_))
        self.G_old = self._cycle(Zx, E, Zu)
        self.G_new = self._cycle(Zx, Zu, E)

    # ------------------------------------------------------------------ outputs
    def _interp(self, x_m: float) -> tuple[int, int, float]:
        """Nodes and weight of a position; a junction position belongs to the section downstream."""
        g = self.grid
        b = np.asarray(g.bounds_m)
        s = int(np.clip(np.searchsorted(b, x_m, side="right") - 1, 0, len(g.reaches) - 1))
        dx = self._dx[s]
        u = (x_m - b[s]) / dx
        j = int(np.clip(math.floor(u + 1e-9), 0, g.reaches[s] - 1))
        w = float(np.clip(u - j, 0.0, 1.0))
        i0 = g.section_start[s] + j
        return i0, i0 + 1, w

    def flow_row(self, x_km: float) -> Array:
        """Output row of the flow deviation at a position. [m^3/s per state]"""
        i0, i1, w = self._interp(x_km * 1e3)
        row = np.zeros(self.n_states)
        row[self.n_nodes + i0] += 1.0 - w
        row[self.n_nodes + i1] += w
        return row

    def pressure_row(self, x_km: float) -> Array:
        """Output row of the pressure deviation at a position (a station position: its discharge). [Pa per state]"""
        i0, i1, w = self._interp(x_km * 1e3)
        row = np.zeros(self.n_states)
        row[i0] += 1.0 - w
        row[i1] += w
        return row

    def suction_row(self, station: int) -> Array:
        """Pressure deviation at a station's suction (station >= 1). [Pa per state]"""
        if station < 1:
            raise ValueError("NPS-1's suction is the supply tank (fixed)")
        row = np.zeros(self.n_states)
        row[self.grid.section_end[station - 1]] = 1.0
        return row

    def discharge_row(self, station: int) -> Array:
        row = np.zeros(self.n_states)
        row[self.grid.section_start[station]] = 1.0
        return row

    @property
    def input_delays_s(self) -> tuple[float, ...]:
        """Wave travel time from each station's discharge to the flow meter on the design grid. [s]

        |x_meter - x_station| / c: the time before a speed change can show at the meter at all.
        """
        g = self.grid
        x_m = self.line.pipeline.flow_meter_position_km * 1e3
        out = []
        for st in self.line.pipeline.stations:
            x_k = st.position_km * 1e3
            lo, hi = sorted((x_k, x_m))
            t = 0.0
            for s, (a, b) in enumerate(zip(g.bounds_m[:-1], g.bounds_m[1:], strict=True)):
                t += max(min(b, hi) - max(a, lo), 0.0) / g.wave_speed_m_s[s]
            out.append(t)
        return tuple(out)

    # ------------------------------------------------------------------ steady state
    def steady_state(self, dn, g_d: float = 0.0) -> Array:
        """Steady deviation state for held speed deviations ``dn`` and disturbance ``g_d``."""
        m = self.n_states - 1
        dn = np.asarray(dn, dtype=float)
        rhs = (self.G_old + self.G_new) @ dn + self.F[:, m] * g_d
        return np.concatenate([self._steady_inverse @ rhs[:m], [g_d]])

    def _static_gain(self) -> Array:
        m = self.n_states - 1
        # The line is damped (friction, pump slopes): I - F has no eigenvalue at 0 on the wave states.
        self._steady_inverse = np.linalg.inv(np.eye(m) - self.F[:m, :m])
        self.disturbance_gain = float(self.meter_row @ self.steady_state(np.zeros(self.n_inputs), 1.0))
        """Steady metered flow per unit g_d. [m^3/s per Pa/m]"""
        return np.array([self.meter_row @ self.steady_state(e) for e in np.eye(self.n_inputs)])

    def step_responses(self, rows: Array, horizon: int) -> Array:
        """Responses of output rows to a unit speed step of each input taking effect at k+1.

        Returns S (horizon, n_rows, n_inputs): S[i-1] is the output at k+i, i = 1..horizon,
        for n(k) = n0 and n(k+j) = n0 + e for j >= 1 (the drive ramps over the first cycle).
        """
        rows = np.atleast_2d(rows)
        nu_ = self.n_inputs
        X = self.G_new.copy()  # state at k+1 after a ramp from 0 to e
        out = np.empty((horizon, rows.shape[0], nu_))
        G = self.G_old + self.G_new
        for i in range(horizon):
            out[i] = rows @ X
            X = self.F @ X + G
        return out
