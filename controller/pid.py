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
from oilline.hydraulics.line import driving_pressure_pa

__all__ = ["PidTuning", "simc_tuning", "PidController", "TRACKING_FILTER_S"]

UNREACHABLE_TOLERANCE_M3_S = 1e-3
UNREACHABLE_CYCLES = 3
SATURATION_FILTER_S = 30.0
SATURATED_CYCLES = 30
"""The demand held at the map's edge this long, the flow still short of the setpoint: unreachable on this map
(longer than any setpoint step's transient). [cycles]"""
TRACKING_FILTER_S = 20.0
"""Low-pass of the flow the integrator is set from while another controller is in command. [s]"""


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

    @property
    def estimator_fault(self) -> bool:
        """The PID has no estimator test of its own."""
        return False

    def __init__(self, split: SplitMap, settings: PidSettings, limits: SpeedLimits, setpoint_m3_s: float):
        self.split = split
        self.settings = settings
        self.limits = limits
        self.cycle_s = limits.cycle_s
        self.tuning = simc_tuning(split, split.clip(setpoint_m3_s), settings)
        self._unreachable = False
        self._unreachable_count = 0
        self._saturated_cycles = 0
        self._excess = 0.0
        self._short = 0.0
        self._integral = 0.0
        self._filtered: float | None = None
        self._last_filtered: float | None = None
        self._tracked: float | None = None
        """The flow low-passed over TRACKING_FILTER_S: what a take-over starts from, not one noisy sample."""
        self._tracked_samples = 0

    def _filter(self, flow: float) -> float:
        if self._filtered is None:
            self._filtered = flow
        alpha = self.cycle_s / (self.settings.derivative_filter_s + self.cycle_s)
        self._last_filtered = self._filtered
        self._filtered += alpha * (flow - self._filtered)
        # The first samples averaged, then the low-pass: a filter started at one sample would keep that
        # sample's noise for tens of seconds.
        self._tracked_samples += 1
        beta = max(self.cycle_s / (TRACKING_FILTER_S + self.cycle_s), 1.0 / self._tracked_samples)
        self._tracked = flow if self._tracked is None else self._tracked + beta * (flow - self._tracked)
        return self._filtered

    @property
    def flow_estimate_m3_s(self) -> float | None:
        """The meter low-passed over ``TRACKING_FILTER_S`` (its first samples averaged), None before a sample:
        what a plan starts from, not one noisy sample."""
        return self._tracked

    @property
    def settling(self) -> bool:
        """Fewer than ``settle_samples`` flows averaged since the PID was made: it has never followed the line
        (a take-over of a running line, a warm restart), and one noisy sample must not set its integrator (at
        0.011 m3/s of meter noise that moved the flow 15 l/s, outside the band, for a minute)."""
        return self._tracked_samples < self.settings.settle_samples

    def _demand(self, pv: ProcessValues, setpoint: float) -> tuple[float, ...]:
        t = self.tuning
        error = setpoint - pv.flow_m3_s
        filtered = self._filter(pv.flow_m3_s)
        deriv = 0.0
        if t.td_s > 0.0 and self._last_filtered is not None:
            deriv = -t.kc * t.td_s * (filtered - self._last_filtered) / self.cycle_s
        return setpoint + t.kc * error + self._integral + deriv, error

    def step(self, pv: ProcessValues, setpoint_m3_s: float, applied: tuple[float, ...]) -> ControlOutput:
        t = self.tuning
        if not pv.flow_ok:
            # No credible flow: hold the applied speeds and the integrator as they are.
            return ControlOutput(speeds=applied, status="flow_bad", diagnostics={"pid_demand_m3_s": math.nan})
        if self.settling:
            # Hold what is applied and follow the flow until the average is worth an integrator.
            self.track(pv, setpoint_m3_s, applied)
            speeds = clamp_speeds(applied, applied, self.limits, running=pv.running)
            return ControlOutput(speeds=speeds, status="ok", diagnostics={
                "pid_demand_m3_s": math.nan, "pid_settling": True, "setpoint_unreachable": self._unreachable,
                "target_flow_m3_s": self.split.clip(setpoint_m3_s)})
        demand, error = self._demand(pv, setpoint_m3_s)
        clipped = self.split.clip(demand)
        target = self.split.speeds(clipped)
        speeds = clamp_speeds(target, applied, self.limits, running=pv.running)
        # Back-calculation: the integrator is pulled toward what was actually applied.
        applied_demand = clipped
        if speeds != target:
            applied_demand = self.split.flow_for_speeds(speeds)
        self._integral += t.kc * self.cycle_s / t.ti_s * error
        self._integral += self.cycle_s / t.tracking_time_s * (applied_demand - demand)
        # Averaged over about 30 s: the meter's noise moves both the demand and the error every cycle.
        g = self.cycle_s / (SATURATION_FILTER_S + self.cycle_s)
        self._excess += g * ((demand - clipped) - self._excess)
        self._short += g * (error - self._short)
        tol = UNREACHABLE_TOLERANCE_M3_S
        saturated = (self._excess > tol and self._short > tol) or (self._excess < -tol and self._short < -tol)
        self._saturated_cycles = self._saturated_cycles + 1 if saturated else 0
        unreachable = self._reachability(setpoint_m3_s)
        diag: dict[str, float | str | bool] = {"pid_demand_m3_s": demand, "setpoint_unreachable": unreachable,
                "target_flow_m3_s": self.split.clip(setpoint_m3_s)}
        return ControlOutput(speeds=speeds, status="setpoint_unreachable" if unreachable else "ok", diagnostics=diag)

    @staticmethod
    def _maps_running(demand_map, applied) -> bool:
        """Every station the map drives turns: its demand for these speeds means something."""
        stations = getattr(demand_map, "lineup", range(len(applied)))
        return all(applied[k] > 0.0 for k in stations)

    def _reachability(self, setpoint_m3_s: float) -> bool:
        """The setpoint outside the map's feasible range, or the demand held at the map's edge for
        ``SATURATED_CYCLES`` with the flow short of it (the map's viscosity is not the oil's), with the MPC's
        hysteresis (3 cycles either way)."""
        short = (abs(self.split.clip(setpoint_m3_s) - setpoint_m3_s) > UNREACHABLE_TOLERANCE_M3_S
                 or self._saturated_cycles >= SATURATED_CYCLES)
        if short != self._unreachable:
            self._unreachable_count += 1
            if self._unreachable_count >= UNREACHABLE_CYCLES:
                self._unreachable, self._unreachable_count = short, 0
        else:
            self._unreachable_count = 0
        return self._unreachable

    def set_map(self, demand_map, setpoint_m3_s: float, applied: tuple[float, ...] | None = None) -> None:
        """Run on another map (another line-up, or the same at another viscosity), and the SIMC tuning on it.

        With ``applied``, the integrator is shifted by the difference of the two
        maps' demands for the applied speeds: the next output continues from
        them, as if the map had never changed (bumpless).
        """
        if applied is not None and self._maps_running(self.split, applied) and self._maps_running(demand_map, applied):
            self._integral += demand_map.flow_for_speeds(applied) - self.split.flow_for_speeds(applied)
        self.split = demand_map
        lo, hi = demand_map.flow_min_m3_s, demand_map.flow_max_m3_s
        inside = min(max(setpoint_m3_s, lo + 0.1 * (hi - lo)), hi - 0.1 * (hi - lo))  # the slope needs room
        self.tuning = simc_tuning(demand_map, inside, self.settings)

    def track(self, pv: ProcessValues, setpoint_m3_s: float, applied: tuple[float, ...]) -> None:
        """Set the integrator so that the next output equals what is applied now (bumpless).

        The integrator is set from the flow low-passed over ``TRACKING_FILTER_S``,
        not from this cycle's sample: a take-over must not pass one sample's
        noise to the pumps as a step.
        """
        if not pv.flow_ok:
            return
        self._filter(pv.flow_m3_s)
        flow = self._tracked if self._tracked is not None else pv.flow_m3_s
        applied_demand = self.split.flow_for_speeds(applied) if self._maps_running(self.split, applied) else flow
        self._integral = applied_demand - setpoint_m3_s - self.tuning.kc * (setpoint_m3_s - flow)
