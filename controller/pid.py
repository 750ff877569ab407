"""The honest baseline: a discrete PI(D) on flow with anti-windup, tuned by SIMC.

The PID's output is a flow demand; the load-split map turns it into the two
station speeds, so it obeys the same split rule, speed range and rate limits
as every other controller. Tuning (SIMC, Skogestad 2003) uses the
first-order approximation of the model at the operating point: the static
map makes the gain from demand to flow ~1, and the time constant is the
exact linearisation of (12) along the split direction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from controller.base import ControlOutput, ProcessValues
from controller.safety import SpeedLimits, clamp_speeds
from controller.settings import PidSettings
from controller.split import SplitMap
from oilpipe.hydraulics.line import driving_pressure_pa

__all__ = ["PidTuning", "simc_tuning", "PidController"]


@dataclass(frozen=True)
class PidTuning:
    kc: float
    """Proportional gain, flow demand per flow error. [-]"""
    ti_s: float
    td_s: float
    tracking_time_s: float
    plant_time_constant_s: float
    plant_gain: float


def plant_first_order(split: SplitMap, flow_m3_s: float, dq: float = 1e-3) -> tuple[float, float]:
    """Gain (flow per flow demand) and time constant of the design model at a flow. [-], [s]"""
    line = split.line
    nu = split.viscosity_m2_s
    speeds = split.speeds(flow_m3_s)
    # Restoring slope of (12) at fixed speeds, and the driving pressure gained per unit demand.
    d_dq = (driving_pressure_pa(line, flow_m3_s + dq, speeds, nu) - driving_pressure_pa(line, flow_m3_s - dq, speeds, nu)) / (2 * dq)
    up, dn = split.speeds(flow_m3_s + dq), split.speeds(flow_m3_s - dq)
    d_du = (driving_pressure_pa(line, flow_m3_s, up, nu) - driving_pressure_pa(line, flow_m3_s, dn, nu)) / (2 * dq)
    tau = line.pipeline.inertance_pa_s2_m3 / -d_dq
    return d_du / -d_dq, tau


def simc_tuning(split: SplitMap, flow_m3_s: float, settings: PidSettings) -> PidTuning:
    gain, tau = plant_first_order(split, flow_m3_s)
    tc = settings.closed_loop_time_constant_s if settings.closed_loop_time_constant_s is not None else tau
    theta = settings.dead_time_s
    kc = settings.kc if settings.kc is not None else tau / (gain * (tc + theta))
    ti = settings.ti_s if settings.ti_s is not None else min(tau, 4.0 * (tc + theta))
    tt = settings.tracking_time_s if settings.tracking_time_s is not None else ti
    return PidTuning(kc=kc, ti_s=ti, td_s=settings.td_s, tracking_time_s=tt, plant_time_constant_s=tau, plant_gain=gain)


class PidController:
    """PI(D) flow controller implementing ``OperatingController``."""

    name = "pid"

    def __init__(self, split: SplitMap, settings: PidSettings, limits: SpeedLimits, setpoint_m3_s: float):
        self.split = split
        self.settings = settings
        self.limits = limits
        self.cycle_s = limits.cycle_s
        self.tuning = simc_tuning(split, split.clip(setpoint_m3_s), settings)
        self._integral = 0.0
        self._filtered: float | None = None
        self._last_filtered: float | None = None

    def _filter(self, flow: float) -> float:
        if self._filtered is None:
            self._filtered = flow
        alpha = self.cycle_s / (self.settings.derivative_filter_s + self.cycle_s)
        self._last_filtered = self._filtered
        self._filtered += alpha * (flow - self._filtered)
        return self._filtered

    def _demand(self, pv: ProcessValues, setpoint: float) -> tuple[float, float]:
        t = self.tuning
        error = setpoint - pv.flow_m3_s
        filtered = self._filter(pv.flow_m3_s)
        deriv = 0.0
        if t.td_s > 0.0 and self._last_filtered is not None:
            deriv = -t.kc * t.td_s * (filtered - self._last_filtered) / self.cycle_s
        return setpoint + t.kc * error + self._integral + deriv, error

    def step(self, pv: ProcessValues, setpoint_m3_s: float, applied: tuple[float, float]) -> ControlOutput:
        t = self.tuning
        if not pv.flow_ok:
            # No credible flow: hold the applied speeds and the integrator as they are.
            return ControlOutput(speeds=applied, status="flow_bad", diagnostics={"pid_demand_m3_s": math.nan})
        demand, error = self._demand(pv, setpoint_m3_s)
        clipped = self.split.clip(demand)
        speeds = clamp_speeds(self.split.speeds(clipped), applied, self.limits)
        # Back-calculation: the integrator is pulled toward what was actually applied.
        applied_demand = clipped
        if speeds != self.split.speeds(clipped):
            applied_demand = self.split.flow_for_speeds(speeds)
        self._integral += t.kc * self.cycle_s / t.ti_s * error
        self._integral += self.cycle_s / t.tracking_time_s * (applied_demand - demand)
        return ControlOutput(speeds=speeds, status="ok", diagnostics={"pid_demand_m3_s": demand})

    def track(self, pv: ProcessValues, setpoint_m3_s: float, applied: tuple[float, float]) -> None:
        """Set the integrator so that the next output equals what is applied now (bumpless)."""
        if not pv.flow_ok:
            return
        filtered = self._filter(pv.flow_m3_s)
        del filtered
        applied_demand = self.split.flow_for_speeds(applied) if all(s > 0 for s in applied) else pv.flow_m3_s
        self._integral = applied_demand - setpoint_m3_s - self.tuning.kc * (setpoint_m3_s - pv.flow_m3_s)
