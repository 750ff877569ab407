"""The lumped MPC's condensed QP, assembled from structure built once and a few products per cycle.

``controller.mpc.mpc.reference_qp`` composes the QP from the readable
builders of ``controller.mpc.qp``, one term at a time; that is the
specification. This module builds the same QP (same rows in the same
order, the same numbers up to rounding) for the cycle in command, where
it must be cheap:

- What depends only on the horizons, the number of stations and the
  limits is built once: the speed sensitivities M, the indicator
  matrices of the moves, the hard speed rows, the move cost, the powers
  of the row layout.
- What depends on the design model (its pole a and gains b) has a
  closed form in a: with T the lower-triangular Toeplitz matrix of
  a^(i-l), the flow predictions are q = a T e_1 dq0 + T w and
  Phi = (T I_old) (x) b_old + (T I_new) (x) b_new, where I_old and I_new
  say which moves are in S_(l-1) and S_l. The RLS moves a every cycle, so
  this is recomputed every cycle: a few products of 10 x 10 matrices,
  not a loop over the horizon.
- What depends on the selected pressure rows (their coefficients, limits
  and slack columns) is kept per row set; the selection changes only when
  the rises move near another limit.

The speeds S_i, i >= 1, are ``applied`` plus the moves made so far; S_0
is the speed now. All flows are deviations from Q_lin. [m^3/s]
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from controller.mpc.design_model import DesignModel, PressureRow
from controller.mpc.qp import Prediction, QpData, RiseLinearisation

__all__ = ["CondensedQp"]

Array = NDArray[np.float64]
IntArray = NDArray[np.intp]


@dataclass(frozen=True)
class _RowSet:
    """The selected pressure rows' part of the QP, as tables over its rows (all but the speed rows).

    Every such row is s (P_r(t1) - f P_r(t0)) against a limit: a pressure row (f = 0) is one row's
    pressure at one instant t1 against its upper (s = +1) or lower (s = -1) limit; a rate row (f = 1)
    is a discharge row's change from t0 = t1 - 1 to t1 against +-the allowed step. With the rises
    r_j(t) = E_j(t) dU + e_j(t), P_r = const_r + sum_j c_rj r_j, so the moves' part of a row is
    s sum_j c_rj (E_j(t1) - f E_j(t0)) and its right-hand side the s-signed limit less the constant
    part. Nothing here assumes two stations: c_r is the row's coefficient vector.
    """

    names: tuple[str, ...]
    rows: tuple[PressureRow, ...]
    groups: list[str]
    """Slack groups, in column order: the rows' groups (sorted), then one rate group per discharge row."""
    g_template: Array
    """G with the speed rows and the slack columns' -1 entries in place."""
    p_template: Array
    """P with the slacks' quadratic weight on its diagonal, zeros in the moves' block."""
    q_template: Array
    """q with the slacks' exact penalty, zeros for the moves."""
    lb: Array
    ub: Array
    n_speed: int
    t1: IntArray
    t0: IntArray
    """Instants (0..H_p) of each row; t0 = 0 for a pressure row, where E_j(0) = 0 and f = 0."""
    coef: Array
    """s c_rj: each row's signed coefficient of each station's rise, (rows, stations)."""
    m: Array
    """s c_rj (M_j(t1) - M_j(t0)), (stations, rows, n_moves): the speeds' part, one slice per station."""
    rate: Array
    """f of each row (1.0 for a rate row)."""
    rhs: Array
    """The right-hand side's fixed part: s (limit - const_r) for a pressure row, the allowed step for a rate row."""
    bias_sign: Array
    """-s for a pressure row (its bias moves its constant), 0 for a rate row."""
    bias_row: IntArray
    """Index into ``names`` of each row's bias (pressure rows; 0 for rate rows, with sign 0)."""


class CondensedQp:
    """Builds the lumped design's QP each cycle (see the module docstring).

    Parameters
    ----------
    n_u : int
        Stations (inputs).
    prediction_horizon, control_horizon : int
        H_p and H_u. [cycles]
    output_weight, move_weight, split_weight : float
        The cost's weights (``MpcSettings``).
    slack_penalty : float or sequence of float
        Exact L1 penalty on each slack (one for all, or one per slack group).
    slack_quadratic : float
        Small quadratic penalty on each slack.
    speed_min, speed_max : sequence of float
        Running range of each station. [-]
    rate_per_cycle : float
        Hard |du| limit. [-]
    pressure_step_bar : float
        Allowed discharge-pressure change per cycle. [bar]
    """

    def __init__(self, n_u: int, prediction_horizon: int, control_horizon: int, *, output_weight: float,
                 move_weight: float, split_weight: float, slack_penalty, slack_quadratic: float,
                 speed_min, speed_max, rate_per_cycle: float, pressure_step_bar: float):
        hp, hu = int(prediction_horizon), int(control_horizon)
        self.n_u, self.hp, self.hu = n_u, hp, hu
        self.n_moves = k = n_u * hu
        self.w_out, self.w_move, self.w_split = float(output_weight), float(move_weight), float(split_weight)
        self.slack_penalty, self.slack_quadratic = slack_penalty, float(slack_quadratic)
        self.speed_min = np.asarray(speed_min, dtype=float)
        self.speed_max = np.asarray(speed_max, dtype=float)
        self.rate = float(rate_per_cycle)
        self.step_bar = float(pressure_step_bar)
        # M[i]: S_i = S_free_i + M[i] dU; the last move is held after H_u.
        self.M = np.zeros((hp + 1, n_u, k))
        for i in range(1, hp + 1):
            for j in range(min(i, hu)):
                self.M[i, :, j * n_u:(j + 1) * n_u] = np.eye(n_u)
        # I_new[l-1, j] = 1 when move j is in S_l; I_old the same for S_(l-1).
        lags = np.arange(1, hp + 1)[:, None]
        moves = np.arange(hu)[None, :]
        i_new = (moves < np.minimum(lags, hu)).astype(float)
        i_old = (moves < np.minimum(lags - 1, hu)).astype(float)
        diff = lags - lags.T
        self._lag = np.where(diff >= 0, diff, 0)
        self._lower = (diff >= 0).astype(float)
        self._powers = np.arange(hp, dtype=float)
        # The same per column of dU (move j of station u is column j n_u + u).
        self._col_station = np.tile(np.arange(n_u), hu)
        self._i_old_k = np.repeat(i_old, n_u, axis=1)
        self._i_new_k = np.repeat(i_new, n_u, axis=1)
        # Cost terms that do not change: the moves' weight, and the split term's structure per station,
        # sum_i M_i[u]^T M_i[u] and sum_i M_i[u] over the prediction horizon.
        self._p_move = 2.0 * self.w_move * np.eye(k)
        self._m_sq = np.einsum("hui,huj->uij", self.M[1:], self.M[1:]).reshape(n_u, k * k)
        self._m_sum = self.M[1:].sum(axis=0)
        # Hard speed rows over S_1..S_Hu: [M_i; -M_i], and how far the moves reach by then.
        self._g_speed = np.vstack([blk for i in range(1, hu + 1) for blk in (self.M[i], -self.M[i])])
        # Their right-hand sides per row: max(s (bound - S), -reach), s = +1 (upper) or -1 (lower).
        self._speed_station = np.tile(np.arange(n_u), 2 * hu)
        self._speed_sign = np.tile(np.r_[np.ones(n_u), -np.ones(n_u)], hu)
        self._speed_bound = np.tile(np.r_[self.speed_max, self.speed_min], hu)
        self._speed_reach = -self.rate * np.repeat(np.arange(1, hu + 1), 2 * n_u).astype(float)
        self._move_lb = np.full(k, -self.rate)
        self._move_ub = np.full(k, self.rate)
        self._row_sets: dict[tuple[str, ...], _RowSet] = {}
        self._zero_row = np.zeros((1, k))

    # ------------------------------------------------------------------ structure per row set
    def _row_set(self, rows: list[PressureRow], discharge: list[PressureRow]) -> _RowSet:
        key = tuple(r.name for r in rows)
        rs = self._row_sets.get(key)
        # The names find the set; the rows themselves must be the ones it was built from (a pressure map
        # replaced with other limits has rows of the same names).
        if rs is not None and len(rs.rows) == len(rows) and all(a is b for a, b in zip(rs.rows, rows, strict=True)):
            return rs
        hp, k = self.hp, self.n_moves
        groups = sorted({r.group for r in rows}) + [f"rate_{r.name}" for r in discharge]
        col = {g: k + j for j, g in enumerate(groups)}
        # The rows in the reference's order: pressure rows with a finite upper limit (instant-major), those
        # with a finite lower limit, then the rate rows' upper and lower sides (instant-major).
        table: list[tuple[int, int, float, PressureRow, int, int, float]] = []  # t1, t0, s, row, col, bias, rhs
        for side in (1.0, -1.0):
            for t in range(1, hp + 1):
                for j, r in enumerate(rows):
                    lim = r.upper_bar if side > 0 else r.lower_bar
                    if math.isfinite(lim):
                        table.append((t, 0, side, r, col[r.group], j, side * (lim - r.const_bar)))
        for side in (1.0, -1.0):
            for t in range(1, hp + 1):
                for r in discharge:
                    table.append((t, t - 1, side, r, col[f"rate_{r.name}"], -1, self.step_bar))
        n_speed = self._g_speed.shape[0]
        nz = k + len(groups)
        g = np.zeros((n_speed + len(table), nz))
        g[:n_speed, :k] = self._g_speed
        g[n_speed + np.arange(len(table)), np.array([c for *_, c, _, _ in table], dtype=int)] = -1.0
        t1 = np.array([e[0] for e in table], dtype=np.intp)
        t0 = np.array([e[1] for e in table], dtype=np.intp)
        sign = np.array([e[2] for e in table])
        coef = sign[:, None] * np.array([e[3].coef for e in table]).reshape(len(table), self.n_u)
        is_rate = np.array([e[5] < 0 for e in table])
        p_t = np.zeros((nz, nz))
        q_t = np.zeros(nz)
        slack = np.arange(k, nz)
        q_t[slack] = np.broadcast_to(np.asarray(self.slack_penalty, dtype=float), slack.shape)
        p_t[slack, slack] = 2.0 * self.slack_quadratic
        rs = _RowSet(
            names=key, rows=tuple(rows), groups=groups, g_template=g, p_template=p_t, q_template=q_t,
            lb=np.concatenate([self._move_lb, np.zeros(len(groups))]),
            ub=np.concatenate([self._move_ub, np.full(len(groups), math.inf)]),
            n_speed=n_speed, t1=t1, t0=t0,
            coef=coef,
            m=coef.T[:, :, None] * (self.M[t1] - self.M[t0]).transpose(1, 0, 2),
            rate=is_rate.astype(float), rhs=np.array([e[6] for e in table]),
            bias_sign=np.where(is_rate, 0.0, -sign),
            bias_row=np.array([max(e[5], 0) for e in table], dtype=np.intp),
        )
        if len(self._row_sets) >= 64:  # a handful occur in a run; bounded all the same
            self._row_sets.pop(next(iter(self._row_sets)))
        self._row_sets[key] = rs
        return rs

    # ------------------------------------------------------------------ per cycle
    def prediction(self, model: DesignModel, dq0: float, d: float, speeds_now, applied) -> Prediction:
        """Flow and speed predictions over the horizon for this cycle's model and estimates."""
        n_u, hp = self.n_u, self.hp
        a = model.a
        n_lin = np.asarray(model.speeds, dtype=float)
        b_old, b_new = model.b_old, model.b_new
        T = (a ** self._powers)[self._lag] * self._lower
        Phi = T @ (self._i_old_k * b_old[self._col_station] + self._i_new_k * b_new[self._col_station])
        now = np.asarray(speeds_now, dtype=float)
        app = np.asarray(applied, dtype=float)
        u_app = float(b_new @ (app - n_lin))
        w = np.full(hp, float(b_old @ (app - n_lin)) + u_app + model.c + d)
        w[0] = float(b_old @ (now - n_lin)) + u_app + model.c + d
        q_free = a * T[:, 0] * dq0 + T @ w
        S_free = np.empty((hp + 1, n_u))
        S_free[0] = now
        S_free[1:] = app
        return Prediction(q_free, Phi, S_free, self.M, hp, self.hu)

    def build(self, model: DesignModel, dq0: float, d: float, q_now: float, speeds_now, applied,
              target_dq: float, target_speeds, lin: RiseLinearisation, bias_bar: dict[str, float],
              rows: list[PressureRow], discharge: list[PressureRow]) -> QpData:
        """This cycle's QP over z = [dU, slacks], ``rows`` the selected pressure rows."""
        k = self.n_moves
        rs = self._row_set(rows, discharge)
        pred = self.prediction(model, dq0, d, speeds_now, applied)
        Phi, q_free = pred.Phi, pred.q_free
        app = pred.S_free[1]
        # Cost (26) and the split term, in squared bar of rise.
        H = (2.0 * self.w_out) * (Phi.T @ Phi) + self._p_move
        c = (2.0 * self.w_out) * (Phi.T @ (q_free - target_dq))
        if self.w_split != 0.0:
            g2 = lin.gain_bar * lin.gain_bar
            H += (2.0 * self.w_split) * (g2 @ self._m_sq).reshape(k, k)
            c += (2.0 * self.w_split) * ((g2 * (app - np.asarray(target_speeds, dtype=float))) @ self._m_sum)
        P = rs.p_template.copy()
        P[:k, :k] = 0.5 * (H + H.T)
        q = rs.q_template.copy()
        q[:k] = c
        # The rises' flow part at instants 0..H_p (0: now, at the present speeds and flow; E(0) = 0).
        g, h_flow, r0, n0 = lin.gain_bar, lin.flow_slope_bar, lin.rise_bar, lin.speeds
        phi_ext = np.concatenate([self._zero_row, Phi])
        flow_ext = np.concatenate([[q_now - lin.flow_m3_s], model.flow_m3_s + q_free - lin.flow_m3_s])
        rise_app = r0 + g * (app - n0)
        rise_now = r0 + g * (pred.S_free[0] - n0)
        rise = rise_app[:, None] - h_flow[:, None] * flow_ext  # (stations, instants 0..H_p)
        rise[:, 0] += rise_now - rise_app
        t1, t0 = rs.t1, rs.t0
        G = rs.g_template.copy()
        speeds_part = (g @ rs.m.reshape(self.n_u, -1)).reshape(-1, k)
        G[rs.n_speed:, :k] = speeds_part - (rs.coef @ h_flow)[:, None] * (phi_ext[t1] - phi_ext[t0])
        rhs = rs.rhs - ((rise[:, t1] - rs.rate * rise[:, t0]) * rs.coef.T).sum(axis=0)
        if bias_bar:
            bias = np.array([bias_bar.get(n, 0.0) for n in rs.names])
            rhs = rhs + rs.bias_sign * bias[rs.bias_row]
        # S_i <= max(upper, S - reach_i) and S_i >= min(lower, S + reach_i): a bound the moves cannot reach
        # in time is relaxed to what the rate allows (as ``speed_bound_rows``).
        h = np.concatenate([np.maximum(self._speed_sign * (self._speed_bound - app[self._speed_station]),
                                       self._speed_reach), rhs])
        return QpData(P, q, G, h, rs.lb.copy(), rs.ub.copy(), k, list(rs.groups), pred)
