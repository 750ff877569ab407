"""What every design of the adaptive MPC shares: the line's limits, the pressure map, the fallback ladder, the
cycle in command and while tracking, the feasible range, the measured speeds and pressures, the estimator's
fault rule, the steady target with its "unreachable" hysteresis.

A design (:class:`controller.mpc.adaptive.AdaptiveMpc`, the lumped model;
:class:`controller.mpc.wave_mpc.WaveMpc`, the wave model) supplies its model, its observer and its QP through
the hooks below; the registry (:mod:`controller.registry`) chooses which one runs.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from typing import Any, TypeVar

import numpy as np

from controller.base import ControlOutput, ProcessValues
from controller.mpc.design_model import PressureMap
from controller.mpc.diagnostics import MpcDiagnostics
from controller.mpc.kalman import InnovationMonitor
from controller.mpc.ladder import FallbackLadder, LadderStep
from controller.mpc.qp import QpSolver, RiseLinearisation
from controller.mpc.settings import AdaptiveMpcSettings
from controller.mpc.target import SteadyTarget, steady_target
from controller.safety import SpeedLimits, clamp_speeds
from oilline.config import PlantConfig
from oilline.hydraulics.line import Line
from oilline.hydraulics.steady import SplitRule, feasible_flow_range, steady_point_for_flow

__all__ = ["MpcBase", "ladder_status"]

RANGE_CACHE_ENTRIES = 32
"""Feasible ranges kept, one per viscosity step: an oil that wanders does not grow the cache without bound."""
VISCOSITY_STEP, VISCOSITY_STEP_MANY = 0.01, 0.05
"""How far the viscosity estimate moves before the feasible range and the reference split are computed again:
1 % with one or two stations (closed forms, about 20 ms and 0.3 ms), 5 % with more (linear programs: 0.7 s and
8 ms on five stations; 5 % of viscosity moves a range's ends by well under 1 %)."""


def ladder_status(rung: int, estimator_fault: bool, unreachable: bool) -> str:
    """The status a cycle reports for its ladder rung (0 fresh plan ... 3 hand over to the PID)."""
    if rung == 3:
        return "handover_pid"
    if estimator_fault:
        return "estimator_fault"
    if rung > 0:
        return "qp_failed"
    if unreachable:
        return "setpoint_unreachable"
    return "ok"


T = TypeVar("T")


def built(value: T | None, what: str) -> T:
    """``value``, once the first observation has built it; a design asks for its filter and model so."""
    if value is None:
        raise RuntimeError(f"the MPC has no {what} before its first observation")
    return value

class MpcBase(ABC):
    """The shared machinery of an MPC design; see the module docstring.

    A design implements ``_observe`` (estimation, every cycle), ``_plan`` (target and QP, in command),
    ``_reinitialise`` (after a lasting estimator fault), ``_diagnostics`` and ``_flow_estimate``, and may
    override ``settling``.
    """

    name = "mpc"

    def __init__(self, plant_config: PlantConfig, settings: AdaptiveMpcSettings, cycle_s: float,
                 split_rule: SplitRule = "centre"):
        self.config = plant_config
        self.split_rule: SplitRule = split_rule
        """The split the steady target settles on among the speeds that hold the flow (``[split] rule``)."""
        self.settings = settings
        self.cycle_s = float(cycle_s)
        self.line = Line.from_config(plant_config)
        self.limits = SpeedLimits(plant_config, cycle_s)
        ms = settings.mpc
        self.pmap = PressureMap(self.line, ms.pressure_margin_bar, ms.suction_margin_bar)
        self._nu_nominal = plant_config.pipeline.viscosity_m2_s
        self._speed_min = np.array(self.limits.speed_min)
        self._speed_max = np.array(self.limits.speed_max)
        self._step_bar = plant_config.limits.pressure_rate_max_bar_s * cycle_s * ms.pressure_rate_share
        """The discharge-pressure move the QP allows a cycle. [bar]"""
        lad = settings.ladder
        self.ladder = FallbackLadder(lad.hold_cycles, lad.estimator_fault_hold_cycles, self._speed_min,
                                     self._speed_max, self.limits.rate_per_cycle)
        ks = settings.kalman
        self.monitor = InnovationMonitor(ks.nis_window, ks.nis_window_probability)
        self.last_report: MpcDiagnostics | None = None
        """The last cycle's report as its typed record."""
        self.last_diagnostics: dict[str, float | str | bool] = {}
        """The same as the mapping the core, the historian and the outputs read."""
        self.last_solution: Any = None
        self.last_target: SteadyTarget | None = None
        self._target_qp = QpSolver(ms.solver, settings.ladder.solution_tolerance)
        """The steady target's backend, kept across cycles as the dynamic QP's is."""
        self._t_last: float | None = None
        self._speeds_last: tuple[float, ...] | None = None
        self._nu_hat = self._nu_nominal
        self._cusum_hi = 0.0
        self._cusum_lo = 0.0
        self._jumps = 0
        self._bias: dict[str, float] = {}
        self._ref_cache: tuple[float, float, tuple[float, ...]] | None = None
        self._range_cache: dict[int, tuple[float, float] | None] = {}
        self._viscosity_step = VISCOSITY_STEP if len(plant_config.pipeline.stations) <= 2 else VISCOSITY_STEP_MANY
        self._unreachable = False
        self._unreachable_count = 0
        self._fault_cycles = 0
        self._commanding = False
        # The tags the measurements arrive under, spelled once (every cycle reads them).
        st = plant_config.pipeline.stations
        self._speed_tags = tuple(f"{s.name.lower()}_speed" for s in st)
        # (station, side, tag) in the pressure map's row order: NPS-1 discharge, then each further station's
        # suction and discharge.
        self._pressure_tags = tuple((k, side, f"{s.name.lower()}_{side}_pressure_bar")
                                    for k, s in enumerate(st) for side in ("suction", "discharge")
                                    if k > 0 or side == "discharge")
        self._route_tags = tuple(f"route_{km:g}km_pressure_bar".replace(".", "p")
                                 for km in plant_config.pipeline.route_points_km)

    # ------------------------------------------------------------------ the design's hooks
    @abstractmethod
    def _observe(self, pv: ProcessValues, setpoint: float, applied, operating: bool) -> Any:
        """Estimation for this cycle; ``operating`` when the MPC is in command."""

    @abstractmethod
    def _plan(self, obs: Any, setpoint: float, applied) -> tuple[Any, SteadyTarget]:
        """The steady target and the QP's solution (with ``ok`` and ``plan``) for this cycle."""

    @abstractmethod
    def _reinitialise(self) -> bool:
        """Start the estimator again after a lasting fault; False when there is nothing to start from yet."""

    @abstractmethod
    def _diagnostics(self, obs: Any, sol: Any, target: SteadyTarget | None, rung: int) -> MpcDiagnostics:
        """This cycle's report."""

    @abstractmethod
    def _flow_estimate(self) -> float:
        """The filtered flow at the meter. [m3/s]"""

    @property
    def estimator_fault(self) -> bool:
        """Whether the last cycle's report (commanding or tracking) had an estimator fault."""
        return self.last_report is not None and self.last_report.estimator_fault

    @property
    def settling(self) -> bool:
        """The estimator has not averaged enough samples to move the pumps yet."""
        return False

    # ------------------------------------------------------------------ protocol
    def step(self, pv: ProcessValues, setpoint_m3_s: float, applied: tuple[float, ...]) -> ControlOutput:
        """One cycle in command: observe, check the estimator, target and QP, ladder, clamp, and say why."""
        t0 = time.perf_counter()
        if not self._commanding:
            self.ladder.reset()
            self.ladder.record_safe(applied)
        self._commanding = True
        obs = self._observe(pv, setpoint_m3_s, applied, operating=True)
        fault = self._estimator_fault()
        sol = target = None
        if not all(pv.running):
            lad = self.ladder.handover(applied)
        elif self.settling and not fault:
            # A filter just started from the meter: hold what is applied (rung 0, no plan) until it has averaged.
            self.ladder.reset()
            lad = LadderStep(0, tuple(float(v) for v in applied))
        elif fault:
            lad = self.ladder.failure(applied, estimator_fault=True)
        else:
            sol, target = self._plan(obs, setpoint_m3_s, applied)
            self.last_solution = sol
            lad = self.ladder.success(sol.plan, applied) if sol.ok else self.ladder.failure(applied)
        out = clamp_speeds(lad.speeds, applied, self.limits, running=pv.running)
        if lad.rung < 2:
            self.ladder.record_safe(out)
        self.last_report = self._diagnostics(obs, sol, target, lad.rung)
        diag = self.last_report.as_dict()
        diag["cycle_compute_ms"] = (time.perf_counter() - t0) * 1e3
        self.last_diagnostics = diag
        status = ladder_status(lad.rung, fault, self._unreachable)
        return ControlOutput(speeds=tuple(float(v) for v in out), status=status, diagnostics=diag)

    def track(self, pv: ProcessValues, setpoint_m3_s: float, applied: tuple[float, ...]) -> None:
        """Follow the plant while another mode commands: estimates stay warm, the ladder starts afresh."""
        self._commanding = False
        self.ladder.reset()
        self.last_solution = None
        obs = self._observe(pv, setpoint_m3_s, applied, operating=False)
        self._estimator_fault()
        self.last_report = self._diagnostics(obs, None, None, 0)
        self.last_diagnostics = self.last_report.as_dict()

    # ------------------------------------------------------------------ shared pieces
    def _plausible_viscosity(self) -> tuple[float, float]:
        """The viscosities a credible estimate lies within: nominal / f .. nominal * f. [m^2/s]"""
        f = self.settings.kalman.viscosity_plausible_factor
        return self._nu_nominal / f, self._nu_nominal * f

    def _estimator_fault(self) -> bool:
        """Windowed NIS test, and a viscosity estimate outside the plausible range; re-initialise if it lasts."""
        lo, hi = self._plausible_viscosity()
        implausible = not (lo <= self._nu_hat <= hi)
        fault = self.monitor.fault or implausible
        self._fault_cycles = self._fault_cycles + 1 if fault else 0
        if self._fault_cycles >= self.settings.kalman.fault_reinit_cycles and self._reinitialise():
            self._fault_cycles = 0
        return fault

    def _feasible_range(self, nu: float) -> tuple[float, float] | None:
        """The feasible flow range at ``nu`` with every station running."""
        # Steps of viscosity share one range (VISCOSITY_STEP): the range moves slowly with nu.
        key = round(math.log(nu) / math.log(1.0 + self._viscosity_step))
        if key not in self._range_cache:
            try:
                self._range_cache[key] = feasible_flow_range(self.line, nu, self.settings.mpc.suction_margin_bar)
            except ValueError:
                self._range_cache[key] = None
            if len(self._range_cache) > RANGE_CACHE_ENTRIES:
                self._range_cache.pop(next(iter(self._range_cache)))
        return self._range_cache[key]

    def _operating_point(self, setpoint: float, nu: float) -> tuple[float, tuple[float, ...]]:
        """Linearisation point for a setpoint: the steady centre split, at the nearest feasible flow."""
        rng = self._feasible_range(nu)
        q = setpoint if rng is None else min(max(setpoint, rng[0]), rng[1])
        sp = steady_point_for_flow(self.line, q, nu, "centre", self.settings.mpc.suction_margin_bar)
        return q, sp.speeds

    def _measured_speeds(self, pv: ProcessValues, applied) -> tuple[float, ...]:
        """The drives' measured speeds; the commanded one where a speed transmitter is bad."""
        out = []
        for k, tag in enumerate(self._speed_tags):
            v = pv.speeds[k]
            out.append(float(applied[k]) if tag in pv.bad or not math.isfinite(v) else float(v))
        return tuple(out)

    def _measured_pressures(self, pv: ProcessValues) -> dict[str, float]:
        """The pressure transmitters the pressure map has rows for, by tag (validity is the caller's check)."""
        measured = {tag: (pv.suction_bar[k] if side == "suction" else pv.discharge_bar[k])
                    for k, side, tag in self._pressure_tags}
        for tag, v in zip(self._route_tags, pv.route_pressure_bar, strict=False):
            measured[tag] = v
        return measured

    def _reference_speeds(self, flow: float) -> tuple[float, ...]:
        """The split rule's speeds at the estimated viscosity (recomputed when it moves by a step)."""
        c = self._ref_cache
        if c is None or abs(c[0] - flow) > 1e-9 or abs(self._nu_hat / c[1] - 1.0) > self._viscosity_step:
            sp = steady_point_for_flow(self.line, flow, self._nu_hat, self.split_rule,
                                       self.settings.mpc.suction_margin_bar)
            c = self._ref_cache = (flow, self._nu_hat, sp.speeds)
        return c[2]

    def _steady_target(self, model: Any, disturbance: float, setpoint: float, lin: RiseLinearisation) -> SteadyTarget:
        """This cycle's steady target in ``model``'s frame, and the setpoint-unreachable status with hysteresis.

        A failed target keeps the last good one (without one, the operating point
        itself); a few cycles in a row raise or clear "unreachable", so noise near
        the boundary does not make it flicker.
        """
        ms = self.settings.mpc
        ref = self._reference_speeds(model.flow_m3_s)
        t = steady_target(model, disturbance, setpoint, ref, lin, self.pmap, self._speed_min, self._speed_max,
                          self._bias, split_weight=ms.target_split_weight, flow_penalty=ms.target_flow_penalty,
                          slack_penalty=ms.target_slack_penalty, slack_quadratic=ms.slack_quadratic,
                          qp=self._target_qp)
        if not t.ok:
            prev = self.last_target
            t = prev if prev is not None and prev.ok else SteadyTarget(
                False, t.status, model.speeds, model.flow_m3_s, model.flow_m3_s - setpoint, math.nan, t.solve_ms)
        else:
            self.last_target = t
        short = abs(t.flow_error_m3_s) > ms.unreachable_tolerance_m3_s
        if short != self._unreachable:
            self._unreachable_count += 1
            if self._unreachable_count >= ms.unreachable_cycles:
                self._unreachable, self._unreachable_count = short, 0
        else:
            self._unreachable_count = 0
        return t
