"""The last word before a speed reaches a pump: range, rate and pressure-rate clamps.

Applied after every computation, whatever the optimiser or the PID said.
The pressure-rate guard uses the pump curve only (config knowledge, not plant
state): a speed step dn at speed n moves the station's pressure rise by about
2 rho g a0 n dn at once, and half of the total rise change reaches NPS-2's
discharge through the column's inertia; the step is scaled down so that no
discharge pressure moves faster than the limit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from oilline.config import G_M_S2, PlantConfig
from oilline.hydraulics.pump import speed_for_pressure_rise

__all__ = ["SpeedLimits", "clamp_speeds", "is_finite_speeds"]


class SpeedLimits:
    """Speed, speed-rate and pressure-rate limits of the stations, from the plant config."""

    def __init__(
        self, config: PlantConfig, cycle_s: float, pressure_rate_share: float = 0.8, pressure_margin_bar: float = 0.3
    ):
        st = config.pipeline.stations
        self._curves = tuple(s.pump for s in st)
        self._rho = config.pipeline.density_kg_m3
        lim = config.limits
        self._rise_max_bar = lim.station_dp_max_mpa * 10.0 - pressure_margin_bar
        self._discharge_max_bar = lim.pressure_max_bar - pressure_margin_bar
        self.speed_min = tuple(s.speed_min for s in st)
        self.speed_max = tuple(s.speed_max for s in st)
        self.rate_per_cycle = config.limits.speed_rate_max_per_cycle
        self.cycle_s = cycle_s
        rho_g = config.pipeline.density_kg_m3 * G_M_S2
        self._rise_gain_bar = tuple(2.0 * rho_g * s.pump.a0_m / 1e5 for s in st)
        # Fraction of the line between each station's discharge and the tank farm: the share of a
        # change in total rise that appears at that discharge through the column's inertia.
        length = config.pipeline.length_km
        self._downstream_share = tuple((length - s.position_km) / length for s in st)
        self.max_dp_per_cycle_bar = config.limits.pressure_rate_max_bar_s * cycle_s * pressure_rate_share

    def pressure_ceilings(self, flow_m3_s: float, suction_bar: Sequence[float]) -> list[float]:
        """Highest speed of each station that keeps its dP and discharge inside the limits now. [-]

        A discharge-pressure override, as station controllers have: at the
        measured flow and suction, the pump curve gives the speed at which the
        station would reach its dP or P_max limit (less a margin).
        """
        out = []
        for curve, suction in zip(self._curves, suction_bar, strict=True):
            rise_bar = min(self._rise_max_bar, self._discharge_max_bar - suction)
            out.append(speed_for_pressure_rise(max(rise_bar, 0.0) * 1e5, max(flow_m3_s, 0.0), curve, self._rho))
        return out

    def discharge_steps_bar(self, speeds: Sequence[float], steps: Sequence[float]) -> list[float]:
        """Immediate discharge-pressure change of each station for speed steps. [bar]"""
        rises = [g * n * dn for g, n, dn in zip(self._rise_gain_bar, speeds, steps, strict=True)]
        total = sum(rises)
        out = []
        for k, share in enumerate(self._downstream_share):
            # Discharge k = inlet + rises up to k - the inertial share of the line upstream of k.
            out.append(sum(rises[: k + 1]) - (1.0 - share) * total)
        return out


def is_finite_speeds(speeds: Sequence[float]) -> bool:
    return all(isinstance(v, int | float) and math.isfinite(v) for v in speeds)


def clamp_speeds(
    proposed: Sequence[float],
    previous: Sequence[float],
    limits: SpeedLimits,
    running: Sequence[bool] | None = None,
    allow_below_min: bool = False,
    flow_m3_s: float | None = None,
    suction_bar: Sequence[float] | None = None,
) -> tuple[float, ...]:
    """Speeds that respect every limit, as close to ``proposed`` as the limits allow.

    A non-finite proposal is replaced by the previous speed. A station that is
    not running gets 0 (``running`` None: every station runs). ``allow_below_min`` lets start-up and stop ramps pass
    through the range below the running minimum. With the measured flow and
    suction pressures, the pressure override caps each speed at its dP and
    P_max ceiling (it may only lower a speed, never raise one).
    """
    if running is None:
        running = (True,) * len(proposed)
    ceilings = list(limits.speed_max)
    if flow_m3_s is not None and suction_bar is not None and math.isfinite(flow_m3_s):
        if all(math.isfinite(v) for v in suction_bar):
            ceilings = [min(c, p) for c, p in zip(ceilings, limits.pressure_ceilings(flow_m3_s, suction_bar), strict=True)]
    proposed = [min(float(p), c) if math.isfinite(float(p)) else float(p) for p, c in zip(proposed, ceilings, strict=True)]
    out = []
    for k, (p, prev) in enumerate(zip(proposed, previous, strict=True)):
        if not running[k]:
            out.append(0.0)
            continue
        v = float(p) if math.isfinite(float(p)) else float(prev)
        lo = 0.0 if allow_below_min else limits.speed_min[k]
        v = min(max(v, lo), limits.speed_max[k])
        step = v - prev
        step = max(-limits.rate_per_cycle, min(limits.rate_per_cycle, step))
        out.append(prev + step)
    # Pressure-rate guard: scale the whole step vector so the fastest discharge stays inside the limit.
    steps = [o - p for o, p in zip(out, previous, strict=True)]
    dp = limits.discharge_steps_bar(previous, steps)
    worst = max((abs(d) for d in dp), default=0.0)
    if worst > limits.max_dp_per_cycle_bar:
        scale = limits.max_dp_per_cycle_bar / worst
        out = [p + s * scale if running[k] else 0.0 for k, (p, s) in enumerate(zip(previous, steps, strict=True))]
    # The range clamp is the last operation, so nothing after it can leave the range.
    final = []
    for k, v in enumerate(out):
        if not running[k]:
            final.append(0.0)
            continue
        lo = 0.0 if allow_below_min else limits.speed_min[k]
        final.append(min(max(v, lo), limits.speed_max[k]))
    return tuple(final)
