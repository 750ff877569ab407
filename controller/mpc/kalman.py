"""Linear Kalman filter (22)-(25) and the innovation monitor that keeps faults out of it.

``KalmanFilter`` is generic (any A, B, C): the adaptive controller runs it on
the augmented state x = [dQ, d] of the offset-free design (section 5.2). The
update uses ``np.linalg.solve`` for the gain and the Joseph form for the
covariance, which stays symmetric and positive semi-definite even with a
gain that is not exactly optimal (rounding, a gated sample, a model change).

``InnovationMonitor`` judges the normalised innovation squared (NIS): one
sample far outside its distribution is not learned from (a spike), and a
window whose mean NIS is above its chi-square quantile means the sensor or
the model is broken, which is reported, not absorbed into the disturbance.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "KalmanUpdate",
    "KalmanFilter",
    "chi2_quantile",
    "InnovationMonitor",
    "offset_free_detectable",
]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class KalmanUpdate:
    """What one measurement update did."""

    innovation: Array
    """y - C x_prior. [unit of y]"""
    innovation_cov: Array
    """S = C P C^T + R. [unit of y squared]"""
    nis: float
    """e^T S^-1 e: chi-square with dim(y) degrees of freedom when the filter is consistent. [-]"""
    gain: Array
    applied: bool
    """False when the sample was gated out (the state and covariance kept the prior)."""


class KalmanFilter:
    """Discrete Kalman filter x(k+1) = A x + B u + w, y = C x + v.

    Parameters
    ----------
    A, B, C : array_like
        Model matrices (n x n, n x m, p x n).
    Q, R : array_like
        Process and measurement noise covariances (n x n, p x p), Q_f and R_f of the study.
    x0, P0 : array_like
        Initial state and covariance.
    """

    def __init__(self, A: ArrayLike, B: ArrayLike, C: ArrayLike, Q: ArrayLike, R: ArrayLike,
                 x0: ArrayLike, P0: ArrayLike):
        self.A = np.atleast_2d(np.asarray(A, dtype=float))
        self.B = np.atleast_2d(np.asarray(B, dtype=float))
        self.C = np.atleast_2d(np.asarray(C, dtype=float))
        self.Q = np.atleast_2d(np.asarray(Q, dtype=float))
        self.R = np.atleast_2d(np.asarray(R, dtype=float))
        n = self.A.shape[0]
        if self.A.shape != (n, n) or self.Q.shape != (n, n) or self.C.shape[1] != n or self.B.shape[0] != n:
            raise ValueError("inconsistent Kalman filter dimensions")
        if self.R.shape != (self.C.shape[0], self.C.shape[0]):
            raise ValueError("R must be p x p with p the number of outputs")
        self.x = np.asarray(x0, dtype=float).reshape(n).copy()
        self.P = np.atleast_2d(np.asarray(P0, dtype=float)).copy()
        if self.P.shape != (n, n):
            raise ValueError("P0 must be n x n")

    def set_model(self, A: ArrayLike | None = None, B: ArrayLike | None = None) -> None:
        """Replace A and/or B (after a re-linearisation or an RLS update); x and P are kept."""
        if A is not None:
            A = np.atleast_2d(np.asarray(A, dtype=float))
            if A.shape != self.A.shape:
                raise ValueError("A changes shape")
            self.A = A
        if B is not None:
            B = np.atleast_2d(np.asarray(B, dtype=float))
            if B.shape[0] != self.A.shape[0]:
                raise ValueError("B must have n rows")
            self.B = B

    def transform(self, T: ArrayLike, offset: ArrayLike) -> None:
        """Change of coordinates x' = T x + offset (a new linearisation frame): P' = T P T^T."""
        T = np.atleast_2d(np.asarray(T, dtype=float))
        self.x = T @ self.x + np.asarray(offset, dtype=float)
        self.P = T @ self.P @ T.T
        self.P = 0.5 * (self.P + self.P.T)

    def predict(self, u: ArrayLike) -> Array:
        """Time update (22): x = A x + B u, P = A P A^T + Q. Returns the prior state."""
        u = np.asarray(u, dtype=float).reshape(self.B.shape[1])
        self.x = self.A @ self.x + self.B @ u
        self.P = self.A @ self.P @ self.A.T + self.Q
        self.P = 0.5 * (self.P + self.P.T)
        return self.x.copy()

    def innovation(self, y: ArrayLike) -> tuple[Array, Array, float]:
        """Innovation e, its covariance S and the NIS e^T S^-1 e, without changing the state."""
        y = np.asarray(y, dtype=float).reshape(self.C.shape[0])
        e = y - self.C @ self.x
        S = self.C @ self.P @ self.C.T + self.R
        nis = float(e @ np.linalg.solve(S, e))
        return e, S, nis

    def update(self, y: ArrayLike, gate: float | None = None) -> KalmanUpdate:
        """Measurement update (23)-(25); with ``gate``, a sample whose NIS exceeds it is not applied.

        The gain solves S K^T = C P (never an explicit inverse), and the
        covariance is the Joseph form (I - K C) P (I - K C)^T + K R K^T.
        """
        e, S, nis = self.innovation(y)
        PCt = self.P @ self.C.T
        K = np.linalg.solve(S, PCt.T).T  # S symmetric: K = P C^T S^-1
        if gate is not None and not nis <= gate:
            return KalmanUpdate(e, S, nis, K, applied=False)
        self.x = self.x + K @ e
        IKC = np.eye(self.A.shape[0]) - K @ self.C
        self.P = IKC @ self.P @ IKC.T + K @ self.R @ K.T
        self.P = 0.5 * (self.P + self.P.T)
        return KalmanUpdate(e, S, nis, K, applied=True)


def chi2_quantile(p: float, dof: float) -> float:
    """Chi-square quantile by the Wilson-Hilferty cube approximation (within ~1 % for dof >= 5). [-]

    Parameters
    ----------
    p : float
        Probability, 0 < p < 1. [-]
    dof : float
        Degrees of freedom. [-]
    """
    # Standard normal quantile by Acklam's rational approximation (|error| < 1.2e-9), no scipy needed.
    z = _normal_quantile(p)
    c = 2.0 / (9.0 * dof)
    return dof * (1.0 - c + z * math.sqrt(c)) ** 3


def _normal_quantile(p: float) -> float:
    if not 0.0 < p < 1.0:
        raise ValueError("p must lie in (0, 1)")
    a = (-3.969683028665376e01, 2.209460984245205e02, -2.759285104469687e02,
         1.383577518672690e02, -3.066479806614716e01, 2.506628277459239e00)
    b = (-5.447609879822406e01, 1.615858368580409e02, -1.556989798598866e02,
         6.680131188771972e01, -1.328068155288572e01)
    c = (-7.784894002430293e-03, -3.223964580411365e-01, -2.400758277161838e00,
         -2.549732539343734e00, 4.374664141464968e00, 2.938163982698783e00)
    d = (7.784695709041462e-03, 3.224671290700398e-01, 2.445134137142996e00, 3.754408661907416e00)
    lo, hi = 0.02425, 1.0 - 0.02425
    if p < lo:
        q = math.sqrt(-2.0 * math.log(p))
        return (((((c[0] * q + c[1]) * q + c[2]) * q + c[3]) * q + c[4]) * q + c[5]) / (
            (((d[0] * q + d[1]) * q + d[2]) * q + d[3]) * q + 1.0)
    if p > hi:
        q = math.sqrt(-2.0 * math.log(1.0 - p))
        return -(((((c[0] * q + c[1]) * q + c[2]) * q + c[3]) * q + c[4]) * q + c[5]) / (
            (((d[0] * q + d[1]) * q + d[2]) * q + d[3]) * q + 1.0)
    q = p - 0.5
    r = q * q
    return (((((a[0] * r + a[1]) * r + a[2]) * r + a[3]) * r + a[4]) * r + a[5]) * q / (
        ((((b[0] * r + b[1]) * r + b[2]) * r + b[3]) * r + b[4]) * r + 1.0)


class InnovationMonitor:
    """Windowed NIS test: the mean NIS of the last ``window`` samples against its chi-square bound.

    With a consistent filter the sum of ``window`` NIS values of a scalar
    output is chi-square with ``window`` degrees of freedom; a mean above
    ``chi2_quantile(probability, window) / window`` is a fault. Gated samples
    enter the window too (with their NIS), so a persistent break shows up.
    """

    def __init__(self, window: int, probability: float, outputs: int = 1):
        self.window = int(window)
        self.bound = chi2_quantile(probability, self.window * outputs) / self.window
        self._values: deque[float] = deque(maxlen=self.window)

    def push(self, nis: float) -> None:
        self._values.append(float(nis) if math.isfinite(nis) else 1e9)

    def reset(self) -> None:
        self._values.clear()

    @property
    def mean(self) -> float:
        return float(sum(self._values) / len(self._values)) if self._values else 0.0

    @property
    def full(self) -> bool:
        return len(self._values) == self.window

    @property
    def fault(self) -> bool:
        # A half-filled window is judged too (scaled bound would be looser; the full-window bound is kept,
        # which is stricter): a break right after a reset must not hide for a whole window.
        return len(self._values) >= max(5, self.window // 3) and self.mean > self.bound


def offset_free_detectable(A: ArrayLike, C: ArrayLike, n_disturbance: int, tol: float = 1e-9) -> bool:
    """Offset-free condition of the disturbance model, and observability of the augmented pair.

    For x = [x_p; d] with A = [[A_p, B_d], [0, I]] and C = [C_p, C_d], the
    disturbance is estimable without offset iff
    rank [[I - A_p, -B_d], [C_p, C_d]] = n_p + n_d (Pannocchia & Rawlings 2003),
    and (A, C) must be detectable; for the small systems here observability
    of (A, C) is checked, which implies it.
    """
    A = np.atleast_2d(np.asarray(A, dtype=float))
    C = np.atleast_2d(np.asarray(C, dtype=float))
    n = A.shape[0]
    n_p = n - n_disturbance
    Ap, Bd = A[:n_p, :n_p], A[:n_p, n_p:]
    Cp, Cd = C[:, :n_p], C[:, n_p:]
    M = np.block([[np.eye(n_p) - Ap, -Bd], [Cp, Cd]])
    if np.linalg.matrix_rank(M, tol=tol * max(1.0, np.abs(M).max())) < n:
        return False
    obs = np.vstack([C @ np.linalg.matrix_power(A, k) for k in range(n)])
    return bool(np.linalg.matrix_rank(obs, tol=tol * max(1.0, np.abs(obs).max())) == n)
