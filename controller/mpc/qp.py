"""Small builders for the MPC's quadratic programs, and one checked solve.

Every builder returns plain arrays over the decision vector
z = [dU (n_u * H_u), slacks]: cost terms as (P, q) with the cost
1/2 z^T P z + q^T z, constraints as rows G z <= h. They are composed by
``controller.mpc.mpc`` and are tested one by one.

Flow predictions are affine in dU: q = q_free + Phi dU (``Prediction``).
Speeds at the sample instants are S_i = S_free_i + M_i dU. Pressures are
affine in the rises (``PressureMap``), and the rises are linearised in the
speeds and the flow around the current point, r_k = r_k0 + G_k (S_k - n_k0)
- H (Q - Q0) with G_k = 2 rho g a0 n_k0 and H = 2 rho g a1 Q0.

Soft constraints carry one slack per group (shared over the horizon: an L-inf
penalty per group) with an exact L1 penalty, so the QP is always feasible and
the slack is zero whenever the limits can be met.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field

import daqp
import numpy as np
import qpsolvers
from numpy.typing import NDArray
from scipy import sparse

from controller.mpc.design_model import DesignModel, PressureRow

__all__ = [
    "Prediction",
    "predict",
    "speed_bound_rows",
    "move_bounds",
    "output_cost",
    "move_cost",
    "split_cost",
    "soft_rows",
    "RiseLinearisation",
    "pressure_rows",
    "rate_rows",
    "QpData",
    "QpResult",
    "assemble",
    "solve_qp",
    "QpSolver",
    "check_solution",
    "unconstrained_solution",
]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Prediction:
    """Affine predictions over the horizon: q = q_free + Phi dU, S_i = S_free[i] + M[i] dU."""

    q_free: Array
    """Flow deviation dQ(k+i), i = 1..H_p, with dU = 0. [m^3/s]"""
    Phi: Array
    """(H_p, n_u H_u) [m^3/s per unit speed]"""
    S_free: Array
    """(H_p + 1, n_u) absolute speeds at k+i, i = 0..H_p, with dU = 0. [-]"""
    M: Array
    """(H_p + 1, n_u, n_u H_u) speed sensitivities. [-]"""
    horizon: int
    control_horizon: int


def predict(model: DesignModel, dq0: float, d: float, speeds_now, applied, horizon: int,
            control_horizon: int) -> Prediction:
    """Predictions of the design model over H_p cycles for moves dU over H_u cycles.

    Parameters
    ----------
    dq0 : float
        Flow deviation from Q_lin now (the filter's estimate). [m^3/s]
    d : float
        Disturbance estimate. [m^3/s]
    speeds_now : sequence of float
        Actual speeds now: the start of this cycle's ramp. [-]
    applied : sequence of float
        Speeds commanded last cycle: the base of the increments. [-]
    """
    n_u = len(model.speeds)
    nz = n_u * control_horizon
    n_lin = np.asarray(model.speeds, dtype=float)
    S_free = np.empty((horizon + 1, n_u))
    M = np.zeros((horizon + 1, n_u, nz))
    S_free[0] = np.asarray(speeds_now, dtype=float)
    S_free[1:] = np.asarray(applied, dtype=float)
    for i in range(1, horizon + 1):
        # S_i = u(k+i-1) = applied + sum of the moves made so far (the last move is held after H_u).
        for j in range(min(i, control_horizon)):
            M[i, :, j * n_u:(j + 1) * n_u] = np.eye(n_u)
    a, b_old, b_new, c = model.a, model.b_old, model.b_new, model.c
    q_free = np.empty(horizon)
    Phi = np.zeros((horizon, nz))
    q, row = float(dq0), np.zeros(nz)
    for i in range(1, horizon + 1):
        q = a * q + b_old @ (S_free[i - 1] - n_lin) + b_new @ (S_free[i] - n_lin) + c + d
        row = a * row + b_old @ M[i - 1] + b_new @ M[i]
        q_free[i - 1] = q
        Phi[i - 1] = row
    return Prediction(q_free, Phi, S_free, M, horizon, control_horizon)


def speed_bound_rows(pred: Prediction, lower, upper, rate: float, nz: int) -> tuple[Array, Array]:
    """Hard rows lower <= S_i <= upper for the commanded speeds S_1..S_Hu (G dU <= h). [-]

    A bound that the moves cannot reach from the present speed in time
    (after a take-over outside the range) is relaxed to what the rate
    limit allows, so the hard part of the QP stays feasible; the clamp
    does the rest.
    """
    rows, rhs = [], []
    lower = np.asarray(lower, dtype=float)
    upper = np.asarray(upper, dtype=float)
    for i in range(1, pred.control_horizon + 1):
        M, s = pred.M[i], pred.S_free[i]
        reach = i * rate
        rows += [M, -M]
        rhs += [np.maximum(upper, s - reach) - s, s - np.minimum(lower, s + reach)]
    G = np.vstack(rows)
    return np.hstack([G, np.zeros((G.shape[0], nz - G.shape[1]))]), np.concatenate(rhs)


def move_bounds(n_u: int, control_horizon: int, rate: float) -> tuple[Array, Array]:
    """Hard box on the moves, |du| <= rate per cycle (27). [-]"""
    return np.full(n_u * control_horizon, -rate), np.full(n_u * control_horizon, rate)


def output_cost(pred: Prediction, weight: float, target_dq: float, nz: int) -> tuple[Array, Array]:
    """sum_i Q_w (q_i - target)^2 over the prediction horizon (26). Returns (P, q) over nz variables."""
    P = np.zeros((nz, nz))
    q = np.zeros(nz)
    k = pred.Phi.shape[1]
    e = pred.q_free - target_dq
    P[:k, :k] = 2.0 * weight * pred.Phi.T @ pred.Phi
    q[:k] = 2.0 * weight * pred.Phi.T @ e
    return P, q


def move_cost(n_moves: int, weight: float, nz: int) -> tuple[Array, Array]:
    """sum_j R_w |du_j|^2 (26), per station."""
    P = np.zeros((nz, nz))
    P[:n_moves, :n_moves] = 2.0 * weight * np.eye(n_moves)
    return P, np.zeros(nz)


def split_cost(pred: Prediction, weight: float, target_speeds, rise_gain_bar, nz: int) -> tuple[Array, Array]:
    """Secondary term sum_i w |G (S_i - n_target)|^2, the rises' distance from the target split. [bar^2]

    ``rise_gain_bar`` is d r_k / d n_k in bar, so the term is in squared bar
    of station rise and the two stations are weighted by what they do to the
    pressures.
    """
    P = np.zeros((nz, nz))
    q = np.zeros(nz)
    if weight == 0.0:
        return P, q
    k = pred.M.shape[2]
    g = np.asarray(rise_gain_bar, dtype=float)
    E = g[None, :, None] * pred.M[1:]  # (H_p, n_u, k)
    e = g[None, :] * (pred.S_free[1:] - np.asarray(target_speeds, dtype=float))  # (H_p, n_u)
    P[:k, :k] = 2.0 * weight * np.einsum("hui,huj->ij", E, E)
    q[:k] = 2.0 * weight * np.einsum("hui,hu->i", E, e)
    return P, q


def soft_rows(E: Array, e: Array, lower: Array, upper: Array, slack_col, nz: int) -> tuple[Array, Array]:
    """Rows lower - s <= E z + e <= upper + s, each row with its group's slack column; infinite limits dropped.

    ``slack_col`` is one column index for all rows or one per row.
    """
    E = np.atleast_2d(E)
    n = E.shape[0]
    cols = np.broadcast_to(np.asarray(slack_col, dtype=int), (n,))
    up = np.isfinite(upper)
    lo = np.isfinite(lower)
    G = np.zeros((int(up.sum() + lo.sum()), nz))
    k = E.shape[1]
    nu_ = int(up.sum())
    G[:nu_, :k] = E[up]
    G[np.arange(nu_), cols[up]] = -1.0
    G[nu_:, :k] = -E[lo]
    G[nu_ + np.arange(int(lo.sum())), cols[lo]] = -1.0
    h = np.concatenate([upper[up] - e[up], e[lo] - lower[lo]])
    return G, h


@dataclass(frozen=True)
class RiseLinearisation:
    """Station rises linearised at (n0, Q0): r_k = r0_k + G_k (n_k - n0_k) - H (Q - Q0). [bar]"""

    speeds: Array
    flow_m3_s: float
    rise_bar: Array
    gain_bar: Array
    """G_k = 2 rho g a0 n0_k. [bar per unit speed]"""
    flow_slope_bar: Array
    """H_k = 2 rho g a1 Q0. [bar per m^3/s]"""

    @classmethod
    def at(cls, line, speeds, flow_m3_s: float) -> RiseLinearisation:
        p = line.pipeline
        n = np.asarray(speeds, dtype=float)
        rho_g_bar = line.rho_g / 1e5
        a0 = np.array([s.pump.a0_m for s in p.stations])
        a1 = np.array([s.pump.a1_s2_m5 for s in p.stations])
        rise = rho_g_bar * (a0 * n * n - a1 * flow_m3_s * flow_m3_s)
        return cls(n, float(flow_m3_s), rise, 2.0 * rho_g_bar * a0 * n, 2.0 * rho_g_bar * a1 * flow_m3_s)

    def rises(self, speeds_expr: tuple[Array, Array], flow_expr: tuple[Array, Array | float]) -> list[tuple[Array, Array]]:
        """Affine expressions (E, e) of each rise from affine expressions of the speeds and the flow.

        ``speeds_expr`` is (E_n (..., n_u, k), e_n (..., n_u)), absolute speeds;
        ``flow_expr`` is (E_q (..., k), e_q (...)), absolute flow. Leading axes
        (the horizon) broadcast.
        """
        E_n, e_n = speeds_expr
        E_q, e_q = flow_expr
        out = []
        for j in range(self.rise_bar.size):
            E = self.gain_bar[j] * E_n[..., j, :] - self.flow_slope_bar[j] * E_q
            e = (self.rise_bar[j] + self.gain_bar[j] * (e_n[..., j] - self.speeds[j])
                 - self.flow_slope_bar[j] * (e_q - self.flow_m3_s))
            out.append((E, e))
        return out


def _row_arrays(rows: list[PressureRow], bias_bar: dict[str, float], n_u: int):
    coef = np.array([r.coef for r in rows]).reshape(len(rows), n_u)
    const = np.array([r.const_bar + bias_bar.get(r.name, 0.0) for r in rows])
    lower = np.array([r.lower_bar for r in rows])
    upper = np.array([r.upper_bar for r in rows])
    return coef, const, lower, upper


def _horizon_rises(pred: Prediction, q_lin: float, lin: RiseLinearisation):
    """Rises at the instants k+1..k+H_p as arrays (H_p, k) and (H_p,)."""
    speeds = (pred.M[1:], pred.S_free[1:])
    flow = (pred.Phi, q_lin + pred.q_free)
    return lin.rises(speeds, flow)


def _combine(coef, const, rises):
    """Every row at every instant from the rises' expressions: E (H, rows, k), e (H, rows). Summed station by
    station in order (for two stations: alpha E1 + beta E2 and const + alpha e1 + beta e2, as before)."""
    E = coef[None, :, 0, None] * rises[0][0][:, None, :]
    e = const[None, :] + coef[None, :, 0] * rises[0][1][:, None]
    for j in range(1, len(rises)):
        E = E + coef[None, :, j, None] * rises[j][0][:, None, :]
        e = e + coef[None, :, j] * rises[j][1][:, None]
    return E, e


def pressure_rows(pred: Prediction, q_lin: float, rows: list[PressureRow], lin: RiseLinearisation,
                  bias_bar: dict[str, float], slack_cols: dict[str, int], nz: int) -> tuple[Array, Array]:
    """Soft pressure limits of every selected row at every predicted instant k+1..k+H_p (27), (1)-(3)."""
    rises = _horizon_rises(pred, q_lin, lin)
    coef, const, lower, upper = _row_arrays(rows, bias_bar, len(rises))
    E, e = _combine(coef, const, rises)
    hp, nr = e.shape
    cols = np.tile([slack_cols[r.group] for r in rows], hp)
    return soft_rows(E.reshape(hp * nr, -1), e.reshape(-1), np.tile(lower, hp), np.tile(upper, hp), cols, nz)


def rate_rows(pred: Prediction, q_lin: float, q_now: float, rows: list[PressureRow], lin: RiseLinearisation,
              max_step_bar: float, slack_cols: dict[str, int], nz: int) -> tuple[Array, Array]:
    """Soft |P(k+i) - P(k+i-1)| <= max_step for the given (discharge) rows, i = 1..H_p. [bar per cycle]

    P(k) is the model value now (a bias cancels in the difference).
    """
    k = pred.Phi.shape[1]
    now = lin.rises((np.zeros((len(lin.speeds), k)), pred.S_free[0]), (np.zeros(k), q_now))
    rises = [(np.vstack([F[None, :], E]), np.concatenate([[f], e]))
             for (E, e), (F, f) in zip(_horizon_rises(pred, q_lin, lin), now, strict=True)]
    coef, const, _, _ = _row_arrays(rows, {}, len(rises))
    E, e = _combine(coef, const, rises)
    dE = (E[1:] - E[:-1]).reshape(-1, k)
    de = (e[1:] - e[:-1]).reshape(-1)
    hp = pred.horizon
    cols = np.tile([slack_cols[f"rate_{r.name}"] for r in rows], hp)
    lim = np.full(de.size, max_step_bar)
    return soft_rows(dE, de, -lim, lim, cols, nz)


@dataclass
class QpData:
    """A QP min 1/2 z^T P z + q^T z s.t. G z <= h, lb <= z <= ub, with the names of its slack columns."""

    P: Array
    q: Array
    G: Array
    h: Array
    lb: Array
    ub: Array
    n_moves: int
    slack_names: list[str] = field(default_factory=list)
    prediction: Prediction | None = None
    """The flow prediction the QP was built on (dynamic MPC only)."""


@dataclass(frozen=True)
class QpResult:
    """Outcome of one solve: the solution only counts if ``ok`` (solved and checked)."""

    ok: bool
    status: str
    """``solved`` or the reason it is not (the backend's status, ``check_failed: ...``, ``exception: ...``)."""
    x: Array | None
    cost: float
    iterations: int
    """Backend iterations (DAQP's active-set changes, OSQP's); -1 where qpsolvers does not pass them on (Clarabel)."""
    solve_ms: float
    """Wall time of the backend call: DAQP's workspace update and solve, or the call through qpsolvers with its
    conversion. [ms]"""


def assemble(cost_terms: list[tuple[Array, Array]], constraints: list[tuple[Array, Array]], lb: Array,
             ub: Array, n_moves: int, slack_names: list[str], slack_penalty: float | list[float],
             slack_quadratic: float) -> QpData:
    """Sum the cost terms, add the exact penalty on the slacks, stack the constraints."""
    nz = lb.size
    P = np.zeros((nz, nz))
    q = np.zeros(nz)
    for Pi, qi in cost_terms:
        P += Pi
        q += qi
    pen = np.broadcast_to(np.asarray(slack_penalty, dtype=float), (len(slack_names),))
    for j in range(len(slack_names)):
        col = n_moves + j
        q[col] += pen[j]
        P[col, col] += 2.0 * slack_quadratic
    P = 0.5 * (P + P.T)
    G = np.vstack([c[0] for c in constraints]) if constraints else np.zeros((0, nz))
    h = np.concatenate([c[1] for c in constraints]) if constraints else np.zeros(0)
    return QpData(P, q, G, h, lb, ub, n_moves, list(slack_names))


# OSQP's default tolerances (1e-3) are coarse for costs of order 1e-2: its plans then differ from the
# interior-point solution by ~5e-4 in speed. Tightened, with polishing, it agrees to ~1e-6.
_SOLVER_OPTIONS: dict[str, dict] = {
    "osqp": {"eps_abs": 1e-8, "eps_rel": 1e-8, "polish": True, "max_iter": 20000},
}


def solve_qp(data: QpData, solver: str, tolerance: float) -> QpResult:
    """Solve through qpsolvers; any status but solved, or a solution that fails the check, is a failure."""
    # Box bounds become rows here, and the matrices go in sparse: qpsolvers' own box conversion and
    # dense-to-sparse step cost several times the solve itself on a problem this small.
    G, h = _with_box_rows(data)
    if solver == "daqp":
        problem = qpsolvers.Problem(data.P, data.q, G, h)
    else:
        problem = qpsolvers.Problem(sparse.csc_matrix(data.P), data.q, sparse.csc_matrix(G), h)
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a failed status is reported through QpResult, not a warning
            sol = qpsolvers.solve_problem(problem, solver=solver, **_SOLVER_OPTIONS.get(solver, {}))
    except Exception as exc:  # noqa: BLE001 - any backend error is a failed solve, handled by the ladder
        return QpResult(False, f"exception: {type(exc).__name__}", None, math.nan, -1,
                        (time.perf_counter() - t0) * 1e3)
    solve_ms = (time.perf_counter() - t0) * 1e3
    iterations = -1
    extras = getattr(sol, "extras", None) or {}
    info = extras.get("info")
    if info is not None and hasattr(info, "iter"):
        iterations = int(info.iter)
    if not sol.found or sol.x is None:
        status = str(extras.get("status", getattr(info, "status", "not solved")))
        return QpResult(False, f"failed: {status}", None, math.nan, iterations, solve_ms)
    x = np.asarray(sol.x, dtype=float)
    reason = check_solution(data, x, tolerance)
    if reason is not None:
        return QpResult(False, f"check_failed: {reason}", None, math.nan, iterations, solve_ms)
    cost = float(0.5 * x @ data.P @ x + data.q @ x)
    return QpResult(True, "solved", x, cost, iterations, solve_ms)


# DAQP's bound for "no bound": a limit at or beyond it is not a constraint.
_DAQP_INF = 1e30


class QpSolver:
    """One QP backend kept from cycle to cycle, for one kind of problem (the dynamic QP, or the target's).

    With ``daqp`` the solver's workspace is set up once per problem shape and
    updated in place afterwards: the factorisations are reused, and each solve
    starts from the last cycle's active set (a warm start), which is usually
    the answer or one swap away from it. The box on z goes in as DAQP's simple
    bounds, not as rows. A failed warm solve is retried once from a cold
    start, so a stale active set never costs a cycle's plan. Every other
    solver goes through qpsolvers, as ``solve_qp`` does: the way to compare
    backends in studies.

    The answer is checked as ``solve_qp``'s is: whatever the backend says,
    only a finite solution within the limits counts.
    """

    def __init__(self, solver: str, tolerance: float):
        self.solver = solver
        self.tolerance = float(tolerance)
        self._model: object | None = None
        self._shape: tuple[int, int] | None = None
        self.setups = 0
        """Workspace set-ups so far: one per change of the problem's shape, plus cold retries."""

    def reset(self) -> None:
        """Forget the workspace and its active set (the next solve starts cold)."""
        self._model, self._shape = None, None

    def solve(self, data: QpData) -> QpResult:
        if self.solver != "daqp":
            return solve_qp(data, self.solver, self.tolerance)
        t0 = time.perf_counter()
        try:
            x, exitflag, iterations = self._daqp(data)
        except Exception as exc:  # noqa: BLE001 - any backend error is a failed solve, handled by the ladder
            self.reset()
            return QpResult(False, f"exception: {type(exc).__name__}", None, math.nan, -1,
                            (time.perf_counter() - t0) * 1e3)
        solve_ms = (time.perf_counter() - t0) * 1e3
        if exitflag < 1 or x is None:
            self.reset()
            return QpResult(False, f"failed: daqp exitflag {exitflag}", None, math.nan, iterations, solve_ms)
        reason = check_solution(data, x, self.tolerance)
        if reason is not None:
            self.reset()
            return QpResult(False, f"check_failed: {reason}", None, math.nan, iterations, solve_ms)
        cost = float(0.5 * x @ data.P @ x + data.q @ x)
        return QpResult(True, "solved", x, cost, iterations, solve_ms)

    def _daqp(self, data: QpData) -> tuple[Array | None, int, int]:
        nz, m = data.q.size, data.G.shape[0]
        # DAQP writes into what it is handed and refuses read-only arrays: copies only where one is.
        P, q, G = (np.require(a, dtype=np.float64, requirements=["C", "W"]) for a in (data.P, data.q, data.G))
        upper = np.concatenate([np.minimum(data.ub, _DAQP_INF), data.h])
        lower = np.concatenate([np.maximum(data.lb, -_DAQP_INF), np.full(m, -_DAQP_INF)])
        iterations = 0
        # A problem with no rows (bounds only) is set up afresh each time: DAQP cannot update one in place.
        if self._model is not None and self._shape == (nz, m) and m > 0:
            model = self._model
            if model.update(H=P, f=q, A=G, bupper=upper, blower=lower) >= 0:  # type: ignore[attr-defined]
                x, _, exitflag, info = model.solve()  # type: ignore[attr-defined]
                iterations = int(info["iterations"])
                if exitflag >= 1:
                    return np.asarray(x, dtype=float), exitflag, iterations
        # A new shape, or a warm solve that failed: set the workspace up from scratch.
        model = daqp.Model()
        self.setups += 1
        if model.setup(P, q, G, upper, lower)[0] < 0:
            self.reset()
            return None, -1, iterations
        x, _, exitflag, info = model.solve()
        self._model, self._shape = model, (nz, m)
        return (np.asarray(x, dtype=float) if exitflag >= 1 else None), exitflag, iterations + int(info["iterations"])


def _with_box_rows(data: QpData) -> tuple[Array, Array]:
    nz = data.q.size
    eye = np.eye(nz)
    up = np.isfinite(data.ub)
    lo = np.isfinite(data.lb)
    G = np.vstack([data.G, eye[up], -eye[lo]])
    h = np.concatenate([data.h, data.ub[up], -data.lb[lo]])
    return G, h


def check_solution(data: QpData, x: Array, tolerance: float) -> str | None:
    """Why x is not an acceptable solution of the QP, or None. Never trust a solver's word alone."""
    if x.shape != data.q.shape:
        return "wrong size"
    if not np.isfinite(x).all():
        return "not finite"
    # Element by element: a NaN limit leaves its own row unchecked, never the others (a max would be NaN).
    if (x < data.lb - tolerance).any() or (x > data.ub + tolerance).any():
        return "bounds"
    if data.G.shape[0]:
        viol = data.G @ x - data.h
        if (viol > tolerance * (1.0 + np.abs(data.h))).any():
            return f"constraint residual {float(np.nanmax(viol)):.3g}"
    return None


def unconstrained_solution(data: QpData) -> Array:
    """Minimiser of the cost alone over the moves (slacks at zero): -P^-1 q, by a linear solve."""
    k = data.n_moves
    return np.asarray(np.linalg.solve(data.P[:k, :k], -data.q[:k]), dtype=np.float64)
