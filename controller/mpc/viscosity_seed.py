"""The oil's viscosity at a cold start, from the steady balance of the measured flow and the speeds.

A controller that starts without a saved state knows the oil only by its
datasheet value. Its own estimate (the balance of the filter's steady flow,
low-passed) cannot do better at first: the disturbance state has not learned
the offset that the wrong viscosity leaves yet, so the balance returns the
datasheet's viscosity, and the estimate takes minutes to leave it. Meanwhile the
design model's gain and its reference split are those of another oil (a take-over
at 4.9e-6 m^2/s with the datasheet's 4.0e-6: the estimate reached the oil's
after three minutes, and the flow sat 1 l/s under the setpoint all that time).

The line's steady balance of the measured flow says it at once: the friction
loss at that flow is the pumps' rise less the static back-pressure. One sample
of a noisy meter is not enough (at 2 % flow noise the balance's viscosity is
off by about 15 %), so ``ViscositySeed`` averages a window of samples taken
while the speeds stand still and the flow does not trend, and gives the
balance at their mean. It gives up after ``max_samples`` (by default the
one window of the controller's settling hold, where the speeds stand still by
construction); the low-pass learns the oil from then on.

What it cannot see: a flow still settling from a speed change made just
before the window (the line's time constant is longer than the window, and a
slow approach hides in the noise of a short one). The viscosity it then gives
is off by about as much as a wrong datasheet's, and the low-pass corrects it
the same way; it is not a safety input (the safety layer and the station
PLCs hold the limits on measurements).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence

import numpy as np

from controller.mpc.design_model import viscosity_from_balance
from oilline.hydraulics.line import Line

__all__ = ["ViscositySeed"]


class ViscositySeed:
    """Collects steady samples after a cold start and returns the balance viscosity of their mean, once.

    Parameters
    ----------
    line : Line
        The line's hydraulics (pump curves, geometry, static back-pressure).
    samples : int
        Window of steady samples averaged. [-]
    max_samples : int
        Samples offered before it gives up. [-]
    speed_tolerance : float
        Largest spread of any station's speed over the window. [-]
    acceleration_max_m3_s2 : float
        Largest least-squares trend of the flow over the window. [m^3/s^2]
    plausible : (float, float)
        Viscosities outside this range are not taken. [m^2/s]
    """

    def __init__(self, line: Line, samples: int, max_samples: int, speed_tolerance: float,
                 acceleration_max_m3_s2: float, plausible: tuple[float, float]):
        self.line = line
        self.samples = int(samples)
        self.max_samples = int(max_samples)
        self.speed_tolerance = float(speed_tolerance)
        self.acceleration_max = float(acceleration_max_m3_s2)
        self.plausible = plausible
        self._window: deque[tuple[float, float, tuple[float, ...]]] = deque(maxlen=max(self.samples, 1))
        self._offered = 0
        self.done = self.samples <= 0
        """True once it has given a viscosity or given up: it is not offered samples again."""
        self.mean_flow_m3_s = math.nan
        """The mean measured flow of the window that gave the viscosity. [m^3/s]"""
        self.mean_speeds: tuple[float, ...] = ()
        """The mean speeds of that window. [-]"""

    def push(self, t_s: float, flow_m3_s: float, speeds: Sequence[float]) -> float | None:
        """One sample (its time, the measured flow, the speeds); the viscosity when the window is steady, else
        None."""
        if self.done:
            return None
        self._offered += 1
        self._window.append((float(t_s), float(flow_m3_s), tuple(float(s) for s in speeds)))
        nu = self._balance() if len(self._window) == self.samples else None
        if nu is not None or self._offered >= self.max_samples:
            self.done = True
        return nu

    def _balance(self) -> float | None:
        t = np.array([s[0] for s in self._window])
        flows = np.array([s[1] for s in self._window])
        speeds = np.array([s[2] for s in self._window])
        if float(np.max(np.ptp(speeds, axis=0))) > self.speed_tolerance:
            return None
        # The samples' own times: a gated or missing sample leaves a gap, not a shorter window.
        tc = t - t.mean()
        sxx = float(np.sum(tc * tc))
        if len(flows) < 3 or sxx <= 0.0:
            return None
        slope = float(np.sum(tc * (flows - flows.mean())) / sxx)
        residual = flows - flows.mean() - slope * tc
        # A trend counts only where the noise cannot explain it (three standard errors of the slope).
        se = math.sqrt(float(np.sum(residual * residual)) / (len(flows) - 2) / sxx)
        if abs(slope) > self.acceleration_max + 3.0 * se:
            return None
        mean_flow = float(np.mean(flows))
        mean_speeds = tuple(float(v) for v in np.mean(speeds, axis=0))
        nu = viscosity_from_balance(self.line, mean_flow, mean_speeds)
        if nu is None or not math.isfinite(nu) or not (self.plausible[0] <= nu <= self.plausible[1]):
            return None
        self.mean_flow_m3_s, self.mean_speeds = mean_flow, mean_speeds
        return nu
