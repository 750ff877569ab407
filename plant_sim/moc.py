"""Method of characteristics for 1-D compressible liquid flow, eq. (4)-(5) of the study.

Pure numerics: no I/O, no clock, no asyncio. The line is a chain of
sections (pipes) joined by junctions; a junction is a small object that
solves the boundary condition at one end or between two sections (a supply
tank, a pump station with its check valve and bypass, a tank farm with its
delivery valve, or a prescribed flow for verification).

In pressure/flow form, with B = rho c / A the line impedance [Pa s/m^3] and
G(Q) the friction gradient [Pa/m], the characteristics at Courant number 1
(dx = c dt) are

    C+ (from node A = i-1):  P_i = C_P - B Q_i,  C_P = P_A + B Q_A - G(Q_A) dx - rho g (z_i - z_A)
    C- (from node B = i+1):  P_i = C_M + B Q_i,  C_M = P_B - B Q_B + G(Q_B) dx + rho g (z_B - z_i)

Friction is quasi-steady and first order (evaluated at the foot of each
characteristic). For a uniform steady flow this makes
``P_i - P_(i-1) = -G(Q) dx - rho g (z_i - z_(i-1))`` exactly, which is the
lumped model's profile (9) at the nodes: the lumped steady profile *is* the
discrete steady state of this scheme, whatever the grid.

Column separation uses the discrete vapour cavity model (DVCM): where the
liquid solution falls below the vapour pressure the node is held at it, the
flows on its two faces separate and the difference fills a vapour cavity,
which collapses when its volume returns to zero. The nodes where this
happens are reported (``MocState.cavity_m3``), never silently clipped; with
``cavitation = "flag"`` the liquid solution is kept below vapour pressure and
only flagged.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

from oilline.config import G_M_S2, MocConfig, PumpCurve
from oilline.hydraulics.pump import station_pressure_rise_pa

__all__ = [
    "MocConfig",
    "MocGrid",
    "MocState",
    "JunctionResult",
    "Junction",
    "PressureBoundary",
    "FlowBoundary",
    "DeliveryValve",
    "PumpStationJunction",
    "FrictionGradient",
    "build_grid",
    "uniform_state",
    "moc_step",
    "station_flow_m3_s",
    "vardy_brunone_k",
    "line_pack_m3",
    "characteristic_constants",
]

BAR = 1e5

FrictionGradient = Callable[[NDArray[np.float64]], NDArray[np.float64]]
"""Quasi-steady friction gradient G(Q), signed with Q. [Pa/m]"""


@dataclass(frozen=True)
class MocGrid:
    """Nodes of all sections in one array, section by section.

    A junction between sections k and k+1 has two nodes at the same x: the
    last node of section k (upstream side, e.g. a station's suction) and the
    first node of section k+1 (downstream side, its discharge). Reach arrays
    have one entry per pair of consecutive nodes; pairs that straddle a
    junction are not reaches (``reach_valid`` False).
    """

    x_m: NDArray[np.float64]
    z_m: NDArray[np.float64]
    dt_s: float
    area_m2: float
    density_kg_m3: float
    section_start: tuple[int, ...]
    section_end: tuple[int, ...]
    reaches: tuple[int, ...]
    wave_speed_m_s: tuple[float, ...]
    """Wave speed of each section after the Courant-1 adjustment. [m/s]"""
    wave_speed_adjustment: tuple[float, ...]
    """c_section / c_configured - 1, per section. [-]"""
    reach_dx_m: NDArray[np.float64]
    reach_impedance: NDArray[np.float64]
    """B = rho c / A of each reach. [Pa s/m^3]"""
    reach_dz_pa: NDArray[np.float64]
    """rho g (z[j+1] - z[j]) of each reach. [Pa]"""
    reach_wave_speed_m_s: NDArray[np.float64]
    reach_valid: NDArray[np.bool_]
    interior: NDArray[np.bool_]
    """Nodes solved by both characteristics (not a section end). """

    @property
    def n_nodes(self) -> int:
        return int(self.x_m.size)

    @property
    def n_sections(self) -> int:
        return len(self.section_start)

    def impedance(self, section: int) -> float:
        """B of a section. [Pa s/m^3]"""
        return self.density_kg_m3 * self.wave_speed_m_s[section] / self.area_m2


def _sync_hint(lengths: Sequence[float], wave_speed: float, cycle: float, max_adj: float) -> str:
    good = []
    longest = max(lengths)
    for m in range(1, 41):
        n = round(m * longest / (wave_speed * cycle))
        if n >= 1 and abs(m * longest / (n * cycle * wave_speed) - 1.0) <= max_adj:
            good.append(n)
    return ", ".join(str(n) for n in sorted(set(good))[:8]) or "none below 40 steps per cycle"


def build_grid(
    section_bounds_m: Sequence[float],
    wave_speed_m_s: float,
    area_m2: float,
    density_kg_m3: float,
    elevation_m: Callable[[NDArray[np.float64]], NDArray[np.float64]],
    config: MocConfig,
) -> MocGrid:
    """The Courant-1 grid of a chain of sections.

    Parameters
    ----------
    section_bounds_m : sequence of float
        Positions of the junctions, first and last included (x_0 < ... < x_K). [m]
    wave_speed_m_s : float
        Configured acoustic wave speed. [m/s]
    area_m2 : float
        Internal cross-section. [m^2]
    density_kg_m3 : float
        Oil density. [kg/m^3]
    elevation_m : callable
        z(x) for an array of positions. [m]

    Raises
    ------
    ValueError
        When fitting the grid to the cycle would change the wave speed by
        more than ``config.max_wave_speed_adjustment``.
    """
    bounds = [float(b) for b in section_bounds_m]
    if len(bounds) < 2 or any(b <= a for a, b in zip(bounds, bounds[1:], strict=False)):
        raise ValueError(f"section bounds {bounds} must have at least two strictly increasing entries")
    lengths = [b - a for a, b in zip(bounds, bounds[1:], strict=False)]
    longest = max(lengths)
    c0 = float(wave_speed_m_s)
    if config.reaches_per_section is not None:
        dt = longest / (config.reaches_per_section * c0)
    else:
        dt = config.time_step_s
    if config.sync_cycle_s is not None:
        m = max(1, round(config.sync_cycle_s / dt))
        dt = config.sync_cycle_s / m
    reaches = []
    for length in lengths:
        if config.reaches_per_section is not None and length == longest:
            reaches.append(config.reaches_per_section)
        else:
            reaches.append(max(1, round(length / (c0 * dt))))
    speeds = [length / (n * dt) for length, n in zip(lengths, reaches, strict=True)]
    adjust = [c / c0 - 1.0 for c in speeds]
    worst = max(abs(a) for a in adjust)
    if worst > config.max_wave_speed_adjustment + 1e-12:
        hint = ""
        if config.sync_cycle_s is not None:
            hint = (
                f"; reaches_per_section values that fit a {config.sync_cycle_s:g} s cycle: "
                f"{_sync_hint(lengths, c0, config.sync_cycle_s, config.max_wave_speed_adjustment)}"
                ", or set sync_cycle_s = None"
            )
        raise ValueError(
            f"the Courant-1 grid (dt = {dt:.6g} s, reaches {reaches}) changes the wave speed by "
            f"{worst:.3%}, above max_wave_speed_adjustment = {config.max_wave_speed_adjustment:.3%}{hint}"
        )
    xs, starts, ends, c_node = [], [], [], []
    offset = 0
    for k, n in enumerate(reaches):
        xk = np.linspace(bounds[k], bounds[k + 1], n + 1)
        xs.append(xk)
        starts.append(offset)
        ends.append(offset + n)
        c_node.append(np.full(n + 1, speeds[k]))
        offset += n + 1
    x = np.concatenate(xs)
    z = np.asarray(elevation_m(x), dtype=float) * np.ones_like(x)
    c_nodes = np.concatenate(c_node)
    valid = np.ones(x.size - 1, dtype=bool)
    valid[np.asarray(ends[:-1], dtype=int)] = False
    interior = np.ones(x.size, dtype=bool)
    interior[np.asarray(starts, dtype=int)] = False
    interior[np.asarray(ends, dtype=int)] = False
    c_reach = c_nodes[:-1]
    return MocGrid(
        x_m=x,
        z_m=z,
        dt_s=dt,
        area_m2=float(area_m2),
        density_kg_m3=float(density_kg_m3),
        section_start=tuple(starts),
        section_end=tuple(ends),
        reaches=tuple(reaches),
        wave_speed_m_s=tuple(speeds),
        wave_speed_adjustment=tuple(adjust),
        reach_dx_m=np.where(valid, np.diff(x), 0.0),
        reach_impedance=density_kg_m3 * c_reach / area_m2,
        reach_dz_pa=np.where(valid, density_kg_m3 * G_M_S2 * np.diff(z), 0.0),
        reach_wave_speed_m_s=c_reach,
        reach_valid=valid,
        interior=interior,
    )


@dataclass(frozen=True)
class MocState:
    """Pressures, face flows and vapour cavities on the grid at one time level.

    ``q_up`` is the flow on a node's upstream face (arriving from the reach
    on its left), ``q_dn`` on its downstream face; they differ only where a
    vapour cavity sits at the node.
    """

    t_s: float
    p_pa: NDArray[np.float64]
    """Absolute pressure at each node. [Pa]"""
    q_up_m3_s: NDArray[np.float64]
    q_dn_m3_s: NDArray[np.float64]
    cavity_m3: NDArray[np.float64]
    """Vapour volume at each node. [m^3]"""
    q_up_prev_m3_s: NDArray[np.float64]
    q_dn_prev_m3_s: NDArray[np.float64]
    """Face flows one step earlier (for the unsteady-friction time derivative). [m^3/s]"""


def uniform_state(p_pa: NDArray[np.float64], q_m3_s: NDArray[np.float64] | float, t_s: float = 0.0) -> MocState:
    """A liquid state (no cavity) with the same flow on both faces of each node."""
    p = np.array(p_pa, dtype=float)
    q = np.broadcast_to(np.asarray(q_m3_s, dtype=float), p.shape).copy()
    return MocState(
        t_s=t_s,
        p_pa=p,
        q_up_m3_s=q.copy(),
        q_dn_m3_s=q.copy(),
        cavity_m3=np.zeros_like(p),
        q_up_prev_m3_s=q.copy(),
        q_dn_prev_m3_s=q.copy(),
    )


class JunctionResult(NamedTuple):
    """Solution at a junction. Sides that do not exist are NaN."""

    p_up_pa: float
    q_up_m3_s: float
    p_dn_pa: float
    q_dn_m3_s: float
    cavity_m3: float = 0.0
    """Vapour volume on the upstream side (a station's suction). [m^3]"""


class Junction(Protocol):
    """Boundary condition at a line end or between two sections.

    ``cp``/``b_up`` come from the section upstream (None at the line inlet),
    ``cm``/``b_dn`` from the section downstream (None at the outlet).
    ``p_vapour_pa`` is None when cavities are only flagged.
    """

    def solve(
        self,
        t_s: float,
        cp: float | None,
        b_up: float | None,
        cm: float | None,
        b_dn: float | None,
        cavity_m3: float,
        dt_s: float,
        p_vapour_pa: float | None,
    ) -> JunctionResult: ...


_NAN = math.nan


def _outlet_with_cavity(
    cp: float, b: float, q_out: float, cavity_m3: float, dt_s: float, p_vapour_pa: float | None
) -> JunctionResult:
    """An outlet that draws ``q_out`` from the line; a vapour cavity forms when that pulls below p_v."""
    p = cp - b * q_out
    if p_vapour_pa is None or (cavity_m3 <= 0.0 and p >= p_vapour_pa):
        return JunctionResult(p, q_out, _NAN, _NAN, 0.0)
    q_in = (cp - p_vapour_pa) / b
    vol = cavity_m3 + dt_s * (q_out - q_in)
    if vol <= 0.0:
        return JunctionResult(p, q_out, _NAN, _NAN, 0.0)
    return JunctionResult(p_vapour_pa, q_in, _NAN, _NAN, vol)


@dataclass
class PressureBoundary:
    """A reservoir at fixed pressure, at the line inlet or outlet. [Pa]"""

    pressure_pa: float

    def solve(self, t_s, cp, b_up, cm, b_dn, cavity_m3, dt_s, p_vapour_pa) -> JunctionResult:
        if cm is not None and b_dn is not None:
            return JunctionResult(_NAN, _NAN, self.pressure_pa, (self.pressure_pa - cm) / b_dn)
        if cp is None or b_up is None:
            raise ValueError("PressureBoundary needs a section on one side")
        return JunctionResult(self.pressure_pa, (cp - self.pressure_pa) / b_up, _NAN, _NAN)


@dataclass
class FlowBoundary:
    """A prescribed flow Q(t) at the line outlet (a valve moved by a law), for verification. [m^3/s]"""

    flow_m3_s: Callable[[float], float]

    def solve(self, t_s, cp, b_up, cm, b_dn, cavity_m3, dt_s, p_vapour_pa) -> JunctionResult:
        if cp is None or b_up is None:
            raise ValueError("FlowBoundary is an outlet boundary")
        return _outlet_with_cavity(cp, b_up, float(self.flow_m3_s(t_s)), cavity_m3, dt_s, p_vapour_pa)


@dataclass
class DeliveryValve:
    """The tank farm at x = L: fixed pressure while the delivery valve is open, no flow when shut.

    Reverse flow from the tank into the line is allowed while open (the tank
    farm is a reservoir, not a check valve).
    """

    pressure_pa: float
    open: bool = True

    def solve(self, t_s, cp, b_up, cm, b_dn, cavity_m3, dt_s, p_vapour_pa) -> JunctionResult:
        if cp is None or b_up is None:
            raise ValueError("DeliveryValve is an outlet boundary")
        if self.open:
            # Open onto the tank (above vapour pressure): a pocket left from a closure is filled at once.
            return JunctionResult(self.pressure_pa, (cp - self.pressure_pa) / b_up, _NAN, _NAN)
        return _outlet_with_cavity(cp, b_up, 0.0, cavity_m3, dt_s, p_vapour_pa)


def station_flow_m3_s(
    delta_c_pa: float, impedance_sum: float, speed: float, curve: PumpCurve, density_kg_m3: float
) -> float:
    """Flow through a pump station with check valve and bypass, from the characteristics on both sides.

    Solves ``delta_c + B_sum Q = rho g max(a0 n^2 - a1 Q^2, 0)`` for Q >= 0,
    where ``delta_c`` is C_M (discharge side) minus the suction-side
    constant (C_P, or a fixed suction pressure). The left side grows and the
    pump head falls with Q, so the root is unique; if the pumps cannot open
    the check valve even at Q = 0 the flow is 0.

    Parameters
    ----------
    delta_c_pa : float
        C_M - C_P. [Pa]
    impedance_sum : float
        B on the suction side (0 for a fixed suction pressure) plus B on the discharge side. [Pa s/m^3]
    speed : float
        Relative speed n. [-]
    """
    rho_g = density_kg_m3 * G_M_S2
    shut_off = rho_g * curve.a0_m * speed * speed
    if delta_c_pa >= shut_off:
        return 0.0
    deficit = shut_off - delta_c_pa
    a = rho_g * curve.a1_s2_m5
    # Root of a Q^2 + B Q - deficit = 0 in the form that stays exact when a -> 0.
    q = 2.0 * deficit / (impedance_sum + math.sqrt(impedance_sum * impedance_sum + 4.0 * a * deficit))
    if a > 0.0 and a * q * q > shut_off:
        # Beyond the pumps' zero-head flow the bypass carries it with no head gain.
        q = -delta_c_pa / impedance_sum
    return q


@dataclass
class PumpStationJunction:
    """A pump station: speed-driven pump curve, check valve and bypass.

    With ``suction_pressure_pa`` set it is the line inlet fed from a supply
    tank (NPS-1). Otherwise it joins two sections, and its suction cannot be
    pulled below vapour pressure: there the pumps cavitate and their head
    breaks down, so they pass no more than the liquid reaching them
    (``q_dn = min(pump flow with suction at p_v, max(q_in, 0))``); when the
    liquid recedes from the suction a vapour pocket opens there (DVCM) and
    must refill before the liquid solution returns. If the discharge side
    would fall below vapour pressure too, the bypass joins it to the same
    pocket.
    """

    curve: PumpCurve
    density_kg_m3: float
    speed: float = 0.0
    suction_pressure_pa: float | None = None

    def _rise(self, q: float) -> float:
        return station_pressure_rise_pa(self.speed, q, self.curve, self.density_kg_m3)

    def _fed(self, p_s: float, cm: float, b_dn: float) -> tuple[float, float]:
        """Flow and discharge pressure with the suction held at ``p_s``."""
        q = station_flow_m3_s(cm - p_s, b_dn, self.speed, self.curve, self.density_kg_m3)
        return q, (p_s + self._rise(q) if q > 0.0 else cm)

    def _liquid(self, cp: float, b_up: float, cm: float, b_dn: float) -> JunctionResult:
        q = station_flow_m3_s(cm - cp, b_up + b_dn, self.speed, self.curve, self.density_kg_m3)
        p_s = cp - b_up * q
        return JunctionResult(p_s, q, p_s + self._rise(q) if q > 0.0 else cm, q, 0.0)

    def _vapour(
        self, cp: float, b_up: float, cm: float, b_dn: float, cavity_m3: float, dt_s: float, p_v: float
    ) -> JunctionResult:
        q_in = (cp - p_v) / b_up
        q_pump, p_d = self._fed(p_v, cm, b_dn)
        q_dn = min(q_pump, max(q_in, 0.0))
        if q_dn < q_pump:
            p_d = cm + b_dn * q_dn
        if p_d < p_v:
            # The discharge side recedes too: the bypass opens onto the same pocket, held at p_v.
            q_dn, p_d = (p_v - cm) / b_dn, p_v
        vol = cavity_m3 + dt_s * (q_dn - q_in)
        return JunctionResult(p_v, q_in, p_d, q_dn, max(vol, 0.0) if cavity_m3 <= 0.0 else vol)

    def solve(self, t_s, cp, b_up, cm, b_dn, cavity_m3, dt_s, p_vapour_pa) -> JunctionResult:
        if cm is None or b_dn is None:
            raise ValueError("a pump station needs a section downstream")
        if self.suction_pressure_pa is not None:
            q, p_d = self._fed(self.suction_pressure_pa, cm, b_dn)
            return JunctionResult(_NAN, _NAN, p_d, q, 0.0)
        if cp is None or b_up is None:
            raise ValueError("a station between sections needs a section upstream")
        if cavity_m3 <= 0.0:
            liquid = self._liquid(cp, b_up, cm, b_dn)
            if p_vapour_pa is None or liquid.p_up_pa >= p_vapour_pa:
                return liquid
        if p_vapour_pa is None:
            raise ValueError("a suction cavity exists only under the DVCM (p_vapour_pa set)")
        vapour = self._vapour(cp, b_up, cm, b_dn, cavity_m3, dt_s, p_vapour_pa)
        if vapour.cavity_m3 > 0.0 or cavity_m3 <= 0.0:
            return vapour
        # The pocket has refilled: liquid again, unless the pumps still pull the suction down.
        liquid = self._liquid(cp, b_up, cm, b_dn)
        if liquid.p_up_pa >= p_vapour_pa:
            return liquid
        return vapour._replace(cavity_m3=0.0)


def vardy_brunone_k(reynolds: float) -> float:
    """Brunone coefficient k = sqrt(C*)/2 from Vardy's shear-decay coefficient C*. [-]

    C* = 0.00476 (laminar), C* = 7.41 / Re^log10(14.3 / Re^0.05) (turbulent);
    Vardy & Brown (1995), as used by Bergant, Simpson & Vitkovsky (2001).
    """
    if reynolds < 2000.0:
        c_star = 0.00476
    else:
        c_star = 7.41 / reynolds ** math.log10(14.3 / reynolds**0.05)
    return 0.5 * math.sqrt(c_star)


def characteristic_constants(
    grid: MocGrid,
    state: MocState,
    grad_dn: NDArray[np.float64],
    grad_up: NDArray[np.float64],
    brunone_k: float = 0.0,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """C_P and C_M of every node (entries at section ends that have no such characteristic are meaningless).

    Parameters
    ----------
    grad_dn, grad_up : ndarray
        Quasi-steady friction gradient at each node's downstream / upstream face flow. [Pa/m]
    brunone_k : float
        Unsteady-friction coefficient; 0 for quasi-steady friction. [-]
    """
    p, qd, qu = state.p_pa, state.q_dn_m3_s, state.q_up_m3_s
    b = grid.reach_impedance
    dx = grid.reach_dx_m
    dz = grid.reach_dz_pa
    fric_plus = grad_dn[:-1]
    fric_minus = grad_up[1:]
    if brunone_k > 0.0:
        # Brunone (Vitkovsky form): k rho / A (dQ/dt + c sign(Q) |dQ/dx|) at the foot of each characteristic.
        dt = grid.dt_s
        c = grid.reach_wave_speed_m_s
        dqdx = np.where(grid.reach_valid, (qu[1:] - qd[:-1]) / np.where(dx > 0.0, dx, 1.0), 0.0)
        kr = brunone_k * grid.density_kg_m3 / grid.area_m2
        fric_plus = fric_plus + kr * ((qd[:-1] - state.q_dn_prev_m3_s[:-1]) / dt + c * np.sign(qd[:-1]) * np.abs(dqdx))
        fric_minus = fric_minus + kr * ((qu[1:] - state.q_up_prev_m3_s[1:]) / dt + c * np.sign(qu[1:]) * np.abs(dqdx))
    cp = np.empty_like(p)
    cm = np.empty_like(p)
    cp[0] = math.nan
    cm[-1] = math.nan
    cp[1:] = p[:-1] + b * qd[:-1] - fric_plus * dx - dz
    cm[:-1] = p[1:] - b * qu[1:] + fric_minus * dx + dz
    return cp, cm


def moc_step(
    grid: MocGrid,
    state: MocState,
    junctions: Sequence[Junction],
    gradient: FrictionGradient,
    brunone_k: float = 0.0,
    vapour_pressure_pa: float | None = None,
) -> MocState:
    """Advance the line by one time step ``grid.dt_s``.

    Parameters
    ----------
    junctions : sequence of Junction
        ``n_sections + 1`` boundary conditions: the inlet, one between each
        pair of sections, the outlet. They are called with the time at the
        end of the step.
    gradient : callable
        Quasi-steady friction gradient G(Q). [Pa/m]
    brunone_k : float
        Unsteady-friction coefficient, 0 for none. [-]
    vapour_pressure_pa : float or None
        Vapour pressure for the DVCM; None keeps the liquid solution everywhere. [Pa]
    """
    if len(junctions) != grid.n_sections + 1:
        raise ValueError(f"{grid.n_sections} sections need {grid.n_sections + 1} junctions, got {len(junctions)}")
    dt = grid.dt_s
    t_next = state.t_s + dt
    cav_old = state.cavity_m3 > 0.0
    if cav_old.any():
        # The faces differ only at cavities: one friction call on both, its set-up cost paid once.
        n = state.q_dn_m3_s.size
        both = gradient(np.concatenate([state.q_dn_m3_s, state.q_up_m3_s[cav_old]]))
        grad_dn = both[:n]
        grad_up = grad_dn.copy()
        grad_up[cav_old] = both[n:]
    else:
        grad_dn = grad_up = gradient(state.q_dn_m3_s)
    cp, cm = characteristic_constants(grid, state, grad_dn, grad_up, brunone_k)

    # Interior nodes: both characteristics meet; B is the same on both sides inside a section.
    b_node = np.empty_like(cp)
    b_node[:-1] = grid.reach_impedance
    b_node[-1] = grid.reach_impedance[-1]
    p_new = 0.5 * (cp + cm)
    q_new = (cp - cm) / (2.0 * b_node)
    q_up = q_new
    q_dn = q_new.copy()
    cavity = np.zeros_like(p_new)
    if vapour_pressure_pa is not None:
        pv = vapour_pressure_pa
        candidate = grid.interior & (cav_old | (p_new < pv))
        if candidate.any():
            idx = np.flatnonzero(candidate)
            qu_c = (cp[idx] - pv) / b_node[idx]
            qd_c = (pv - cm[idx]) / b_node[idx]
            vol = state.cavity_m3[idx] + dt * (qd_c - qu_c)
            # A cavity whose volume would turn negative has collapsed: the node is liquid again.
            keep = vol > 0.0
            k = idx[keep]
            p_new[k] = pv
            q_up[k] = qu_c[keep]
            q_dn[k] = qd_c[keep]
            cavity[k] = vol[keep]

    starts, ends = grid.section_start, grid.section_end
    n_sec = grid.n_sections
    for j, junction in enumerate(junctions):
        e = ends[j - 1] if j > 0 else None
        s = starts[j] if j < n_sec else None
        res = junction.solve(
            t_next,
            float(cp[e]) if e is not None else None,
            grid.impedance(j - 1) if e is not None else None,
            float(cm[s]) if s is not None else None,
            grid.impedance(j) if s is not None else None,
            float(state.cavity_m3[e]) if e is not None else 0.0,
            dt,
            vapour_pressure_pa,
        )
        if e is not None:
            p_new[e] = res.p_up_pa
            q_up[e] = q_dn[e] = res.q_up_m3_s
            cavity[e] = res.cavity_m3
        if s is not None:
            p_new[s] = res.p_dn_pa
            q_up[s] = q_dn[s] = res.q_dn_m3_s
            cavity[s] = 0.0
    return MocState(
        t_s=t_next,
        p_pa=p_new,
        q_up_m3_s=q_up,
        q_dn_m3_s=q_dn,
        cavity_m3=cavity,
        q_up_prev_m3_s=state.q_up_m3_s,
        q_dn_prev_m3_s=state.q_dn_m3_s,
    )


def line_pack_m3(grid: MocGrid, state: MocState, p_ref_pa: float = 0.0) -> float:
    """Liquid volume in the line beyond its geometric volume at ``p_ref_pa``. [m^3]

    Compressibility stores A dx (P - P_ref) / (rho c^2) per reach; a vapour
    cavity displaces its own volume of liquid. The change of this figure
    over time equals the net inflow (continuity (4)), which the tests use to
    check volume conservation.
    """
    p = state.p_pa - p_ref_pa
    c = grid.reach_wave_speed_m_s
    mean = 0.5 * (p[:-1] + p[1:])
    stored = grid.area_m2 * grid.reach_dx_m * mean / (grid.density_kg_m3 * c * c)
    return float(np.sum(stored[grid.reach_valid]) - np.sum(state.cavity_m3))
