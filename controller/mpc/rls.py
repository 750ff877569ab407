"""Recursive least squares with forgetting, (28)-(29), guarded for closed-loop use.

Closed-loop data in a quasi-steady regime carry almost no information on
the dynamics, and plain RLS with forgetting then winds its covariance up
(P grows by 1/lambda_f each step) until one noisy sample throws the
estimate away. The guards, each in the study or standard practice:

- update only with excitation, |phi| above a threshold (the study's
  |dQ_hat(k-1)| > 4e-3 m^3/s);
- the covariance trace is kept between a floor (so the estimator can still
  track a change) and a ceiling (against wind-up);
- a candidate parameter outside the plausible range, or one that moves
  further in one step than is credible, is rejected and the last good
  parameter and covariance are restored.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["RlsUpdate", "RecursiveLeastSquares"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class RlsUpdate:
    """Outcome of one RLS step."""

    updated: bool
    reason: str
    """``updated``, ``no_excitation``, ``frozen``, ``out_of_range``, ``step_too_large`` or ``not_finite``."""
    theta: Array
    residual: float
    """y - phi^T theta before the update. [unit of y]"""
    covariance_trace: float


class RecursiveLeastSquares:
    """y(k) = phi(k)^T theta + e(k), theta estimated with exponential forgetting.

    Parameters
    ----------
    theta0 : array_like
        Initial parameters.
    P0 : float
        Initial covariance, P0 * I. [1/unit(phi)^2]
    forgetting : float
        lambda_f in (29); 0.995 is a memory of about 200 samples. [-]
    excitation_threshold : float
        Update only when |phi| (Euclidean norm) exceeds this. [unit of phi]
    trace_min, trace_max : float
        Bounds of trace(P). [1/unit(phi)^2]
    theta_min, theta_max : array_like
        Plausible range of each parameter.
    max_step : float
        Largest accepted change of any parameter in one update.
    """

    def __init__(self, theta0: ArrayLike, P0: float, forgetting: float, excitation_threshold: float,
                 trace_min: float, trace_max: float, theta_min: ArrayLike, theta_max: ArrayLike,
                 max_step: float = np.inf):
        self.theta = np.atleast_1d(np.asarray(theta0, dtype=float)).copy()
        n = self.theta.size
        self.P = float(P0) * np.eye(n)
        self.forgetting = float(forgetting)
        self.excitation_threshold = float(excitation_threshold)
        self.trace_min = float(trace_min)
        self.trace_max = float(trace_max)
        self.theta_min = np.broadcast_to(np.asarray(theta_min, dtype=float), (n,)).copy()
        self.theta_max = np.broadcast_to(np.asarray(theta_max, dtype=float), (n,)).copy()
        self.max_step = float(max_step)
        self._good = (self.theta.copy(), self.P.copy())

    @property
    def last_good(self) -> Array:
        return self._good[0].copy()

    def reset(self, theta0: ArrayLike, P0: float | None = None, theta_min: ArrayLike | None = None,
              theta_max: ArrayLike | None = None) -> None:
        """Start again from a new prior (a new operating point)."""
        self.theta = np.atleast_1d(np.asarray(theta0, dtype=float)).copy()
        if P0 is not None:
            self.P = float(P0) * np.eye(self.theta.size)
        if theta_min is not None:
            self.theta_min = np.broadcast_to(np.asarray(theta_min, dtype=float), self.theta.shape).copy()
        if theta_max is not None:
            self.theta_max = np.broadcast_to(np.asarray(theta_max, dtype=float), self.theta.shape).copy()
        self.theta = np.clip(self.theta, self.theta_min, self.theta_max)
        self._good = (self.theta.copy(), self.P.copy())

    def roll_back(self) -> None:
        """Restore the last good parameter and covariance."""
        self.theta, self.P = self._good[0].copy(), self._good[1].copy()

    def update(self, phi: ArrayLike, y: float, learn: bool = True, noise_floor: float = 0.0) -> RlsUpdate:
        """One step of (28)-(29); ``learn=False`` freezes the estimate (bad or faulted data).

        ``noise_floor`` raises the excitation threshold for this step: a
        regressor that is itself an estimate moves with the measurement noise,
        and learning from those moves biases the estimate (errors in
        variables), so only excursions clearly above the estimate's own
        uncertainty count as excitation. [unit of phi]
        """
        phi = np.atleast_1d(np.asarray(phi, dtype=float))
        residual = float(y - phi @ self.theta)
        tr = float(np.trace(self.P))
        if not learn:
            return RlsUpdate(False, "frozen", self.theta.copy(), residual, tr)
        if not (np.all(np.isfinite(phi)) and np.isfinite(y)):
            return RlsUpdate(False, "not_finite", self.theta.copy(), residual, tr)
        if float(np.linalg.norm(phi)) <= max(self.excitation_threshold, noise_floor):
            return RlsUpdate(False, "no_excitation", self.theta.copy(), residual, tr)
        Pphi = self.P @ phi
        denom = self.forgetting + float(phi @ Pphi)
        L = Pphi / denom
        theta = self.theta + L * residual
        P = (self.P - np.outer(L, Pphi)) / self.forgetting
        P = 0.5 * (P + P.T)
        tr_new = float(np.trace(P))
        # Trace bounds: scale the whole matrix, which keeps its shape (the directions it has learned).
        if tr_new > self.trace_max:
            P *= self.trace_max / tr_new
        elif tr_new < self.trace_min:
            P *= self.trace_min / tr_new
        if not np.all(np.isfinite(theta)):
            self.roll_back()
            return RlsUpdate(False, "not_finite", self.theta.copy(), residual, float(np.trace(self.P)))
        if np.any(theta < self.theta_min) or np.any(theta > self.theta_max):
            self.roll_back()
            return RlsUpdate(False, "out_of_range", self.theta.copy(), residual, float(np.trace(self.P)))
        if np.any(np.abs(theta - self.theta) > self.max_step):
            self.roll_back()
            return RlsUpdate(False, "step_too_large", self.theta.copy(), residual, float(np.trace(self.P)))
        self.theta, self.P = theta, P
        self._good = (theta.copy(), P.copy())
        return RlsUpdate(True, "updated", theta.copy(), residual, float(np.trace(P)))
