"""The constrained MPC of every station: cost (26), constraints (27) and (1)-(3), one QP per cycle.

``StationMpc.solve`` composes the builders of ``controller.mpc.qp``:

- cost: Q_w sum (q_i - q_s)^2 + R_w sum |du_j|^2 (26), plus a small term
  that keeps the rises near the steady target's split (the split is
  otherwise free: two inputs, one output);
- hard: 0.5 <= n <= 1.1 and |du| <= 0.02 per cycle;
- soft, one slack per group with an exact L1 penalty: NPS-2 suction
  minimum, line P_min, P_max at both discharges and the line nodes, station
  dP, and the discharge-pressure rate of each station, over the horizon.

The result is an ``MpcSolution``; a failed or unchecked solve has
``ok = False`` and is never applied (the ladder decides what is).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from controller.mpc.condensed import CondensedQp
from controller.mpc.design_model import DesignModel, PressureMap, PressureRow
from controller.mpc.qp import (
    QpData,
    QpSolver,
    RiseLinearisation,
    assemble,
    move_bounds,
    move_cost,
    output_cost,
    predict,
    pressure_rows,
    rate_rows,
    speed_bound_rows,
    split_cost,
)
from controller.mpc.settings import MpcSettings

__all__ = ["MpcSolution", "StationMpc", "first_move_gains"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class MpcSolution:
    """One cycle's optimisation result. Speeds absolute [-], flows [m^3/s]."""

    ok: bool
    speeds: tuple[float, ...]
    """First move (before the safety clamp); the applied speeds if not ok."""
    plan: Array
    """(H_u, n_u) commanded speeds over the control horizon."""
    status: str
    cost: float
    slack: dict[str, float]
    """Slack of each soft-constraint group: how far the plan pushes that limit. [bar]"""
    iterations: int
    solve_ms: float
    predicted_flow_m3_s: Array = field(default_factory=lambda: np.zeros(0))
    n_rows: int = 0

    @property
    def slack_max(self) -> float:
        return max(self.slack.values(), default=0.0)


class StationMpc:
    """Builds and solves the MPC's QP for the design model of the present cycle.

    Parameters
    ----------
    pmap : PressureMap
        Pressure rows with backed-off limits.
    settings : MpcSettings
    speed_min, speed_max : sequence of float
        Running range of each station. [-]
    rate_per_cycle : float
        Hard |du| limit. [-]
    pressure_step_bar : float
        Allowed discharge-pressure change per cycle (limit * cycle * share). [bar]
    tolerance : float
        Residual allowed by the solution check.
    """

    def __init__(self, pmap: PressureMap, settings: MpcSettings, speed_min, speed_max, rate_per_cycle: float,
                 pressure_step_bar: float, tolerance: float):
        self.pmap = pmap
        self.s = settings
        self.speed_min = np.asarray(speed_min, dtype=float)
        self.speed_max = np.asarray(speed_max, dtype=float)
        self.rate = float(rate_per_cycle)
        self.pressure_step_bar = float(pressure_step_bar)
        self.tolerance = float(tolerance)
        self.last_data: QpData | None = None
        self.condensed = CondensedQp(
            len(speed_min), settings.prediction_horizon, settings.control_horizon,
            output_weight=settings.output_weight, move_weight=settings.move_weight,
            split_weight=settings.split_weight, slack_penalty=settings.slack_penalty,
            slack_quadratic=settings.slack_quadratic, speed_min=speed_min, speed_max=speed_max,
            rate_per_cycle=rate_per_cycle, pressure_step_bar=pressure_step_bar)
        self.qp = QpSolver(settings.solver, tolerance)
        """The backend, kept across cycles (DAQP's workspace and last active set)."""

    def select(self, lin: RiseLinearisation) -> tuple[list[PressureRow], list[PressureRow]]:
        """The pressure rows that can bind over the control horizon, and the discharge rows among them."""
        # How far the rises can move over the control horizon (plus the flow's share and some room).
        spread = lin.gain_bar * self.rate * self.s.control_horizon + lin.flow_slope_bar * 0.05 + 1.0
        rows = self.pmap.select(lin.rise_bar, spread)
        return rows, [r for r in rows if r.name.endswith("_discharge")]

    def build(self, model: DesignModel, dq0: float, d: float, q_now: float, speeds_now, applied,
              target_dq: float, target_speeds, lin: RiseLinearisation, bias_bar: dict[str, float]) -> QpData:
        """The QP of this cycle (exposed so tests can inspect and perturb it)."""
        rows, discharge = self.select(lin)
        return self.condensed.build(model, dq0, d, q_now, speeds_now, applied, target_dq, target_speeds, lin,
                                    bias_bar, rows, discharge)

    def reference_build(self, model: DesignModel, dq0: float, d: float, q_now: float, speeds_now, applied,
                        target_dq: float, target_speeds, lin: RiseLinearisation, bias_bar: dict[str, float]) -> QpData:
        """The same QP composed term by term from ``controller.mpc.qp``'s builders: the specification that
        ``build`` (the condensed assembly) is tested against."""
        s = self.s
        hp, hu = s.prediction_horizon, s.control_horizon
        n_u = len(model.speeds)
        pred = predict(model, dq0, d, speeds_now, applied, hp, hu)
        rows, discharge = self.select(lin)
        groups = sorted({r.group for r in rows}) + [f"rate_{r.name}" for r in discharge]
        n_moves = n_u * hu
        nz = n_moves + len(groups)
        slack_cols = {g: n_moves + j for j, g in enumerate(groups)}
        costs = [
            output_cost(pred, s.output_weight, target_dq, nz),
            move_cost(n_moves, s.move_weight, nz),
            split_cost(pred, s.split_weight, target_speeds, lin.gain_bar, nz),
        ]
        cons = [
            speed_bound_rows(pred, self.speed_min, self.speed_max, self.rate, nz),
            pressure_rows(pred, model.flow_m3_s, rows, lin, bias_bar, slack_cols, nz),
            rate_rows(pred, model.flow_m3_s, q_now, discharge, lin, self.pressure_step_bar, slack_cols, nz),
        ]
        lb_u, ub_u = move_bounds(n_u, hu, self.rate)
        lb = np.concatenate([lb_u, np.zeros(len(groups))])
        ub = np.concatenate([ub_u, np.full(len(groups), math.inf)])
        data = assemble(costs, cons, lb, ub, n_moves, groups, s.slack_penalty, s.slack_quadratic)
        data.prediction = pred
        return data

    def solve(self, model: DesignModel, dq0: float, d: float, q_now: float, speeds_now, applied,
              target_dq: float, target_speeds, lin: RiseLinearisation, bias_bar: dict[str, float],
              data: QpData | None = None) -> MpcSolution:
        """Build (unless ``data`` is given) and solve this cycle's QP.

        Parameters
        ----------
        dq0, d : float
            Filter estimates: flow deviation from Q_lin and disturbance. [m^3/s]
        q_now : float
            Estimated absolute flow now. [m^3/s]
        speeds_now, applied : sequence of float
            Actual speeds, and the speeds commanded last cycle (the base of the moves). [-]
        target_dq : float
            Steady target flow minus Q_lin. [m^3/s]
        target_speeds : sequence of float
            Steady target speeds (the split the secondary term keeps). [-]
        """
        data = data if data is not None else self.build(model, dq0, d, q_now, speeds_now, applied, target_dq,
                                                        target_speeds, lin, bias_bar)
        self.last_data = data
        n_u = len(model.speeds)
        hu = self.s.control_horizon
        res = self.qp.solve(data)
        applied = np.asarray(applied, dtype=float)
        if not res.ok or res.x is None:
            return MpcSolution(False, tuple(applied), np.tile(applied, (hu, 1)), res.status, math.nan, {},
                               res.iterations, res.solve_ms, n_rows=data.G.shape[0])
        du = res.x[: n_u * hu].reshape(hu, n_u)
        plan = applied + np.cumsum(du, axis=0)
        slack = {g: float(v) for g, v in zip(data.slack_names, res.x[n_u * hu:], strict=True)}
        pred = data.prediction
        flow = (model.flow_m3_s + pred.q_free + pred.Phi @ res.x[: n_u * hu]) if pred is not None else np.zeros(0)
        return MpcSolution(True, tuple(float(v) for v in plan[0]), plan, "solved", res.cost, slack,
                           res.iterations, res.solve_ms, flow, data.G.shape[0])



def first_move_gains(model: DesignModel, horizon: int, control_horizon: int, output_weight: float,
                     move_weight: float, split_weight: float = 0.0, rise_gain_bar=None) -> dict[str, Array]:
    """Linear map from the estimates to the unconstrained first move du(k) of cost (26).

    du(k) = -K_x dQ_hat - K_d d_hat - K_u (u(k-1) - n_lin) [- K_n (n(k) - n_lin)] + K_t dq_target
    + K_s (n_target - n_lin), one row per input, with no constraint active. For the
    study's single-input design (x = [dQ, d], zero-order hold) K_u = b K_d, i.e.
    du = -K_x dQ_hat - K_f (d_hat + b u) with K_f = K_d.
    """
    n_u = len(model.speeds)
    nz = n_u * control_horizon
    n_lin = np.asarray(model.speeds, dtype=float)
    g = np.ones(n_u) if rise_gain_bar is None else np.asarray(rise_gain_bar, dtype=float)

    def move(dq0: float, d: float, applied, now, target_dq: float, target_speeds) -> Array:
        pred = predict(model, dq0, d, now, applied, horizon, control_horizon)
        P1, q1 = output_cost(pred, output_weight, target_dq, nz)
        P2, q2 = move_cost(nz, move_weight, nz)
        P3, q3 = split_cost(pred, split_weight, target_speeds, g, nz)
        return np.asarray(np.linalg.solve(P1 + P2 + P3, -(q1 + q2 + q3))[:n_u], dtype=np.float64)

    base = move(0.0, 0.0, n_lin, n_lin, 0.0, n_lin)
    out = {"K_x": -(move(1.0, 0.0, n_lin, n_lin, 0.0, n_lin) - base),
           "K_d": -(move(0.0, 1.0, n_lin, n_lin, 0.0, n_lin) - base),
           "K_t": move(0.0, 0.0, n_lin, n_lin, 1.0, n_lin) - base}
    K_u = np.zeros((n_u, n_u))
    K_n = np.zeros((n_u, n_u))
    K_s = np.zeros((n_u, n_u))
    for j in range(n_u):
        e = np.zeros(n_u)
        e[j] = 1.0
        K_u[:, j] = -(move(0.0, 0.0, n_lin + e, n_lin + e, 0.0, n_lin) - base)
        K_n[:, j] = -(move(0.0, 0.0, n_lin, n_lin + e, 0.0, n_lin) - base)
        K_s[:, j] = move(0.0, 0.0, n_lin, n_lin, 0.0, n_lin + e) - base
    out["K_u"] = K_u
    out["K_n"] = K_n
    out["K_s"] = K_s
    return out
