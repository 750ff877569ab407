"""The last word before the pumps: every limit of the line, predicted from the model, held.

Whatever proposed the speeds (the MPC, the PID fallback, Manual, a start-up
or stop plan, a restored state), :meth:`SafetyLayer.enforce` returns speeds
that keep, now and over the prediction horizon,

* every running station's discharge pressure below P_max, its pressure rise
  below dP max and, where it has one, its suction above the minimum;
* the line pressure above P_min on the route where it applies (the
  operating minimum in operation, the transient minimum while starting; a
  stop takes the line to rest, which drains its high points whatever the
  speeds) and below P_max everywhere;
* every discharge pressure's change in one cycle inside the rate limit;
* every speed inside its range and its rate limit;

each with a margin (``SafetySettings``), so the station PLCs' own
interlocks never have to act.

The line state comes from the reconciled transmitters
(``controller.redundancy``): a bad transmitter is replaced by the model's
estimate from the others. When the state rests on the model alone (the fit
cannot determine the flow) every margin grows by ``degraded_margin_bar``
and the flow is taken at both ends of an uncertainty band: the most
conservative direction.

Prediction, in the rigid column: at fixed speeds every pressure is affine
in the stations' rises, P(x) = P_in + sum_k c_k(x) r_k + static part, with
c_k(x) = [station k upstream of x] - x / L (friction and inertia are both
uniform along the column, so they cancel out of every pressure). A command
moves the rises at once (the flow cannot jump: the column's inertia), then
the flow follows the driving pressure with the line's time constant T =
(rho L / A) / (-dB/dQ); after the horizon H it has covered 1 - exp(-H/T)
of its way. The predicted pressures are the measured ones plus the
model's change, so a static model error cancels. Pressures are linear in
Q^2 at fixed speeds, so the two ends (now, and after H) bound every state
in between.

When the proposal breaks a predicted limit, a small QP finds the nearest
speeds that do not (linearised, exact L1 penalty on what cannot be met
within one cycle's rate; checked on the exact prediction, at most a few
passes); a limit that is already broken may not get worse. The speed range
and rate clamp comes last, so nothing after it can leave the range.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import qpsolvers
from numpy.typing import NDArray

from controller.redundancy import LineObservationModel, Reconciler, Reconciliation
from controller.settings import RedundancySettings, SafetySettings
from oilline.config import G_M_S2, PlantConfig
from oilline.hydraulics.line import Line
from oilline.signals import TANK_PRESSURE, route_tag, station_tag

__all__ = ["Phase", "LineView", "SafetyDecision", "SafetyLayer"]

log = logging.getLogger(__name__)

BAR = 1e5
Phase = Literal["operation", "starting", "stopping"]
_L1_PENALTY = 1e4
"""Cost of one bar beyond a limit against one unit of speed-squared away from the proposal."""
_TOLERANCE_BAR = 1e-4
"""A predicted excess this small is numerical, not a limit broken. [bar]"""


@dataclass(frozen=True)
class SafetyDecision:
    """What the last word did this cycle."""

    speeds: tuple[float, ...]
    intervened: bool
    """The speeds differ from the range-and-rate-clamped proposal."""
    binding: tuple[str, ...]
    """The limits that bound the command (predicted within their margin)."""
    min_margin_bar: float
    """Smallest predicted distance to any pressure limit, before its margin. [bar]"""
    degraded: bool
    """The line state rested on the model, not on the transmitters."""
    status: str = "ok"


@dataclass(frozen=True)
class _Rows:
    """Every limit as g(n) <= bound [bar], its gradient, and what it is (for the report)."""

    g: NDArray[np.float64]
    """-inf where a limit does not apply (a station that is not running, no suction limit)."""
    jac: NDArray[np.float64]
    kinds: NDArray[np.int_]
    """Index into ``_KINDS`` for each row."""
    labels: tuple[tuple[str, str, float | None], ...]
    """(what, when, node km or None) for each row."""

    def names(self, rows) -> list[str]:
        return [_row_name(*self.labels[i]) for i in rows]


_KINDS = ("discharge", "dP", "suction", "line_min", "line_max", "rate")


def _row_name(what: str, when: str, km: float | None) -> str:
    return f"{what} at {km:g} km ({when})" if km is not None else f"{what} ({when})"


class SafetyLayer:
    """Model-based envelope around every command. Pure and synchronous."""

    def __init__(self, plant: PlantConfig, settings: SafetySettings, cycle_s: float):
        self.plant = plant
        self.settings = settings
        self.cycle_s = cycle_s
        p = plant.pipeline
        st = p.stations
        self.n = len(st)
        self.names = [s.name for s in st]
        self.model = LineObservationModel(p)
        self._fitter = Reconciler(p, RedundancySettings(noise_adapt=False), cycle_s)
        self.line = Line.from_config(plant)
        lim = plant.limits
        self.length_km = p.length_km
        self.speed_min = np.array([s.speed_min for s in st])
        self.speed_max = np.array([s.speed_max for s in st])
        self.rate = lim.speed_rate_max_per_cycle
        self.suction_min = [s.suction_pressure_min_bar for s in st]
        self._rho_g = p.density_kg_m3 * G_M_S2 / BAR  # bar per m of head
        self._a0 = np.array([s.pump.a0_m for s in st])
        self._a1 = np.array([s.pump.a1_s2_m5 for s in st])
        self._a0_list = [float(v) for v in self._a0]
        self._a1_list = [float(v) for v in self._a1]
        self._x_st = np.array([s.position_km for s in st])
        # The nodes of the route, and the coefficients c_k(x) of each station's rise in each pressure.
        self.x_km = self.line.x_m / 1e3
        self.p_min_mask = np.asarray(self.line.p_min_mask, dtype=bool)
        self._profile = self.model.profile_map(self.x_km)
        self._route_tags = [(km, route_tag(km)) for km in p.route_points_km]
        self._c_nodes = (self._x_st[None, :] <= self.x_km[:, None] + 1e-9).astype(float) - self.x_km[:, None] / p.length_km
        frac = self._x_st / p.length_km
        idx = np.arange(self.n)
        self._c_discharge = (idx[None, :] <= idx[:, None]).astype(float) - frac[:, None]
        self._c_suction = (idx[None, :] < idx[:, None]).astype(float) - frac[:, None]
        self._inertance_bar = p.inertance_pa_s2_m3 / BAR  # bar per (m^3/s^2)
        self._static_bar = self.line.static_back_pressure_pa / BAR
        self._max_dp_step_bar = lim.pressure_rate_max_bar_s * cycle_s * settings.pressure_rate_share
        self._suction_min = np.array([v if v is not None else -np.inf for v in self.suction_min])
        self._has_suction_limit = np.array([v is not None and k > 0 for k, v in enumerate(self.suction_min)])
        self._any_p_min = bool(np.any(self.p_min_mask))
        self._horizon_label = f"in {settings.prediction_horizon_s:g} s"
        dp_max = lim.station_dp_max_mpa * 10.0
        self._station_labels = {
            when: [(f"{nm} discharge <= {lim.pressure_max_bar:g} bar", when, None) for nm in self.names]
            + [(f"{nm} dP <= {dp_max:g} bar", when, None) for nm in self.names]
            + [(f"{nm} suction >= {v:g} bar" if v is not None else f"{nm} suction", when, None)
               for nm, v in zip(self.names, self.suction_min, strict=True)]
            for when in ("now", self._horizon_label)
        }
        self._rate_labels = [(f"{nm} discharge rate", "now", None) for nm in self.names] + [
            (f"{nm} discharge rate down", "now", None) for nm in self.names]
        self._accel = 0.0
        self._last_flow: float | None = None
        self._expected_discharge: NDArray | None = None
        self.last: SafetyDecision | None = None

    # ---------------------------------------------------------------- the line state
    def _rises(self, speeds: NDArray, flow: float, on: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """Rise [bar], d rise / d n [bar] and d rise / d Q [bar s/m^3] of each station."""
        # In floats, station by station: the same operations as on arrays, without their per-call cost.
        rho = self._rho_g
        rise, d_n, d_q = np.zeros(self.n), np.zeros(self.n), np.zeros(self.n)
        for k, (a0, a1, n, running) in enumerate(zip(self._a0_list, self._a1_list, speeds.tolist(), on.tolist(),
                                                     strict=True)):
            head = a0 * n * n - a1 * flow * flow
            if running and head > 0.0:
                rise[k] = rho * head
                d_n[k] = 2.0 * rho * a0 * n
                d_q[k] = -2.0 * rho * a1 * flow
        return rise, d_n, d_q

    def observe(self, rec: Reconciliation | None, values: dict[str, float], bad: frozenset[str],
                speeds: Sequence[float], running: Sequence[bool], t_s: float) -> LineView | None:
        """The line state for this cycle: the validator's reconciliation (or a fit of the good values),
        with the validated values (readings, or their substitutes) that pin it. None if it cannot be had."""
        try:
            if rec is None:
                usable = frozenset(t for t in values if t not in bad)
                rec = self._fitter.update(values, usable, frozenset(), speeds, running, t_s, detect=False)
        except Exception:  # no line state this cycle: enforce() then holds the pumps where they are
            log.exception("safety layer: no line state at t=%.1f s", t_s)
            self._last_flow = None
            return None
        q = rec.flow_m3_s
        if rec.determinate and self._last_flow is not None and math.isfinite(q):
            raw = (q - self._last_flow) / self.cycle_s
            alpha = self.cycle_s / (self.settings.acceleration_filter_s + self.cycle_s)
            self._accel += alpha * (raw - self._accel)
        elif not rec.determinate:
            self._accel = 0.0
        self._last_flow = q if rec.determinate else None
        return LineView(rec, dict(values), frozenset(bad))

    @property
    def acceleration_m3_s2(self) -> float:
        """The reconciled flow's low-passed rate of change. [m^3/s^2]"""
        return self._accel

    # ---------------------------------------------------------------- prediction
    def _rows(self, n: NDArray, state: _State) -> _Rows:
        s = self.settings
        lim = self.plant.limits
        on = state.command_on
        extra = s.degraded_margin_bar if state.degraded else 0.0
        dis_lim = lim.pressure_max_bar - s.pressure_max_margin_bar - extra
        dp_lim = lim.station_dp_max_mpa * 10.0 - s.station_dp_margin_bar - extra
        suc_lim = self._suction_min + s.suction_margin_bar + extra
        p_min = state.line_minimum_bar
        station_off = ~on
        suction_off = ~on | ~self._has_suction_limit
        rate_off = ~(on & state.actual_on)
        gs: list[np.ndarray] = []
        js: list[np.ndarray] = []
        kinds: list[int] = []
        labels: list[tuple[str, str, float | None]] = []
        for dq in state.flow_offsets:
            q_now = max(state.flow + dq, 0.0)
            base, _, _ = self._rises(state.speeds0, q_now, state.actual_on)
            r_now, dn_now, dq_now = self._rises(n, q_now, on)
            # Flow after the horizon: first-order response of the column to the new driving pressure.
            b_q = float(np.sum(dq_now)) - state.friction_slope_bar
            gain = _response_gain(b_q, self._inertance_bar, s.prediction_horizon_s)
            q_h = max(q_now + gain * (state.drive_bar + float(np.sum(r_now - base))), 0.0)
            r_h, dn_h, dq_h = self._rises(n, q_h, on)
            for when, r, jac_r in (("now", r_now, np.diag(dn_now)),
                                   (self._horizon_label, r_h, np.diag(dn_h) + np.outer(dq_h, gain * dn_now))):
                delta = r - base
                discharge = state.discharge + self._c_discharge @ delta
                suction = state.suction + self._c_suction @ delta
                nodes = state.profile + self._c_nodes @ delta
                j_dis = self._c_discharge @ jac_r
                j_nodes = self._c_nodes @ jac_r
                g_dis = np.where(station_off, -np.inf, discharge - dis_lim)
                g_dp = np.where(station_off, -np.inf, r - dp_lim)
                g_suc = np.where(suction_off, -np.inf, suc_lim - suction)
                gs += [g_dis, g_dp, g_suc]
                js += [j_dis, jac_r, -(self._c_suction @ jac_r)]
                kinds += [0] * self.n + [1] * self.n + [2] * self.n
                labels += self._station_labels[when]
                if p_min is not None and self._any_p_min:
                    i = int(np.argmin(np.where(self.p_min_mask, nodes, np.inf)))
                    gs.append(np.array([p_min + s.line_pressure_margin_bar + extra - nodes[i]]))
                    js.append(-j_nodes[i:i + 1])
                    kinds.append(3)
                    labels.append((f"line >= {p_min:g} bar", when, float(self.x_km[i])))
                i = int(np.argmax(nodes))
                gs.append(np.array([nodes[i] - dis_lim]))
                js.append(j_nodes[i:i + 1])
                kinds.append(4)
                labels.append((f"line <= {lim.pressure_max_bar:g} bar", when, float(self.x_km[i])))
                if when == "now":
                    # The command's own step and what the line does by itself share the limit: a surge that
                    # already uses it leaves no room to add to it (the held speeds stay allowed).
                    up = np.maximum(state.surge_bar, 0.0)
                    down = np.maximum(-state.surge_bar, 0.0)
                    step = discharge - state.discharge
                    gs += [np.where(rate_off, -np.inf, step + up - self._max_dp_step_bar),
                           np.where(rate_off, -np.inf, -step + down - self._max_dp_step_bar)]
                    js += [j_dis, -j_dis]
                    kinds += [5] * (2 * self.n)
                    labels += self._rate_labels
        return _Rows(np.concatenate(gs), np.vstack(js), np.asarray(kinds), tuple(labels))

    # ---------------------------------------------------------------- the decision
    def enforce(
        self,
        proposed: Sequence[float],
        previous: Sequence[float],
        command_on: Sequence[bool],
        line: LineView | None,
        phase: Phase,
        allow_below_min: bool = False,
    ) -> SafetyDecision:
        """Speeds that hold every limit, as close to ``proposed`` as they allow; never raises.

        ``phase`` sets the line minimum: the operating one in ``operation``,
        the transient one while ``starting``; none while ``stopping`` (a line
        coming to rest drains its high points, which no speed can prevent,
        and rest is the safe state).
        """
        prev = np.array([float(v) if math.isfinite(float(v)) else 0.0 for v in previous])
        on = np.array([bool(r) for r in command_on])
        lo = np.where(on, np.maximum(0.0 if allow_below_min else self.speed_min, prev - self.rate), 0.0)
        hi = np.where(on, np.minimum(self.speed_max, prev + self.rate), 0.0)
        lo = np.minimum(lo, hi)  # a speed below its range climbs at the rate limit
        prop = np.array([float(v) if math.isfinite(float(v)) else p for v, p in zip(proposed, prev, strict=True)])
        boxed = np.clip(prop, lo, hi)
        try:
            if line is None:
                raise RuntimeError("no line state")
            state = self._state(line, on, phase)
            self._expected_discharge = None
            decision = self._decide(prop, boxed, prev, lo, hi, state)
            self._expected_discharge = self._expected(decision.speeds, state)
        except Exception as exc:  # the last word must never raise: hold what is applied, clamped
            self._expected_discharge = None
            log.exception("safety layer failed; holding the applied speeds")
            held = tuple(float(v) for v in np.clip(prev, lo, hi))
            decision = SafetyDecision(held, True, (), math.nan, True, f"safety layer fault: {exc}")
        final = tuple(float(min(max(v, a), b)) for v, a, b in zip(decision.speeds, lo, hi, strict=True))
        decision = SafetyDecision(final, decision.intervened, decision.binding, decision.min_margin_bar,
                                  decision.degraded, decision.status)
        self.last = decision
        return decision

    def _state(self, line: LineView, on: NDArray, phase: Phase) -> _State:
        rec = line.rec
        est = rec.estimates
        speeds0 = np.array(rec.speeds, dtype=float)
        actual_on = np.array(rec.running, dtype=bool)
        rises0 = self.model.rises_bar(rec.flow_m3_s, rec.speeds, rec.running)[0]
        profile = self._profile.pressures(rec.theta, rises0)
        # The model's profile, pinned to what the transmitters read (validated or substituted): the
        # measured-minus-model difference is interpolated along each segment.
        pinned, stale = self._pinned(line)
        suction = np.array([pinned[station_tag(n, "suction_pressure_bar")] for n in self.names])
        discharge = np.array([pinned[station_tag(n, "discharge_pressure_bar")] for n in self.names])
        profile = profile + self._correction(pinned, est)
        degraded = not rec.determinate or not math.isfinite(rec.flow_m3_s) or stale
        q = max(float(rec.flow_m3_s), 0.0) if math.isfinite(rec.flow_m3_s) else 0.0
        base, _, _ = self._rises(speeds0, q, actual_on)
        drive = self._inertance_bar * self._accel
        friction = max(float(np.sum(base)) - self._static_bar - drive, 0.0)
        m = self.settings.flow_exponent
        slope = m * friction / q if q > 1e-3 else 0.0
        lim = self.plant.limits
        line_min = {"operation": lim.line_pressure_min_bar, "starting": lim.line_pressure_min_transient_bar,
                    "stopping": None}[phase]
        offsets = (0.0,) if not degraded else (-0.05, 0.05)
        surge = np.zeros(self.n)
        if self._expected_discharge is not None:
            band = self.settings.pressure_surge_deadband_bar
            off = discharge - self._expected_discharge
            surge = np.where(np.isfinite(off), np.sign(off) * np.maximum(np.abs(off) - band, 0.0), 0.0)
        return _State(flow=q, speeds0=speeds0, actual_on=actual_on, command_on=on, suction=suction,
                      discharge=discharge, profile=profile, drive_bar=drive, friction_slope_bar=slope,
                      line_minimum_bar=line_min, degraded=degraded, flow_offsets=offsets, surge_bar=surge)

    def _expected(self, speeds: Sequence[float], state: _State) -> NDArray:
        """The discharges the command leads to by the next cycle, at today's flow (the rigid column's step). [bar]"""
        n = np.array([float(v) for v in speeds])
        both = state.command_on & state.actual_on
        base, _, _ = self._rises(state.speeds0, state.flow, both)
        r, _, _ = self._rises(n, state.flow, both)
        # A station that runs without a command to (a trip running down, a stop) or waits for its start is the
        # line's own doing: its change is what the surge measures.
        return np.where(both, state.discharge + self._c_discharge @ (r - base), np.nan)

    def _pinned(self, line: LineView) -> tuple[dict[str, float], bool]:
        """Each pressure tag's value: the validated reading (or its substitute), else the model's estimate.

        Returns the values and whether a station pressure had neither (its last good value is stale).
        """
        est = line.rec.estimates
        out: dict[str, float] = {}
        stale = False
        for tag in self.model.tags:
            if not tag.endswith("_bar"):
                continue
            v = line.values.get(tag)
            if tag in line.bad or v is None or not math.isfinite(v):
                out[tag] = est[tag]
                stale |= tag.startswith(tuple(n.lower() + "_" for n in self.names))
            else:
                out[tag] = float(v)
        return out, stale

    def _correction(self, pinned: dict[str, float], est: dict[str, float]) -> NDArray:
        """Measured minus model at the transmitters, linear along each segment, at every route node. [bar]"""
        out = np.zeros_like(self.x_km)
        ends = [*self._x_st[1:], self.length_km]
        for j, name in enumerate(self.names):
            pts = [(self._x_st[j], pinned[station_tag(name, "discharge_pressure_bar")]
                    - est[station_tag(name, "discharge_pressure_bar")])]
            for km, tag in self._route_tags:
                if self._x_st[j] < km < ends[j]:
                    pts.append((km, pinned[tag] - est[tag]))
            end_tag = station_tag(self.names[j + 1], "suction_pressure_bar") if j + 1 < self.n else TANK_PRESSURE
            pts.append((ends[j], pinned[end_tag] - est[end_tag]))
            xs, ds = zip(*pts, strict=True)
            sel = (self.x_km >= self._x_st[j] - 1e-9) & (self.x_km <= ends[j] + 1e-9)
            out[sel] = np.interp(self.x_km[sel], xs, ds)
        return out

    @staticmethod
    def _merit(rows: _Rows, bounds: NDArray) -> float:
        return float(np.sum(np.maximum(rows.g - bounds, 0.0)))

    def _decide(self, prop, boxed, prev, lo, hi, state: _State) -> SafetyDecision:
        rows = self._rows(boxed, state)
        best, best_rows = boxed, rows
        # With every row of the proposal within its limit the merit is zero whatever the bounds: the held
        # speeds' rows (the usual half of this layer's work) are needed only when one is not.
        violated = not float(np.max(rows.g, initial=-math.inf)) <= 0.0  # NaN counts as violated
        if violated:
            rows_prev = self._rows(np.clip(prev, lo, hi), state)
            # A limit already broken may not get worse; one that holds must keep holding.
            bounds = np.maximum(rows_prev.g, 0.0)
        if violated and self._merit(rows, bounds) > _TOLERANCE_BAR:
            # The nearest speeds that meet the limits; if no pass gets there, the least excess found
            # (the speeds held where they are are one of the candidates).
            held = np.clip(prev, lo, hi)
            candidates = [(self._merit(rows, bounds), boxed, rows), (self._merit(rows_prev, bounds), held, rows_prev)]
            at = boxed
            for _ in range(3):
                sol = self._qp(prop, at, self._rows(at, state), bounds, lo, hi)
                if sol is None:
                    break
                sol_rows = self._rows(sol, state)
                merit = self._merit(sol_rows, bounds)
                candidates.append((merit, sol, sol_rows))
                if merit <= _TOLERANCE_BAR:
                    break
                at = sol
            feasible = [c for c in candidates if c[0] <= _TOLERANCE_BAR]
            if feasible:  # the nearest to the proposal of the speeds that hold
                _, best, best_rows = min(feasible, key=lambda c: float(np.sum((c[1] - prop) ** 2)))
            else:
                _, best, best_rows = min(candidates, key=lambda c: c[0])
        g = best_rows.g
        binding = tuple(best_rows.names(np.flatnonzero((g > -1e-6) & (best_rows.kinds != 5))))
        margins = self._margins(best_rows, state)
        intervened = bool(np.max(np.abs(best - boxed), initial=0.0) > 1e-9)
        return SafetyDecision(tuple(float(v) for v in best), intervened, binding, margins, state.degraded)

    def _margins(self, rows: _Rows, state: _State) -> float:
        """Smallest distance to a pressure limit, adding back the margin that the row subtracts. [bar]"""
        s = self.settings
        extra = s.degraded_margin_bar if state.degraded else 0.0
        margin = np.array([s.pressure_max_margin_bar, s.station_dp_margin_bar, s.suction_margin_bar,
                           s.line_pressure_margin_bar, s.pressure_max_margin_bar, 0.0])[rows.kinds] + extra
        keep = (rows.kinds != 5) & np.isfinite(rows.g)
        return float(np.min(-(rows.g[keep] - margin[keep]), initial=math.inf))

    def _qp(self, prop, at, rows: _Rows, bounds, lo, hi) -> NDArray | None:
        """Nearest speeds to ``prop`` that meet the limits linearised at ``at``; exact L1 penalty on the rest."""
        live = np.isfinite(rows.g)
        jac, g0, bounds = rows.jac[live], rows.g[live], bounds[live]
        n, m = self.n, len(g0)
        p_mat = np.diag(np.concatenate([np.full(n, 2.0), np.full(m, 2.0)]))
        q_vec = np.concatenate([-2.0 * prop, np.full(m, _L1_PENALTY)])
        g_mat = np.hstack([jac, -np.eye(m)])
        h_vec = bounds - g0 + jac @ at
        lb = np.concatenate([lo, np.zeros(m)])
        ub = np.concatenate([hi, np.full(m, 1e6)])
        x = None
        for solver in ("daqp", "clarabel"):
            try:
                x = qpsolvers.solve_qp(p_mat, q_vec, g_mat, h_vec, lb=lb, ub=ub, solver=solver)
            except Exception:  # a solver failure leaves the proposal to the next solver and the other candidates
                log.debug("safety QP failed with %s", solver, exc_info=True)
                x = None
            if x is not None:
                break
        if x is None or not np.all(np.isfinite(x)):
            return None
        return np.clip(np.asarray(x[:n], dtype=float), lo, hi)


@dataclass(frozen=True)
class LineView:
    """What the safety layer knows of the line this cycle."""

    rec: Reconciliation
    values: dict[str, float]
    """Every measurement as validated: the reading, its substitute, or its last good value."""
    bad: frozenset[str]
    """Measurements with no credible value this cycle (their entry in ``values`` is stale)."""


@dataclass(frozen=True)
class _State:
    flow: float
    speeds0: NDArray
    actual_on: NDArray
    command_on: NDArray
    suction: NDArray
    discharge: NDArray
    profile: NDArray
    drive_bar: float
    """Net driving pressure now: the column's measured acceleration times its inertance. [bar]"""
    friction_slope_bar: float
    """d(friction over the line)/dQ. [bar s/m^3]"""
    line_minimum_bar: float | None
    degraded: bool
    flow_offsets: tuple[float, ...]
    surge_bar: NDArray
    """Each discharge's change since the last cycle that the last command does not explain (a trip, a
    station that stops), beyond the dead band; it takes its share of the rate limit. [bar per cycle]"""


def _response_gain(b_q: float, inertance: float, horizon_s: float) -> float:
    """Flow change per unit of driving pressure after ``horizon_s``: (1 - exp(-H/T)) / (-dB/dQ). [m^3/s per bar]"""
    k = -b_q
    if k * horizon_s / inertance < 1e-9:
        return horizon_s / inertance
    return -math.expm1(-k * horizon_s / inertance) / k
