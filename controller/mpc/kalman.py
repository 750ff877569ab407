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
from scipy import sparse

from controller.mpc.design_model import BAR
from controller.mpc.wave_model import WaveModel

__all__ = [
    "KalmanUpdate",
    "KalmanFilter",
    "chi2_quantile",
    "InnovationMonitor",
    "NoiseEstimator",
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
        self._eye = np.eye(n)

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
        y = np.asarray(y, dtype=float).reshape(self.C.shape[0])
        PCt = self.P @ self.C.T
        e = y - self.C @ self.x
        S = self.C @ PCt + self.R
        # One solve for both S^-1 e (the NIS) and S^-1 C P (the gain; S symmetric: K = P C^T S^-1).
        X = np.linalg.solve(S, np.column_stack([e, PCt.T]))
        nis = float(e @ X[:, 0])
        K = X[:, 1:].T
        if gate is not None and not nis <= gate:
            return KalmanUpdate(e, S, nis, K, applied=False)
        self.x = self.x + K @ e
        IKC = self._eye - K @ self.C
        P = IKC @ self.P @ IKC.T + K @ self.R @ K.T
        self.P = 0.5 * (P + P.T)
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


class NoiseEstimator:
    """The measurement noise of each channel, from the filter's own innovations (covariance matching).

    For a consistent filter E[e e^T] = C P- C^T + R (Mehra 1970): each
    channel keeps an exponentially weighted mean and variance of its
    innovation e_j, and var(e_j) - (C P- C^T)_jj estimates R_jj. The variance
    is taken about the running mean, so a bias of the sensor (a mean, which
    the NIS test and the CUSUM are there to see) does not pass for noise; the
    caller stops feeding it while a fault or a jump is being handled.

    Bounded: the nominal (datasheet) variance is kept while the estimate lies
    within nominal / b .. nominal * b (``dead_band``); beyond that the ratio
    to the nominal less (b - 1) is used (above; the reciprocal rule below), so
    the value moves continuously from the band's edge and tends to the
    estimate, and it stays within ``sigma_ratio_min`` .. ``sigma_ratio_max``
    times the nominal sigma. Before ``early`` samples the filter takes the
    highest variance (the noise is not known yet: the meter is trusted
    least, so its first samples do not drive the pumps), from then on the
    estimate (a rough value at first, but a meter 2.4 times noisier than its
    datasheet would pass 2.4 times too much of its noise to the pumps
    meanwhile); the fault test (:meth:`test_variance`) judges against an
    upper confidence bound until ``warmup`` samples.

    Parameters
    ----------
    nominal : array_like
        Nominal variance of each channel. [unit^2]
    window : int
        Time constant of the exponential averages. [samples]
    """

    def __init__(self, nominal: ArrayLike, window: int, warmup: int = 60, dead_band: float = 1.5,
                 sigma_ratio_min: float = 0.33, sigma_ratio_max: float = 3.0, early: int = 10):
        self.nominal = np.atleast_1d(np.asarray(nominal, dtype=float)).copy()
        self.window = int(window)
        self.warmup = int(warmup)
        self.early = min(int(early), self.warmup)
        self.dead_band = float(dead_band)
        self._lo, self._hi = sigma_ratio_min**2, sigma_ratio_max**2
        m = self.nominal.size
        self._n = np.zeros(m, dtype=int)
        self._mean = np.zeros(m)
        self._var = self.nominal.copy()
        self._prior = np.zeros(m)
        self.estimate = self.nominal.copy()
        """The raw variance estimate of each channel (nominal for the first ``early`` samples). [unit^2]"""

    def update(self, innovation: ArrayLike, prior_var: ArrayLike, channels: ArrayLike | None = None) -> None:
        """Feed one innovation per channel (``channels``: which entries of the filter's outputs they are)."""
        e = np.atleast_1d(np.asarray(innovation, dtype=float))
        hp = np.atleast_1d(np.asarray(prior_var, dtype=float))
        idx = np.arange(self.nominal.size) if channels is None else np.flatnonzero(np.asarray(channels))
        for j, ej, hj in zip(idx, e, hp, strict=True):
            if not (math.isfinite(ej) and math.isfinite(hj)):
                continue
            self._n[j] += 1
            alpha = max(1.0 / self._n[j], 1.0 / self.window)
            d = ej - self._mean[j]
            self._mean[j] += alpha * d
            self._var[j] = (1.0 - alpha) * (self._var[j] + alpha * d * d)
            self._prior[j] = hj
            if self._n[j] >= self.early:
                self.estimate[j] = max(self._var[j] - hj, self.nominal[j] * self._lo)

    @property
    def learned(self) -> NDArray[np.bool_]:
        """Whether each channel has had its warm-up samples (its estimate replaced the nominal)."""
        return self._n >= self.warmup

    @property
    def R(self) -> Array:
        """The variance of each channel for the filter. [unit^2]"""
        # Channel by channel in floats: a filter has a few channels, and this runs every cycle.
        b = self.dead_band
        out = np.empty(self.nominal.size)
        for j, (est, nom, n) in enumerate(zip(self.estimate.tolist(), self.nominal.tolist(), self._n.tolist(), strict=True)):
            if n < self.early:
                used = self._hi
            else:
                ratio = est / nom
                if ratio > b:
                    used = ratio - (b - 1.0)
                elif ratio < 1.0 / b:
                    used = 1.0 / max(1.0 / max(ratio, 1e-300) - (b - 1.0), 1e-300)
                else:
                    used = 1.0
            out[j] = nom * min(max(used, self._lo), self._hi)
        return out

    def test_variance(self, confidence: float = 0.95) -> Array:
        """The variance a fault test should judge each channel's innovations against. [unit^2]

        Never below the nominal (a quieter meter does not make the test
        touchier than it was tuned) and never above ``sigma_ratio_max`` times
        the nominal sigma, squared (a meter noisier than that is a fault in
        itself). Once warmed up: the estimate. Before: the upper
        ``confidence`` bound of the variance from the samples so far (their
        spread about their own mean, so a bias still shows as a fault), so
        that a meter noisier than its datasheet does not raise a false alarm
        in the minutes the estimate needs; with fewer than 6 samples (where
        the bound is not worth its name) the upper limit.
        """
        out = np.empty_like(self.nominal)
        for j, n in enumerate(self._n):
            if n >= self.warmup:
                v = float(self.estimate[j])
            elif n >= 6:
                # n * var is the sum of squares about the mean: chi-square with n - 1 dof times sigma^2.
                v = n * float(self._var[j]) / chi2_quantile(1.0 - confidence, n - 1) - float(self._prior[j])
            else:
                v = math.inf
            out[j] = min(max(v, self.nominal[j]), self.nominal[j] * self._hi)
        return out

    def reset(self) -> None:
        self._n[:] = 0
        self._mean[:] = 0.0
        self._var = self.nominal.copy()
        self._prior[:] = 0.0
        self.estimate = self.nominal.copy()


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


class WaveKalman:
    """Kalman filter on the wave model's state (plus measurement biases), sparse time update.

    z = [x (wave model: node pressures, node flows, g_d), b (one bias per pressure channel)],
    z(k+1) = F z + G_old dn_old + G_new dn_new + w, y = C z + v. Internally the
    node pressures are carried in bar (the covariance then spans a few decades,
    not twenty); ``x`` is in the model's units. The measurement update takes
    any subset of the outputs (a channel the validation flagged is left out)
    and keeps the covariance in Joseph form.
    """

    def __init__(self, model: WaveModel, C: NDArray[np.float64], R: NDArray[np.float64], Q_diag: NDArray[np.float64], z0: NDArray[np.float64], P0: NDArray[np.float64]):
        self.model = model
        ns, n = model.n_states, model.n_nodes
        self.n_bias = C.shape[0] - 1
        nz = ns + self.n_bias
        self.n = nz
        d = np.ones(nz)
        d[:n] = BAR  # node pressures in bar inside the filter
        self._d = d
        F = np.eye(nz)
        F[:ns, :ns] = model.F
        Fs = F * (1.0 / d)[:, None] * d[None, :]
        self.F = sparse.csr_matrix(np.where(np.abs(Fs) > 1e-15, Fs, 0.0))
        self.G_old = np.zeros((nz, model.n_inputs))
        self.G_new = np.zeros((nz, model.n_inputs))
        self.G_old[:ns] = model.G_old
        self.G_new[:ns] = model.G_new
        self.G_old /= d[:, None]
        self.G_new /= d[:, None]
        self.C = np.asarray(C, dtype=float) * d[None, :]
        self.R = np.asarray(R, dtype=float)
        self.Q_diag = np.asarray(Q_diag, dtype=float) / d**2
        self.z = np.asarray(z0, dtype=float) / d
        self.P = np.asarray(P0, dtype=float) / np.outer(d, d)

    @property
    def x(self) -> NDArray[np.float64]:
        """Wave-model state in the model's units (pressures in Pa)."""
        return (self.z * self._d)[: self.model.n_states]

    def set_x(self, x: NDArray[np.float64]) -> None:
        ns = self.model.n_states
        self.z[:ns] = np.asarray(x, dtype=float) / self._d[:ns]

    def reset_bias(self, j: int, y_j: float, variance: float) -> None:
        """Bias of pressure channel ``j`` set so that the channel matches ``y_j`` now, uncorrelated, with ``variance``."""
        i = self.model.n_states + j
        row = self.C[1 + j].copy()
        row[i] = 0.0
        self.z[i] = y_j - float(row @ self.z)
        self.P[i, :] = 0.0
        self.P[:, i] = 0.0
        self.P[i, i] = variance

    def reopen_g(self, variance: float, age_cycles: int) -> None:
        """Add ``variance`` (Pa/m)^2 along the state a g_d step ``age_cycles`` old has produced by now."""
        m = self.model
        ns = m.n_states
        w = np.zeros(self.n)
        w[ns - 1] = 1.0
        f = np.zeros(self.n)
        f[: ns - 1] = m.F[: ns - 1, ns - 1] / self._d[: ns - 1]  # one cycle of a unit g_d, scaled units
        acc = np.zeros(self.n)
        for _ in range(int(age_cycles)):
            acc = self.F @ acc + f
        w += acc
        self.P = self.P + variance * np.outer(w, w)

    def predict(self, dn_old: NDArray[np.float64], dn_new: NDArray[np.float64]) -> None:
        self.z = self.F @ self.z + self.G_old @ dn_old + self.G_new @ dn_new
        FP = self.F @ self.P
        self.P = (self.F @ FP.T).T
        self.P = 0.5 * (self.P + self.P.T)
        self.P[np.diag_indices_from(self.P)] += self.Q_diag

    def innovation(self, y: NDArray[np.float64], use: NDArray[np.bool_]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        C = self.C[use]
        e = np.asarray(y, dtype=float)[use] - C @ self.z
        S = C @ self.P @ C.T + np.diag(self.R[use])
        return e, S

    def update(self, y: NDArray[np.float64], use: NDArray[np.bool_]) -> float:
        """Measurement update with the outputs selected by the boolean mask ``use``.

        Returns the update of g_d normalised by its standard deviation under
        the model (k_g e / sqrt(k_g S k_g^T), N(0, 1) while nothing changes):
        every channel's evidence for a friction change, combined as the
        filter weighs it, for the jump test.
        """
        if not np.any(use):
            return 0.0
        C = self.C[use]
        e, S = self.innovation(y, use)
        PC = self.P @ C.T
        K = np.linalg.solve(S, PC.T).T
        kg = K[self.model.n_states - 1]
        sd = math.sqrt(max(float(kg @ S @ kg), 1e-300))
        self.z = self.z + K @ e
        A = self.P - K @ (C @ self.P)
        self.P = A - (A @ C.T) @ K.T + K @ np.diag(self.R[use]) @ K.T
        self.P = 0.5 * (self.P + self.P.T)
        return float(kg @ e) / sd
