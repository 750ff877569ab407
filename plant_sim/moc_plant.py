"""The transient plant: the study line solved by the method of characteristics.

``MocPlant`` offers the same interface and the same outputs as
:class:`plant_sim.model.LumpedPlant` (``step(speed_setpoints, dt_s)``,
``set_viscosity``, ``set_running``, ``outputs``), so a controller cannot tell
which model it drives. Inside it carries pressure waves: the numerics are in
:mod:`plant_sim.moc`, this module wires the study line into them (NPS-1 fed
from the supply tank, NPS-2 between the two sections, the tank farm at
x = L), runs the drive ramps, sub-steps the control cycle and keeps the
records a transient study needs (column-separation events, pressure
envelope, volume balance).

Initial state: from rest, the line shut in at the tank farm and liquid-full
(the static head of a column whose highest point holds the transient line
minimum plus 0.3 bar, held by the delivery valve, see :class:`TerminalValve`); with speeds given, the
lumped profile for the given flow, which for a steady flow is the MOC's
exact discrete steady state (see :mod:`plant_sim.moc`).

The tank farm's delivery valve (``terminal="auto"``, the default) is run by
the terminal as a back-pressure valve: at low flow and at rest it sustains
the line-side pressure that keeps the line full (so the line stays packed
instead of draining into the tank farm, and a start pushes the first flow
through it without an opening surge); at operating flow it is wide open
onto the tank, the study's boundary. ``set_delivery_valve`` moves it at
once and hands it to manual operation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from oilline.config import PlantConfig
from oilline.hydraulics.friction import friction_gradient_array_pa_m
from oilline.hydraulics.line import BAR, Line, Profile, flow_derivative_m3_s2
from plant_sim.moc import (
    Junction,
    JunctionResult,
    MocConfig,
    MocGrid,
    MocState,
    PumpStationJunction,
    build_grid,
    line_pack_m3,
    moc_step,
    uniform_state,
    vardy_brunone_k,
)
from plant_sim.moc import _outlet_with_cavity as outlet_with_cavity
from plant_sim.model import PlantOutputs, ramp_speeds

__all__ = ["ColumnSeparationEvent", "MocPlant", "TerminalValve", "lumped_profile_on_grid"]


@dataclass(frozen=True)
class ColumnSeparationEvent:
    """Pressure at or below vapour pressure at one node, from ``start_s`` to ``end_s``.

    ``end_s`` is None while the cavity is still open.
    """

    x_km: float
    where: str
    """``line``, ``<station> suction`` or ``tank farm``."""
    start_s: float
    end_s: float | None
    max_volume_m3: float
    """Largest vapour volume at the node (0 when cavities are only flagged). [m^3]"""
    min_pressure_bar: float
    """Lowest computed pressure (the vapour pressure under the DVCM). [bar]"""

    @property
    def duration_s(self) -> float | None:
        return None if self.end_s is None else self.end_s - self.start_s


def lumped_profile_on_grid(
    line: Line, grid: MocGrid, flow_m3_s: float, flow_rate_m3_s2: float, speeds, viscosity_m2_s: float
) -> NDArray[np.float64]:
    """The lumped profile (9)-(10) at the MOC nodes, floored at atmospheric as the lumped model does. [Pa]

    The same backward integration from the tank farm as
    :func:`oilline.hydraulics.line.pressure_profile`, evaluated at the MOC
    nodes with the exact z(x), so that a steady flow gives the MOC's
    discrete steady state node by node. A station's suction node gets the
    pressure before its rise.
    """
    p = line.pipeline
    gradient = line.friction_gradient_pa_m(flow_m3_s, viscosity_m2_s) + p.density_kg_m3 / p.area_m2 * flow_rate_m3_s2
    x, z = grid.x_m, grid.z_m
    pressure = p.tank_pressure_bar * BAR + gradient * (p.length_m - x) + line.rho_g * (z[-1] - z)
    rises = line.station_rises_pa(speeds, flow_m3_s)
    for k in range(len(p.stations) - 1, -1, -1):
        pressure[: grid.section_start[k]] -= rises[k]
    return np.maximum(pressure, p.atmospheric_pressure_bar * BAR)


@dataclass
class TerminalValve:
    """The tank farm's delivery valve: a back-pressure valve with two settings, wide open or sustaining.

    - Wide open (set point at the tank pressure): the tank at fixed
      pressure, exactly ``plant_sim.moc.DeliveryValve`` open (reverse flow
      from the tank allowed: the tank farm is a reservoir).
    - Sustaining (set point ``keep_pa``): the valve passes only what would
      lift the line side above the set point, so the line upstream holds at
      least that pressure; when the line cannot deliver it, the valve is shut
      (no reverse flow) and a vapour pocket forms at it if the line pulls away.

    The set point moves between the two at ``ramp_pa_s`` (the valve's stroke),
    so neither change sends a step into the line. ``shut`` is a manual closure.
    """

    pressure_pa: float
    keep_pa: float
    ramp_pa_s: float
    set_pa: float = math.nan
    target: Literal["open", "sustain"] = "open"
    shut: bool = False

    def __post_init__(self) -> None:
        if math.isnan(self.set_pa):
            self.set_pa = self.pressure_pa if self.target == "open" else self.keep_pa

    @property
    def open(self) -> bool:
        return not self.shut

    @open.setter
    def open(self, value: bool) -> None:
        self.shut = not value
        if value:
            self.target, self.set_pa = "open", self.pressure_pa

    @property
    def wide_open(self) -> bool:
        return not self.shut and self.set_pa <= self.pressure_pa

    @property
    def opening(self) -> float:
        """0 shut or sustaining at the full set point, 1 wide open, linear in the set point between. [-]"""
        if self.shut:
            return 0.0
        return float(min(max((self.keep_pa - self.set_pa) / (self.keep_pa - self.pressure_pa), 0.0), 1.0))

    def advance(self, dt_s: float) -> None:
        goal = self.pressure_pa if self.target == "open" else self.keep_pa
        step = self.ramp_pa_s * dt_s
        self.set_pa += max(-step, min(step, goal - self.set_pa))

    def solve(self, t_s, cp, b_up, cm, b_dn, cavity_m3, dt_s, p_vapour_pa) -> JunctionResult:
        if cp is None or b_up is None:
            raise ValueError("TerminalValve is an outlet boundary")
        if self.shut:
            return outlet_with_cavity(cp, b_up, 0.0, cavity_m3, dt_s, p_vapour_pa)
        if self.wide_open:
            # Open onto the tank (above vapour pressure): a pocket left from a closure is filled at once.
            return JunctionResult(self.pressure_pa, (cp - self.pressure_pa) / b_up, math.nan, math.nan)
        q = max((cp - self.set_pa) / b_up, 0.0)
        return outlet_with_cavity(cp, b_up, q, cavity_m3, dt_s, p_vapour_pa)


TERMINAL_KEEP_MARGIN_BAR = 0.3
"""Sustaining, the valve holds the line's highest point this far above the transient line minimum. [bar]"""
TERMINAL_STROKE_S = 120.0
"""Time the set point takes between the tank pressure and the sustaining pressure. [s]"""
TERMINAL_SUSTAIN_FACTOR = 1.4
"""The valve goes to sustaining below this times the least flow that holds the open line full. [-]"""
TERMINAL_OPEN_FACTOR = 1.6
"""... and back to wide open above this times that flow. [-]"""


class _Interp:
    """Linear interpolation from the MOC nodes to fixed positions, section by section.

    A position on a junction belongs to the section downstream (a station's
    discharge side), as in the lumped profile.
    """

    def __init__(self, grid: MocGrid, bounds_m: list[float], x_m: NDArray[np.float64]):
        x = np.atleast_1d(np.asarray(x_m, dtype=float))
        sec = np.clip(np.searchsorted(np.asarray(bounds_m), x, side="right") - 1, 0, grid.n_sections - 1)
        start = np.asarray(grid.section_start)[sec]
        n = np.asarray(grid.reaches)[sec]
        dx = (np.asarray(bounds_m)[sec + 1] - np.asarray(bounds_m)[sec]) / n
        u = (x - np.asarray(bounds_m)[sec]) / dx
        j = np.clip(np.floor(u + 1e-9).astype(int), 0, n - 1)
        self.i0 = start + j
        self.i1 = self.i0 + 1
        self.w = np.clip(u - j, 0.0, 1.0)

    def values(self, left: NDArray[np.float64], right: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        right = left if right is None else right
        return (1.0 - self.w) * left[self.i0] + self.w * right[self.i1]


class MocPlant:
    """Transient plant: method of characteristics on the study line.

    Parameters
    ----------
    config : PlantConfig
        Line, drives, limits; ``pipeline.wave_speed_m_s`` sets the wave speed.
    flow_m3_s : float
        Initial flow. [m^3/s]
    speeds : tuple of float or None
        Initial station speeds; None starts from rest with every station
        ready to run (as ``LumpedPlant``). [-]
    moc : MocConfig or None
        Grid and options; the defaults when None.
    """

    def __init__(
        self,
        config: PlantConfig,
        flow_m3_s: float = 0.0,
        speeds: tuple[float, ...] | None = None,
        moc: MocConfig | None = None,
        terminal: Literal["auto", "manual"] = "auto",
    ):
        self.config = config
        self.moc = moc if moc is not None else config.moc
        self.line = Line.from_config(config)
        p = config.pipeline
        self._bounds = [s.position_km * 1e3 for s in p.stations] + [p.length_m]
        self.grid = build_grid(self._bounds, p.wave_speed_m_s, p.area_m2, p.density_kg_m3, p.elevation_m, self.moc)
        n_st = len(p.stations)
        self._speeds = tuple(float(v) for v in speeds) if speeds is not None else (0.0,) * n_st
        self._running = tuple(s > 0.0 for s in self._speeds)
        self._nu = p.viscosity_m2_s
        self._time = 0.0
        self._steps = 0
        rho = p.density_kg_m3
        self._stations = [
            PumpStationJunction(
                s.pump, rho, speed=self._speeds[k], suction_pressure_pa=p.inlet_pressure_bar * BAR if k == 0 else None
            )
            for k, s in enumerate(p.stations)
        ]
        self._p_vapour = self.moc.vapour_pressure_bar * BAR
        self._dvcm = self.moc.cavitation == "dvcm"
        self.terminal = terminal
        g = self.grid
        # Sustaining, the valve holds the line's highest point at the transient line minimum plus a margin.
        self._z_top = float(np.max(g.z_m))
        self.shut_in_min_bar = config.limits.line_pressure_min_transient_bar + TERMINAL_KEEP_MARGIN_BAR
        self.shut_in_bar = self.shut_in_min_bar + self.line.rho_g * (self._z_top - float(g.z_m[-1])) / BAR
        """Line-side set point of the sustaining valve: the static head that keeps the line full at rest. [bar]"""
        self.full_line_flow_m3_s = self._full_line_flow(self.shut_in_min_bar)
        """Least steady flow through the wide-open valve that keeps the line full. [m^3/s]"""
        tank = p.tank_pressure_bar * BAR
        keep = self.shut_in_bar * BAR
        self._valve = TerminalValve(tank, keep, (keep - tank) / TERMINAL_STROKE_S)
        self._junctions: list[Junction] = [*self._stations, self._valve]

        q0 = float(flow_m3_s)
        if speeds is None and terminal == "auto":
            # At rest: shut in, liquid-full, the static column held at the set point.
            p0 = self.shut_in_min_bar * BAR + self.line.rho_g * (self._z_top - g.z_m)
            q0 = 0.0
            self._valve.target, self._valve.set_pa = "sustain", keep
        else:
            dqdt = flow_derivative_m3_s2(self.line, q0, self._speeds, self._nu)
            p0 = lumped_profile_on_grid(self.line, self.grid, q0, dqdt, self._speeds, self._nu)
        self._state: MocState = uniform_state(p0, q0)

        self._line_nodes = np.ones(g.n_nodes, dtype=bool)
        self._line_nodes[list(g.section_end[:-1])] = False  # station suctions are not line nodes
        lim = config.limits
        lo, hi = lim.line_pressure_min_from_km * 1e3, lim.line_pressure_min_to_km * 1e3
        self._p_min_nodes = self._line_nodes & (g.x_m >= lo - 1e-6) & (g.x_m <= hi + 1e-6)
        self._to_profile = _Interp(g, self._bounds, self.line.x_m)
        self._to_route = _Interp(g, self._bounds, np.asarray(p.route_points_km, dtype=float) * 1e3)
        self._to_meter = _Interp(g, self._bounds, np.array([p.flow_meter_position_km * 1e3]))
        self._where = np.full(g.n_nodes, "line", dtype=object)
        for k, e in enumerate(g.section_end[:-1]):
            self._where[e] = f"{p.stations[k + 1].name} suction"
        self._where[g.section_end[-1]] = "tank farm"

        self._sep_active = np.zeros(g.n_nodes, dtype=bool)
        self._sep_open = np.zeros(g.n_nodes, dtype=bool)
        self._sep_end = np.zeros(g.n_nodes)
        self._vapour_peak_m3 = 0.0
        self._vapour_peak_t_s = 0.0
        self._sep_start = np.zeros(g.n_nodes)
        self._sep_vmax = np.zeros(g.n_nodes)
        self._sep_pmin = np.full(g.n_nodes, np.inf)
        self._events: list[ColumnSeparationEvent] = []
        self._p_env_min = self._state.p_pa.copy()
        self._p_env_max = self._state.p_pa.copy()
        self.volume_in_m3 = 0.0
        """Volume that entered the line at NPS-1 since the start. [m^3]"""
        self.volume_out_m3 = 0.0
        self._q_out = q0
        """Volume delivered to the tank farm since the start. [m^3]"""
        self._outputs = self._evaluate()

    # Plant interface ------------------------------------------------------
    @property
    def outputs(self) -> PlantOutputs:
        return self._outputs

    def set_viscosity(self, viscosity_m2_s: float) -> None:
        if not viscosity_m2_s > 0.0:
            raise ValueError(f"viscosity must be positive, got {viscosity_m2_s}")
        self._nu = float(viscosity_m2_s)

    def set_running(self, station: int, running: bool) -> None:
        r = list(self._running)
        r[station] = bool(running)
        self._running = tuple(r)

    def step(self, speed_setpoints: tuple[float, ...], dt_s: float) -> PlantOutputs:
        """Advance by ``dt_s`` with the drives ramping toward the setpoints.

        The MOC runs on its own clock ``k * grid.dt_s``; a cycle that is not a
        whole number of MOC steps leaves the remainder for the next call (the
        state then lags the plant clock by less than one MOC step).
        """
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be positive, got {dt_s}")
        new_speeds = ramp_speeds(self._speeds, speed_setpoints, self._running, self.config.drives.accel_per_s * dt_s)
        t0, t1 = self._time, self._time + dt_s
        dt = self.grid.dt_s
        n_target = int(math.floor(t1 / dt + 1e-9))
        gradient = self._gradient()
        brunone = self._brunone_k()
        pv = self._p_vapour if self._dvcm else None
        g = self.grid
        i_in, i_out = g.section_start[0], g.section_end[-1]
        q_out_old = self._q_out
        for k in range(self._steps + 1, n_target + 1):
            frac = (k * dt - t0) / dt_s
            for st, n0, n1 in zip(self._stations, self._speeds, new_speeds, strict=True):
                st.speed = n0 + frac * (n1 - n0)
            old = self._state
            if self.terminal == "auto":
                self._terminal_logic(old, dt)
            new = moc_step(g, old, self._junctions, gradient, brunone, pv)
            new = replace(new, t_s=k * dt)  # the clock from the step count, free of summed round-off
            self.volume_in_m3 += 0.5 * dt * (old.q_dn_m3_s[i_in] + new.q_dn_m3_s[i_in])
            # Through a shut valve nothing leaves, even while liquid still runs into a pocket at it.
            q_out = float(new.q_up_m3_s[i_out]) if self._valve.open else 0.0
            self.volume_out_m3 += 0.5 * dt * (q_out_old + q_out)
            q_out_old = q_out
            self._state = new
            self._track(new)
        self._q_out = q_out_old
        self._steps = max(self._steps, n_target)
        self._speeds = new_speeds
        self._time = t1
        self._outputs = self._evaluate()
        return self._outputs

    # Extra commands and records of the transient model --------------------
    def set_delivery_valve(self, open_: bool) -> None:
        """Open or shut (instantly) the delivery valve at the tank farm; the terminal logic stops acting."""
        self.terminal = "manual"
        self._valve.open = bool(open_)

    @property
    def delivery_valve_opening(self) -> float:
        """Set point of the delivery valve: 1 wide open (tank pressure), 0 sustaining the shut-in pressure. [-]"""
        return self._valve.opening

    def _full_line_flow(self, p_min_bar: float) -> float:
        """Least steady flow through the open valve that keeps every node at or above ``p_min_bar``. [m^3/s]

        With no station adding head (a stop, or NPS-1 alone upstream), the
        line between the high point and the tank farm is held up by its own
        friction: P(x) = P_tank + G(Q) (L - x) + rho g (z_L - z(x)).
        """
        p = self.config.pipeline
        g = self.grid
        x, z = g.x_m, g.z_m

        def low(q: float) -> float:
            gr = self.line.friction_gradient_pa_m(q, self._nu)
            return float(np.min(p.tank_pressure_bar * BAR + gr * (p.length_m - x) + self.line.rho_g * (z[-1] - z)))

        if low(0.0) >= p_min_bar * BAR:
            return 0.0
        lo, hi = 0.0, 2.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if low(mid) >= p_min_bar * BAR:
                hi = mid
            else:
                lo = mid
        return hi

    def _terminal_logic(self, s: MocState, dt_s: float) -> None:
        """The terminal's valve setting, decided before each MOC step on the delivered flow."""
        v = self._valve
        if v.shut:
            return
        q_out = float(s.q_up_m3_s[self.grid.section_end[-1]])
        if v.target == "sustain" and q_out >= TERMINAL_OPEN_FACTOR * self.full_line_flow_m3_s:
            v.target = "open"
        elif v.target == "open" and q_out < TERMINAL_SUSTAIN_FACTOR * self.full_line_flow_m3_s:
            v.target = "sustain"
        v.advance(dt_s)

    @property
    def state(self) -> MocState:
        return self._state

    @property
    def time_s(self) -> float:
        return self._time

    @property
    def cavitation_events(self) -> list[ColumnSeparationEvent]:
        """Every column separation so far: closed ones in closing order, then the open ones (``end_s`` None).

        A node that returns to vapour pressure within ``MocConfig.event_merge_gap_s``
        continues its event.
        """
        open_ = [
            self._event(int(i), None if self._sep_active[i] else float(self._sep_end[i]))
            for i in np.flatnonzero(self._sep_open)
        ]
        return [*self._events, *open_]

    def column_separation_summary(self) -> dict[str, float | int | list[tuple[float, float]]]:
        """Figures for a report: events, stretches that reached vapour pressure, peak vapour volume."""
        ev = self.cavitation_events
        x_km, p_min_bar, _ = self.pressure_envelope_bar()
        hit = p_min_bar <= self.moc.vapour_pressure_bar + 1e-9
        stretches: list[tuple[float, float]] = []
        for i in np.flatnonzero(hit):
            if stretches and i > 0 and hit[i - 1]:
                stretches[-1] = (stretches[-1][0], float(x_km[i]))
            else:
                stretches.append((float(x_km[i]), float(x_km[i])))
        return {
            "events": len(ev),
            "nodes": len({e.x_km for e in ev}),
            "first_s": min((e.start_s for e in ev), default=math.nan),
            "last_end_s": max((e.end_s if e.end_s is not None else self._time for e in ev), default=math.nan),
            "longest_s": max(((e.end_s if e.end_s is not None else self._time) - e.start_s for e in ev), default=0.0),
            "peak_vapour_m3": self._vapour_peak_m3,
            "peak_vapour_t_s": self._vapour_peak_t_s,
            "open_vapour_m3": float(np.sum(self._state.cavity_m3)),
            "stretches_km": stretches,
        }

    def pressure_envelope_bar(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Positions [km] and lowest / highest pressure at each MOC node over every sub-step so far. [bar]"""
        return self.grid.x_m / 1e3, self._p_env_min / BAR, self._p_env_max / BAR

    def line_pack_m3(self) -> float:
        """Liquid stored by compressibility less the vapour cavities (reference 0 Pa); changes by the net inflow. [m^3]"""
        return line_pack_m3(self.grid, self._state)

    # Internals ------------------------------------------------------------
    def _gradient(self):
        p = self.config.pipeline
        nu, d, eps, rho = self._nu, p.diameter_m, p.roughness_m, p.density_kg_m3
        tol = self.config.numerics.colebrook_tolerance

        def gradient(q: NDArray[np.float64]) -> NDArray[np.float64]:
            return friction_gradient_array_pa_m(q, nu, d, eps, rho, tol)

        return gradient

    def _brunone_k(self) -> float:
        if self.moc.unsteady_friction != "brunone":
            return 0.0
        if self.moc.brunone_k is not None:
            return self.moc.brunone_k
        p = self.config.pipeline
        q = float(np.mean(np.abs(self._state.q_dn_m3_s)))
        return vardy_brunone_k(q * p.diameter_m / (p.area_m2 * self._nu))

    def _track(self, s: MocState) -> None:
        np.minimum(self._p_env_min, s.p_pa, out=self._p_env_min)
        np.maximum(self._p_env_max, s.p_pa, out=self._p_env_max)
        # A cavitating station suction sits at p_v with no pocket: the pressure flags it too.
        if self._dvcm:
            sep = (s.cavity_m3 > 0.0) | (s.p_pa <= self._p_vapour)
        else:
            sep = s.p_pa < self._p_vapour
        if not (sep.any() or self._sep_open.any()):
            return
        vol = float(np.sum(s.cavity_m3))
        if vol > self._vapour_peak_m3:
            self._vapour_peak_m3, self._vapour_peak_t_s = vol, s.t_s
        # An event closes only after a gap of event_merge_gap_s, so DVCM chatter at a node is one event.
        closing = self._sep_open & ~sep & self._sep_active
        self._sep_end[closing] = s.t_s
        expired = self._sep_open & ~sep & (s.t_s - self._sep_end > self.moc.event_merge_gap_s - 1e-9)
        for i in np.flatnonzero(expired):
            self._events.append(self._event(int(i), float(self._sep_end[i])))
        self._sep_open[expired] = False
        started = sep & ~self._sep_open
        self._sep_start[started] = s.t_s
        self._sep_vmax[started] = 0.0
        self._sep_pmin[started] = np.inf
        self._sep_open |= sep
        np.maximum(self._sep_vmax, np.where(sep, s.cavity_m3, 0.0), out=self._sep_vmax)
        np.minimum(self._sep_pmin, np.where(sep, s.p_pa, np.inf), out=self._sep_pmin)
        self._sep_active = sep

    def _event(self, i: int, end_s: float | None) -> ColumnSeparationEvent:
        return ColumnSeparationEvent(
            x_km=float(self.grid.x_m[i] / 1e3),
            where=str(self._where[i]),
            start_s=float(self._sep_start[i]),
            end_s=end_s,
            max_volume_m3=float(self._sep_vmax[i]),
            min_pressure_bar=float(self._sep_pmin[i] / BAR),
        )

    def _evaluate(self) -> PlantOutputs:
        g, s = self.grid, self._state
        p = self.config.pipeline
        pr = s.p_pa
        suction = (p.inlet_pressure_bar * BAR, *(float(pr[e]) for e in g.section_end[:-1]))
        discharge = tuple(float(pr[i]) for i in g.section_start)
        on_line = self._to_profile.values(pr)
        # The minimum over the MOC nodes catches wave fronts between profile nodes; the profile nodes
        # in Line.p_min_mask add the exact ends of the masked stretch (190 km is not a MOC node).
        masked = np.where(self._p_min_nodes, pr, np.inf)
        masked_line = np.where(self.line.p_min_mask, on_line, np.inf)
        i_min, j_min = int(np.argmin(masked)), int(np.argmin(masked_line))
        if masked_line[j_min] < masked[i_min]:
            min_pa, min_x_km = float(masked_line[j_min]), float(self.line.x_m[j_min] / 1e3)
        else:
            min_pa, min_x_km = float(masked[i_min]), float(g.x_m[i_min] / 1e3)
        slack = bool(np.any(pr < p.atmospheric_pressure_bar * BAR) or np.any(s.cavity_m3 > 0.0))
        max_bar = float(pr.max() / BAR)
        prof = Profile(
            x_km=self.line.x_m / 1e3,
            pressure_bar=on_line / BAR,
            suction_bar=tuple(v / BAR for v in suction),
            discharge_bar=tuple(v / BAR for v in discharge),
            floored=slack,
            min_line_bar=min_pa / BAR,
            min_line_x_km=min_x_km,
            max_bar=max_bar,
        )
        flow = float(self._to_meter.values(s.q_dn_m3_s, s.q_up_m3_s)[0])
        return PlantOutputs(
            time_s=self._time,
            flow_m3_s=flow,
            speeds=self._speeds,
            running=self._running,
            suction_bar=prof.suction_bar,
            discharge_bar=prof.discharge_bar,
            route_pressure_bar=tuple(float(v) / BAR for v in self._to_route.values(pr)),
            tank_pressure_bar=float(pr[g.section_end[-1]] / BAR),
            min_line_bar=prof.min_line_bar,
            min_line_x_km=prof.min_line_x_km,
            max_pressure_bar=max_bar,
            viscosity_m2_s=self._nu,
            slack_line=slack,
            profile=prof,
            # The NPS-1 discharge node: the flow leaving the head station into the line.
            head_flow_m3_s=float(s.q_dn_m3_s[g.section_start[0]]),
        )

