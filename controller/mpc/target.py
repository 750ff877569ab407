"""Steady-state target: the speeds and flow the MPC steers to, within the limits.

With the disturbance estimate d the steady flow of the design model is
q_s = K . du_s + (d + c) / (1 - a). The target solves a small QP

    min  w |G (n_s - n_ref)|^2 + M_y t + M_s sum(slack)
    s.t. -t <= q_s - q_ref <= t,  speed range,  steady pressure limits (soft),

whose L1 term on the flow error is exact: the target flow is the setpoint
whenever some split meets the limits (then the split term only chooses the
split, closest in station rise to the reference split n_ref), and otherwise
the feasible flow closest to it; the limits are never chased through. The
pressures are linearised at the present point, so the target converges to
the exact limit as the plant approaches it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.mpc.design_model import DesignModel, PressureMap
from controller.mpc.qp import QpSolver, RiseLinearisation, assemble, soft_rows

__all__ = ["SteadyTarget", "steady_target"]


@dataclass(frozen=True)
class SteadyTarget:
    """Result of the target calculation. Speeds absolute [-], flows [m^3/s]."""

    ok: bool
    status: str
    speeds: tuple[float, ...]
    flow_m3_s: float
    flow_error_m3_s: float
    """Target flow minus setpoint: 0 when the setpoint is reachable. [m^3/s]"""
    slack_max_bar: float
    solve_ms: float


def steady_target(model: DesignModel, d: float, setpoint_m3_s: float, reference_speeds, lin: RiseLinearisation,
                  pmap: PressureMap, speed_min, speed_max, bias_bar: dict[str, float], *,
                  split_weight: float, flow_penalty: float, slack_penalty: float, slack_quadratic: float,
                  qp: QpSolver, shortcut: bool = True) -> SteadyTarget:
    """Solve the target QP (see the module docstring).

    Parameters
    ----------
    model : DesignModel
        Design model (K, a, c, n_lin, Q_lin).
    d : float
        Disturbance estimate. [m^3/s]
    setpoint_m3_s : float
        Flow setpoint. [m^3/s]
    reference_speeds : sequence of float
        Preferred split (the centre of the feasible band from the physics). [-]
    lin : RiseLinearisation
        Station rises linearised at the present point.
    qp : QpSolver
        The backend (kept by the caller from cycle to cycle).
    shortcut : bool
        Use the closed form when it meets every limit (same optimum; tests turn it off to compare).
    """
    n_u = len(model.speeds)
    n_lin = np.asarray(model.speeds, dtype=float)
    K = model.static_gain
    q_off = (d + model.c) / (1.0 - model.a)
    q_ref = setpoint_m3_s - model.flow_m3_s
    ref = np.asarray(reference_speeds, dtype=float)
    spread = np.abs(lin.gain_bar * (ref - lin.speeds)) + 3.0
    rows = pmap.select(lin.rise_bar, spread)
    groups = sorted({r.group for r in rows})
    nz = n_u + 1 + len(groups)
    col_t = n_u
    slack_cols = {g: n_u + 1 + j for j, g in enumerate(groups)}
    # Shortcut: the split closest to the reference on the line K du = q_ref - q_off (a closed form). If it
    # meets every limit it is the QP's optimum (t = 0 is optimal because the flow penalty is exact), and the
    # solver is not needed; that is the usual case in operation.
    W = lin.gain_bar**2
    du_ref = ref - n_lin
    resid = q_ref - q_off - K @ du_ref
    du_a = du_ref + (K / W) * resid / float(K @ (K / W))
    lo_n = np.asarray(speed_min, dtype=float) - n_lin
    hi_n = np.asarray(speed_max, dtype=float) - n_lin
    if shortcut and bool((du_a >= lo_n).all() and (du_a <= hi_n).all()):
        flow_a = float(K @ du_a)
        rise_a = (lin.rise_bar + lin.gain_bar * (n_lin + du_a - lin.speeds)
                  - lin.flow_slope_bar * (model.flow_m3_s + q_off + flow_a - lin.flow_m3_s))
        value = np.array([_row_value(r, bias_bar, rise_a) for r in rows])
        lower = np.array([r.lower_bar for r in rows])
        upper = np.array([r.upper_bar for r in rows])
        off = flow_a - (q_ref - q_off)  # the flow rows' residual with t = 0: zero up to rounding
        if abs(off) <= 1e-9 and bool((value - upper <= 1e-9).all()) and bool((lower - value <= 1e-9).all()):
            return SteadyTarget(True, "analytic", tuple(float(v) for v in n_lin + du_a),
                                model.flow_m3_s + float(K @ du_a + q_off), 0.0, 0.0, 0.0)
    # Flow error rows: +-(K du + q_off - q_ref) <= t.
    G_f = np.zeros((2, nz))
    G_f[0, :n_u], G_f[0, col_t] = K, -1.0
    G_f[1, :n_u], G_f[1, col_t] = -K, -1.0
    h_f = np.array([q_ref - q_off, q_off - q_ref])
    # Speeds and flow at the steady point as affine expressions of z.
    E_n = np.zeros((n_u, nz))
    E_n[:, :n_u] = np.eye(n_u)
    E_q = np.zeros(nz)
    E_q[:n_u] = K
    rises = lin.rises((E_n, n_lin), (E_q, model.flow_m3_s + q_off))
    cons = [(G_f, h_f)]
    for g in groups:
        sel = [r for r in rows if r.group == g]
        E = np.vstack([_row_expr(r, rises, 0, 0.0) for r in sel])
        e = np.array([_row_expr(r, rises, 1, r.const_bar + bias_bar.get(r.name, 0.0)) for r in sel])
        lo = np.array([r.lower_bar for r in sel])
        hi = np.array([r.upper_bar for r in sel])
        cons.append(soft_rows(E, e, lo, hi, slack_cols[g], nz))
    # Cost: split term in squared bar of rise, exact penalty on the flow error and the slacks.
    P = np.zeros((nz, nz))
    q = np.zeros(nz)
    Gd = np.diag(lin.gain_bar)
    P[:n_u, :n_u] = 2.0 * split_weight * Gd.T @ Gd
    q[:n_u] = 2.0 * split_weight * Gd.T @ Gd @ (n_lin - ref)
    q[col_t] = flow_penalty
    P[col_t, col_t] = 2.0 * slack_quadratic
    lb = np.concatenate([np.asarray(speed_min, dtype=float) - n_lin, [0.0], np.zeros(len(groups))])
    ub = np.concatenate([np.asarray(speed_max, dtype=float) - n_lin, [math.inf], np.full(len(groups), math.inf)])
    data = assemble([(P, q)], cons, lb, ub, n_u + 1, groups, slack_penalty, slack_quadratic)
    res = qp.solve(data)
    if not res.ok or res.x is None:
        return SteadyTarget(False, res.status, tuple(ref), setpoint_m3_s, 0.0, math.nan, res.solve_ms)
    du = res.x[:n_u]
    q_s = float(K @ du + q_off)
    slack = float(res.x[n_u + 1:].max()) if groups else 0.0
    return SteadyTarget(True, "solved", tuple(float(v) for v in n_lin + du), model.flow_m3_s + q_s,
                        q_s - q_ref, slack, res.solve_ms)


def _row_value(r, bias_bar, rise):
    v = r.const_bar + bias_bar.get(r.name, 0.0)
    for c, x in zip(r.coef, rise, strict=True):
        v = v + c * x
    return v


def _row_expr(r, rises, part: int, start):
    """sum_j c_j rises[j][part], summed in station order (start + c_1 x_1 + c_2 x_2 for two stations)."""
    v = r.coef[0] * rises[0][part] if part == 0 else start + r.coef[0] * rises[0][part]
    for j in range(1, len(rises)):
        v = v + r.coef[j] * rises[j][part]
    return v
