"""A flow trim on the stations that run through a line-up change.

A change follows its plan (every station's rise moving linearly between two
steady points, ``controller.lineup_plan``), and the plan is only as good as
the model at the viscosity the controller believes: after a jump of the oil
the estimate lags, and a station that starts cannot deliver its planned rise
before its speed has ramped up through the rate limit. Open loop, the flow
left the +-2 % band for a minute in such changes (campaign seed 3, run 193:
15 l/s). The trim is a PI on the flow error to the plan's flow, acting on the
stations that run before and after the change through the model's local
sensitivity of the flow to their speeds; it starts at zero with every change,
and whatever it asks is clamped afterwards like every command.
"""

from __future__ import annotations

from collections.abc import Sequence

from oilline.hydraulics.line import Line
from oilline.hydraulics.steady import steady_flow

__all__ = ["ChangeTrim"]

SPEED_STEP = 1e-3
"""Speed step of the finite difference of the flow's sensitivity. [-]"""


class ChangeTrim:
    """PI on (plan flow - measured flow) added to the staying stations' planned speeds."""

    def __init__(self, cycle_s: float, kc: float, ti_s: float, filter_s: float, max_speed_trim: float = 0.08):
        self.cycle_s = cycle_s
        self.kc = kc
        self.ti_s = ti_s
        self.filter_s = filter_s
        self.max_speed_trim = max_speed_trim
        self.reset()

    def reset(self) -> None:
        self._integral_m3_s = 0.0
        self._error_m3_s: float | None = None
        self.flow_trim_m3_s = 0.0

    def retune(self, kc: float, ti_s: float) -> None:
        self.kc, self.ti_s = kc, ti_s

    def step(self, planned: Sequence[float], plan_flow_m3_s: float, flow_m3_s: float | None,
             staying: Sequence[int], line: Line, viscosity_m2_s: float) -> tuple[float, ...]:
        """The planned speeds with the trim on the ``staying`` stations; ``flow_m3_s`` None: a bad meter, the
        trim holds what it has."""
        speeds = [float(v) for v in planned]
        if not staying:
            return tuple(speeds)
        if flow_m3_s is not None:
            error = plan_flow_m3_s - flow_m3_s
            # The meter's noise low-passed before the proportional part; the integral sees it averaged anyway.
            alpha = self.cycle_s / (self.filter_s + self.cycle_s)
            self._error_m3_s = error if self._error_m3_s is None else self._error_m3_s + alpha * (error - self._error_m3_s)
            self._integral_m3_s += self.cycle_s / self.ti_s * self.kc * error
        filtered = self._error_m3_s or 0.0
        self.flow_trim_m3_s = self.kc * filtered + self._integral_m3_s
        # The flow one unit of speed on every staying station gives, from the model at the planned speeds.
        up, down = list(speeds), list(speeds)
        for k in staying:
            up[k] += SPEED_STEP
            down[k] -= SPEED_STEP
        gain = (steady_flow(line, up, viscosity_m2_s) - steady_flow(line, down, viscosity_m2_s)) / (2 * SPEED_STEP)
        if not gain > 1e-6:
            return tuple(speeds)
        dn = min(max(self.flow_trim_m3_s / gain, -self.max_speed_trim), self.max_speed_trim)
        if dn != self.flow_trim_m3_s / gain:
            # Anti-windup: the integral keeps what the bounded trim delivers.
            self._integral_m3_s = dn * gain - self.kc * filtered
        for k in staying:
            speeds[k] += dn
        return tuple(speeds)
