"""The control core: one synchronous step per cycle, the same in the study and the service.

``ControlCore.step(readings, t_s)`` reads validated values, runs the mode
machine and the controller in command, clamps, and returns what to write.
It never raises out of a cycle: a controller exception is a fault that
leads to a defined fallback.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

from controller.base import OperatingController, ProcessValues
from controller.lineup import LineupAnalysis
from controller.lineup_plan import LineupChange, LineupPlanner
from controller.lineup_trim import ChangeTrim
from controller.modes import Mode, ModeMachine, Transition
from controller.mpc.design_model import viscosity_from_balance
from controller.pid import PidController
from controller.registry import make_operating_controller
from controller.safety import SpeedLimits, clamp_speeds
from controller.safety_layer import Phase, SafetyLayer
from controller.settings import ControllerSettings
from controller.split import SplitMap
from controller.startup import SpeedPlan, startup_plan, stop_plan
from controller.validation import SignalRanges, Validator
from oilline.config import PlantConfig
from oilline.signals import station_tag

__all__ = ["CycleResult", "ControlCore"]

log = logging.getLogger(__name__)

FLOW_TAG = "flow_m3_s"
VISCOSITY_FILTER_S = 120.0
"""Low-pass of the core's viscosity estimate. [s]"""
VISCOSITY_STEADY_M3_S2 = 2e-4
"""The balance says something about the viscosity only while the flow hardly accelerates. [m^3/s^2]"""
VISCOSITY_SAMPLE_LOG = math.log(1.5)
VISCOSITY_WARMUP_SAMPLES = 15
"""Steady samples in the viscosity estimate before a line-up is decided on it."""
RETURN_AFTER_CHANGE_S = 300.0
"""After a change back to every station, the MPC takes over once the flow is in the band, or after this. [s]"""
"""One sample of the balance moves the estimate as if it said at most 1.5 times (or 1/1.5) the estimate."""
_PHASE: dict[Mode, Phase] = {Mode.STARTING: "starting", Mode.STOPPING: "stopping", Mode.STOPPED: "stopping"}
"""The safety layer's phase in each mode; every other mode is operation."""


@dataclass(frozen=True)
class CycleResult:
    """What one cycle decided: the commands to write, and what to publish and record."""

    t_s: float
    mode: Mode
    fallback_kind: str
    reason: str
    speeds: tuple[float, ...]
    run: tuple[bool, ...]
    setpoint_m3_s: float
    status: str
    pv: ProcessValues
    bad: dict[str, str]
    diagnostics: dict[str, float | str | bool]
    transitions: tuple[Transition, ...]
    compute_ms: float


@dataclass
class _OperatorState:
    setpoint_m3_s: float
    manual_speeds: tuple[float, ...] | None = None


class ControlCore:
    def __init__(
        self,
        plant: PlantConfig,
        settings: ControllerSettings,
        cycle_s: float,
        setpoint_m3_s: float,
        startup_s: float = 1800.0,
        operating: str | None = None,
        ranges: SignalRanges | None = None,
    ):
        self.plant = plant
        self.settings = settings
        self.cycle_s = cycle_s
        self.startup_s = startup_s
        self.limits = SpeedLimits(plant, cycle_s)
        self.split = SplitMap(plant, settings.split.rule, settings.split.suction_margin_bar)
        self.operating_name = operating or settings.operating_controller
        self.operating: OperatingController = make_operating_controller(
            self.operating_name, plant, settings, cycle_s, setpoint_m3_s, self.split
        )
        self.pid = (
            self.operating
            if isinstance(self.operating, PidController)
            else PidController(self.split, settings.pid, self.limits, setpoint_m3_s)
        )
        self.validator = Validator(plant.pipeline, settings.validation, dict(ranges or {}), cycle_s)
        self.safety = SafetyLayer(plant, settings.safety, cycle_s)
        self.lineups = LineupAnalysis(plant, settings.split.suction_margin_bar, settings.lineup.pressure_margin_bar)
        self.planner = LineupPlanner(self.lineups, self.split, settings.lineup, cycle_s)
        self._trim = ChangeTrim(cycle_s, self.pid.tuning.kc, self.pid.tuning.ti_s, settings.pid.derivative_filter_s)
        self._trim_for: LineupChange | None = None  # the change the trim runs for: every change starts it from zero
        self.viscosity_m2_s = plant.pipeline.viscosity_m2_s
        """The line's viscosity from the steady balance of the reconciled flow and the speeds. [m^2/s]"""
        self._nu_samples = 0
        """Steady samples in the viscosity estimate: its first ones are averaged, then low-passed."""
        self._restart_pending = False
        self._change_done_t: float | None = None
        self._command_since_t: float | None = None
        """When the controller in command took command (a take-over, a handover)."""
        self._last_in_command: OperatingController | None = None
        self.modes = ModeMachine()
        self.op = _OperatorState(setpoint_m3_s=setpoint_m3_s)
        count = len(plant.pipeline.stations)
        self.applied: tuple[float, ...] = (0.0,) * count
        self.run: tuple[bool, ...] = (False,) * count
        self._plan: SpeedPlan | None = None
        self._plan_t0 = 0.0
        self._healthy = 0
        self._bad_flow = 0
        self._bad_pressure = 0
        self._pending: list[Transition] = []
        self._in_command: OperatingController | None = None
        self._was_running: tuple[bool, ...] | None = None
        self.lost: set[int] = set()
        """Stations that stopped without a command (trip, local stop): not commanded again until a start."""
        self._stop_running: tuple[bool, ...] = tuple(True for _ in plant.pipeline.stations)
        self._track_all = False
        self._available: tuple[int, ...] = tuple(range(len(plant.pipeline.stations)))

    # Operator side -----------------------------------------------------
    def command(self, command: str, t_s: float, user: str = "operator") -> Transition:
        """Operator command (start, stop, auto, manual, fallback); PermissionError if not allowed now."""
        if command == "auto" and self.planner.partial and self.operating is not self.pid:
            raise PermissionError(f"'auto' needs every station running; the line runs on {self.planner.name()}")
        tr = self.modes.request(command, t_s, user)
        self._pending.append(tr)
        if command == "start":
            self.lost.clear()
            self.planner.reset()
            head_alone = self.planner.start_lineup(self.op.setpoint_m3_s, self.viscosity_m2_s)
            self.pid.set_map(self.planner.map, self.op.setpoint_m3_s)
            self._plan = startup_plan(self.split, self.op.setpoint_m3_s, self.startup_s, self.settings.startup,
                                      head_alone=self.planner.map if head_alone else None)
            self._plan_t0 = t_s
            self.run = (True,) + (False,) * (len(self.run) - 1)
        elif command == "stop":
            self._begin_stop(t_s)
        elif command == "manual":
            self.op.manual_speeds = self.applied  # Manual starts where the pumps are, every time
        return tr

    def _begin_stop(self, t_s: float) -> None:
        q = self.validator.last_good(FLOW_TAG)
        if q is None:
            q = self.split.flow_for_speeds(self.applied)
        self._plan = stop_plan(self.split, self.applied, q, self.settings.startup.stop_duration_s, self.settings.startup,
                               self.viscosity_m2_s)
        self._plan_t0 = t_s
        self._stop_running = tuple(self.run)  # a stop never starts a station that was not running
        self.planner.change = None

    def _check_stations(self, readings: dict, running: tuple[bool, ...], t_s: float) -> None:
        """Reconcile what is commanded with what the stations do: an uncommanded stop is accepted, never fought.

        A station that trips, is stopped locally, or stops while it is
        commanded to run, is taken out of the commands (no run, speed 0)
        until an operator's next start, and the line goes to a controlled
        stop of what still runs.
        """
        names = [s.name for s in self.plant.pipeline.stations]
        stopped: list[str] = []
        for k, n in enumerate(names):
            if not self.run[k] or k in self.lost:
                continue
            cause = None
            if bool(readings.get(station_tag(n, "tripped")) or False):
                cause = "tripped"
            elif bool(readings.get(station_tag(n, "stopped_locally")) or False):
                cause = "stopped locally"
            elif self._was_running is not None and self._was_running[k] and not running[k]:
                cause = "stopped without a command"
            if cause:
                self.lost.add(k)
                stopped.append(f"{n} {cause}")
        self._was_running = running
        if not stopped:
            return
        starved = self._starved_stations(readings)
        self.run = tuple(r and k not in self.lost and k not in starved for k, r in enumerate(self.run))
        what = "station " + "; ".join(stopped)
        if starved:
            # Its suction collapses with the rise upstream gone, whatever its own speed: stopped at once (a
            # ramp would run it below its minimum suction for the cycles the ramp takes).
            what += "; " + ", ".join(names[k] for k in sorted(starved)) + " stopped: its suction falls below its minimum"
        if self.modes.mode in (Mode.AUTO, Mode.FALLBACK, Mode.MANUAL):
            remaining = tuple(k for k in self.planner.lineup if k not in self.lost and k not in starved)
            rng = self.planner.after_stop(remaining, self.viscosity_m2_s)
            if rng is not None:
                # The others go on: the PID on the new line-up's map (the MPC's design needs every station).
                self.pid.set_map(self.planner.map, self.op.setpoint_m3_s, self.applied)
                reason = (f"{what}: running on {rng.name} ({rng.flow_min_m3_s:.3f}-{rng.flow_max_m3_s:.3f} m3/s)")
                log.warning(reason)
                self._lineup_handover(reason, t_s)
                return
        tr = self.modes.protective_stop(what, t_s)
        if tr:
            log.warning("%s: controlled stop", tr.reason)
            self._pending.append(tr)
            self._begin_stop(t_s)

    def _starved_stations(self, readings: dict) -> set[int]:
        """Running stations whose steady suction at the present flow, with the stations that stopped adding
        nothing, lies below their minimum: they cannot go on, at any speed of their own."""
        line = self.split.line
        p = self.plant.pipeline
        q = self.validator.last_good(FLOW_TAG)
        if q is None:
            q = self.split.flow_for_speeds(self.applied)
        q = max(float(q), 0.0)
        grad = line.friction_gradient_pa_m(q, self.viscosity_m2_s) if q > 0.0 else 0.0
        rises = [max(r, 0.0) for r in line.station_rises_pa(  # a stopped station's bypass adds nothing
            tuple(n if self.run[k] and k not in self.lost else 0.0 for k, n in enumerate(self.applied)), q)]
        base = line.rise_free_pressure_pa(grad)
        out: set[int] = set()
        for k, st in enumerate(p.stations):
            if not self.run[k] or k in self.lost or st.suction_pressure_min_bar is None:
                continue
            upstream = sum(rises[j] for j in range(k) if self.run[j] and j not in self.lost and j not in out)
            suction_bar = (base[line.station_index[k]] + upstream) / 1e5
            if suction_bar < st.suction_pressure_min_bar:
                out.add(k)
        return out

    def apply_lineup(self, t_s: float, user: str = "operator", lineup: Sequence[str] | None = None) -> str:
        """An operator applies a line-up (the advised one by default, or the stations named): the planned
        change starts now. Returns its description; PermissionError when it cannot start."""
        if self.modes.mode not in (Mode.AUTO, Mode.FALLBACK):
            raise PermissionError(f"a line-up change needs the line in operation (now {self.modes.mode})")
        if self.planner.change is not None:
            raise PermissionError(f"a line-up change is in progress: {self.planner.change.reason}")
        names = [s.name for s in self.plant.pipeline.stations]
        if lineup is None:
            if self.planner.advice is None:
                raise PermissionError("no line-up is advised: the running one holds the setpoint")
            target = self.planner.advice
        else:
            unknown = [n for n in lineup if n not in names]
            if unknown or not lineup:
                raise PermissionError(f"unknown stations {unknown}: the line has {', '.join(names)}")
            target = tuple(sorted(names.index(n) for n in set(lineup)))
        if target == self.planner.lineup:
            raise PermissionError(f"the line runs on {self.planner.name()} already")
        unavailable = [names[k] for k in target if k not in self._available]
        if unavailable:
            raise PermissionError(f"{', '.join(unavailable)} cannot run now (tripped or stopped locally)")
        flow = self.pid.flow_estimate_m3_s
        if flow is None:
            flow = self.validator.last_good(FLOW_TAG)
        if flow is None:
            raise PermissionError("no credible flow to plan the change from")
        change = self.planner.start_change(target, flow, self.viscosity_m2_s, t_s, f"applied by {user}",
                                           self.op.setpoint_m3_s, self.applied)
        if change is None:
            raise PermissionError(f"{self.planner.name(target)} holds no flow within the limits now "
                                  f"({self.planner.ranges_text(self.viscosity_m2_s)})")
        self.lost -= set(change.target)
        log.warning("line-up change: %s", change.reason)
        self._lineup_handover(f"line-up change: {change.reason}", t_s)
        return change.reason

    def set_setpoint(self, flow_m3_s: float) -> None:
        lim = self.plant.limits
        if not (math.isfinite(flow_m3_s) and lim.flow_min_m3_s <= flow_m3_s <= lim.flow_max_m3_s):
            raise ValueError(
                f"setpoint {flow_m3_s} m3/s outside [{lim.flow_min_m3_s}, {lim.flow_max_m3_s}] m3/s"
            )
        self.op.setpoint_m3_s = float(flow_m3_s)

    def set_manual_speed(self, station: int, speed: float) -> None:
        st = self.plant.pipeline.stations[station]
        if not (math.isfinite(speed) and st.speed_min <= speed <= st.speed_max):
            raise ValueError(f"manual speed {speed} for {st.name} outside [{st.speed_min}, {st.speed_max}]")
        cur = list(self.op.manual_speeds or self.applied)
        cur[station] = float(speed)
        self.op.manual_speeds = tuple(cur)

    def fall_back(self, kind: str, reason: str, t_s: float) -> None:
        """A fallback for a reason only the service sees (plant link lost, a station in local mode)."""
        self._fall_back(kind, reason, t_s)

    def take_transitions(self) -> tuple[Transition, ...]:
        """Transitions not yet returned by a step (the service collects them while the link is down)."""
        out, self._pending = tuple(self._pending), []
        return out

    def resync(self, speeds: tuple[float, ...], running: tuple[bool, ...]) -> None:
        """Continue from what the plant does now: the next command starts from the pumps' actual speeds."""
        self.applied = tuple(float(v) for v in speeds)
        self.run = tuple(bool(r) for r in running)
        self._was_running = self.run

    def take_over(self, speeds: tuple[float, ...], running: tuple[bool, ...], mode: Mode, t_s: float) -> None:
        """Start in a given state from the plant's actual speeds (warm restart, or a study in operation)."""
        self.applied = tuple(float(v) for v in speeds)
        self.run = tuple(bool(r) for r in running)
        self._was_running = self.run
        lineup = tuple(k for k, r in enumerate(self.run) if r)
        reason = "take over"
        if lineup and lineup != self.planner.full:
            # Taking over a line that runs on part of its stations: that line-up, the PID on its map.
            self.planner.after_stop(lineup, self.viscosity_m2_s)
            self.pid.set_map(self.planner.map, self.op.setpoint_m3_s)
            if mode == Mode.AUTO and self.operating is not self.pid:
                mode = Mode.FALLBACK
                reason = f"take over: running on {self.planner.name()}, the MPC's design needs every station"
        self._pending.append(self.modes.force(mode, t_s, reason))
        self._track_all = True  # the first cycle's controller starts from these speeds, not from its own map
        if mode == Mode.FALLBACK and self.modes.fallback_kind == "":
            self.modes.fallback_kind = "pid"

    # The cycle ------------------------------------------------------------
    def step(self, readings: dict[str, float | None], t_s: float) -> CycleResult:
        t0 = time.perf_counter()
        verdict = self.validator.validate(readings, t_s)
        pv = verdict.pv
        try:
            self._check_stations(readings, pv.running, t_s)
        except Exception as exc:  # a planning fault must not stop the cycle: hold what is applied
            log.exception("station check failed at t=%.1f s", t_s)
            self._fall_back("hold", f"station check fault: {exc}", t_s)
        sp = self.op.setpoint_m3_s
        if self._track_all and pv.flow_ok:
            self._track_all = False
            self._in_command = None
            self._track_others(pv, sp, {})
        diagnostics: dict[str, float | str | bool] = {}
        status = "ok"
        try:
            proposal, status, diagnostics = self._decide(pv, sp, t_s)
        except Exception as exc:  # a controller bug must not stop the cycle
            log.exception("controller fault at t=%.1f s", t_s)
            self._fall_back("hold", f"controller exception: {exc}", t_s)
            proposal, status = self.applied, "controller_exception"
        if self._in_command is not self._last_in_command:
            self._last_in_command = self._in_command
            self._command_since_t = t_s
        mode = self.modes.mode
        allow_low = mode in (Mode.STARTING, Mode.STOPPING, Mode.STOPPED) or self.planner.change is not None
        # Range, rate and the pressure-rate share first, then the model's envelope: the last word.
        boxed = clamp_speeds(proposal, self.applied, self.limits, self.run, allow_below_min=allow_low)
        line = self.safety.observe(verdict.reconciliation, verdict.values, pv.bad, pv.speeds, pv.running, t_s)
        try:
            self._estimate_viscosity(line, pv)
            if self.planner.refresh(self.viscosity_m2_s):
                self.pid.set_map(self.planner.map, sp, self.applied)
            self._plan_lineup(pv, readings, t_s, unreachable=status == "setpoint_unreachable")
        except Exception:  # the line-up advice is never worth a cycle
            log.exception("line-up planning failed at t=%.1f s", t_s)
        decision = self.safety.enforce(boxed, self.applied, self.run, line,
                                       phase=_PHASE.get(mode, "operation"),
                                       allow_below_min=allow_low)
        self.applied = decision.speeds
        diagnostics = dict(diagnostics)
        diagnostics.update(self._safety_diagnostics(verdict, decision))
        diagnostics.update(self._lineup_diagnostics())
        diagnostics.update(self._station_diagnostics(readings))
        diagnostics["fallback_reason"] = self.modes.reason if self.modes.mode == Mode.FALLBACK else ""
        try:
            self._track_others(pv, sp, diagnostics)
        except Exception:  # a tracking fault costs the next bumpless take-over, never the cycle
            log.exception("controller tracking fault at t=%.1f s", t_s)
        transitions, self._pending = tuple(self._pending), []
        return CycleResult(
            t_s=t_s,
            mode=self.modes.mode,
            fallback_kind=self.modes.fallback_kind,
            reason=self.modes.reason,
            speeds=self.applied,
            run=self.run,
            setpoint_m3_s=sp,
            status=status,
            pv=pv,
            bad=verdict.reasons,
            diagnostics=diagnostics,
            transitions=transitions,
            compute_ms=(time.perf_counter() - t0) * 1e3,
        )

    @staticmethod
    def _safety_diagnostics(verdict, decision) -> dict[str, float | str | bool]:
        rec = verdict.reconciliation
        out: dict[str, float | str | bool] = {
            "safety_intervened": decision.intervened,
            "safety_binding": "; ".join(decision.binding),
            "safety_min_margin_bar": decision.min_margin_bar,
            "safety_degraded": decision.degraded,
            "substituted": ",".join(sorted(verdict.pv.substituted)),
        }
        if rec is not None:
            out["line_flow_estimate_m3_s"] = rec.flow_m3_s
            out["sensor_faults"] = ",".join(f"{t}:{e.reason}" for t, e in sorted(rec.excluded.items()))
            out["redundancy_detecting"] = rec.detecting
        if decision.status != "ok":
            out["safety_status"] = decision.status
        return out

    def _fall_back(self, kind: str, reason: str, t_s: float) -> None:
        tr = self.modes.fall_back(kind, reason, t_s)
        if tr:
            log.warning("fallback (%s): %s", kind, reason)
            self._pending.append(tr)
        self._healthy = 0

    def _health(self, pv: ProcessValues) -> str | None:
        """Why the operating controller must not be in command, or None."""
        self._bad_flow = self._bad_flow + 1 if not pv.flow_ok else 0
        pressure_bad = any(n.endswith("_pressure_bar") for n in pv.bad)
        self._bad_pressure = self._bad_pressure + 1 if pressure_bad else 0
        ms = self.settings.modes
        if self._bad_flow >= ms.bad_flow_cycles_to_fallback:
            return "flow measurement bad"
        if self._bad_pressure >= ms.bad_pressure_cycles_to_fallback:
            return "pressure measurement bad: " + ", ".join(sorted(n for n in pv.bad if n.endswith("_bar")))
        return None

    def _decide(self, pv: ProcessValues, sp: float, t_s: float) -> tuple[tuple[float, ...], str, dict]:
        mode = self.modes.mode
        applied = self.applied
        sick = self._health(pv)
        diagnostics: dict = {}
        self._in_command = None
        if mode == Mode.STOPPED:
            self.run = tuple(False for _ in self.run)
            return tuple(0.0 for _ in self.run), "ok", diagnostics
        if mode in (Mode.STARTING, Mode.STOPPING):
            if self._plan is None:
                raise RuntimeError(f"{mode} without a speed plan")
            tau = t_s - self._plan_t0
            planned: tuple[bool, ...] = self._plan.running(tau)
            if mode == Mode.STOPPING:
                planned = tuple(p and was for p, was in zip(planned, self._stop_running, strict=True))
            self.run = tuple(r and k not in self.lost for k, r in enumerate(planned))
            if tau >= self._plan.duration_s:
                flow_ok = pv.flow_ok and pv.flow_m3_s < self.settings.startup.stopped_flow_m3_s
                if mode == Mode.STARTING or flow_ok or tau >= 2 * self._plan.duration_s:
                    partial = mode == Mode.STARTING and self.planner.partial and self.operating is not self.pid
                    tr = self.modes.sequence_done(t_s, f"running on {self.planner.name()}, the MPC's design "
                                                       "needs every station" if partial else None)
                    if tr:
                        self._pending.append(tr)
                    if mode == Mode.STOPPING:
                        self.run = tuple(False for _ in self.run)
            return self._plan.speeds(tau), "ok", diagnostics
        if mode == Mode.MANUAL:
            return self.op.manual_speeds or applied, "ok", diagnostics
        if self.planner.change is not None:
            return self._change_step(t_s, pv), "lineup_change", diagnostics
        if mode == Mode.AUTO:
            if sick:
                self._fall_back("pid" if pv.flow_ok else "hold", sick, t_s)
                return self._decide(pv, sp, t_s)
            out = self.operating.step(pv, sp, applied)
            self._in_command = self.operating
            if out.status in ("qp_failed", "handover_pid", "estimator_fault", "flow_bad"):
                if out.status == "handover_pid" and self.operating is not self.pid:
                    self._fall_back("pid", "MPC fallback ladder reached the PID", t_s)
                elif out.status == "estimator_fault":
                    self._fall_back("pid", "estimator innovation out of bounds", t_s)
                if self.modes.mode == Mode.FALLBACK:
                    return self._decide(pv, sp, t_s)
            return out.speeds, out.status, dict(out.diagnostics)
        if mode == Mode.FALLBACK:
            if self.modes.fallback_kind == "hold" or not pv.flow_ok:
                if pv.flow_ok and not sick and not self.modes.fallback_by_operator:
                    self._fall_back("pid", "flow measurement back", t_s)
                return applied, "hold", diagnostics
            out = self.pid.step(pv, sp, applied)
            self._in_command = self.pid
            diagnostics.update(out.diagnostics)
            # Healthy means the measurements and the MPC's own estimator: a return while the filter that
            # raised the handover still faults hands back to a filter that cannot yet be trusted, and the
            # MPC hands over again (seed 4 run 35 of the campaign: four handovers after one viscosity jump).
            if sick is None and not self.operating.estimator_fault:
                self._healthy += 1
                limit = self.settings.modes.auto_return_healthy_cycles
                if self._restart_pending and self._change_done_t is not None and (
                        abs(pv.flow_m3_s - sp) <= 0.02 * sp or t_s - self._change_done_t >= RETURN_AFTER_CHANGE_S):
                    self._restart_pending = False
                    restart = getattr(self.operating, "restart", None)
                    if restart is not None:
                        restart()
                    self._healthy = 0  # the healthy cycles before the return count from the fresh start
                if limit is not None and self._healthy >= limit and not self._restart_pending and not (
                        self.planner.partial and self.operating is not self.pid):
                    tr = self.modes.recover(t_s)
                    if tr:
                        self._pending.append(tr)
            else:
                self._healthy = 0
            return out.speeds, out.status, diagnostics
        raise AssertionError(f"unhandled mode {mode}")

    def _change_step(self, t_s: float, pv: ProcessValues) -> tuple[float, ...]:
        """The line-up change in progress: its planned speeds (trimmed on the flow) and run commands; the new
        map when it is done."""
        planner = self.planner
        ch = planner.change
        assert ch is not None  # called only while a change is in progress
        speeds, run = planner.change_speeds(t_s)
        if ch is not self._trim_for:
            self._trim_for = ch
            self._trim.reset()
            self._trim.retune(self.pid.tuning.kc, self.pid.tuning.ti_s)
        staying = [k for k in ch.source if k in ch.target and k not in self.lost]
        speeds = self._trim.step(speeds, ch.flow_at(t_s), pv.flow_m3_s if pv.flow_ok else None, staying,
                                 self.split.line, self.viscosity_m2_s)
        self.run = tuple(r and k not in self.lost for k, r in enumerate(run))
        if planner.change is not None and planner.change.done(t_s):
            target = planner.finish_change(self.viscosity_m2_s)
            self.pid.set_map(planner.map, self.op.setpoint_m3_s)
            # The MPC's design needs every station: it tracked a line it has no model of, so it starts afresh,
            # once the flow has settled in the band (a filter started in the change's transient would judge
            # the transient a fault).
            self._restart_pending = not planner.partial and self.operating is not self.pid
            self.run = tuple(k in target and k not in self.lost for k in range(len(self.run)))
            log.info("line-up change done: running on %s", planner.name())
            self._change_done_t = t_s
            self._pending.append(Transition(t_s, self.modes.mode, self.modes.mode,
                                            f"line-up change done: running on {planner.name()}", "controller"))
        return speeds

    def _plan_lineup(self, pv: ProcessValues, readings: dict, t_s: float, unreachable: bool = False) -> None:
        """In operation: advise (or change to) the line-up that holds the setpoint, once it has left the range
        (or the controller in command cannot reach it on this line-up: the viscosity estimate lags a change
        of the oil, the controller does not)."""
        if self.modes.mode not in (Mode.AUTO, Mode.FALLBACK) or not pv.flow_ok:
            return
        if self._nu_samples < VISCOSITY_WARMUP_SAMPLES:
            return  # the ranges are the oil's: not decided on the datasheet's viscosity
        names = [s.name for s in self.plant.pipeline.stations]
        available = tuple(k for k, n in enumerate(names)
                          if not readings.get(station_tag(n, "tripped")) and not readings.get(
                              station_tag(n, "stopped_locally")))
        self._available = available
        # A change follows a setpoint outside the range at once; a controller that cannot reach it inside the
        # range only some time after the last change (else two line-ups at their edges hand the line back
        # and forth).
        # The same after a take-over: a controller's model of the line is only as good as what it has learned
        # on it (an MPC 26 s after taking over a running line called 0.529 m3/s out of reach of both stations,
        # whose range was 0.522-0.676, and moved the line onto NPS-1 alone: campaign seed 2, run 100).
        window = self.settings.lineup.dwell_s
        dwell = any(t0 is not None and t_s - t0 < window for t0 in (self._change_done_t, self._command_since_t))
        # The change starts from the filtered flow: from one sample, its plan (and the trim to it) started up to
        # 3 sigma of the meter's noise off the line's flow.
        flow = self.pid.flow_estimate_m3_s if self.pid.flow_estimate_m3_s is not None else pv.flow_m3_s
        change = self.planner.check(self.op.setpoint_m3_s, self.viscosity_m2_s, available, flow, t_s,
                                    unreachable=unreachable and not dwell, speeds_now=self.applied)
        if change is not None:
            # Lost stations may run again once they are free: the change starts them deliberately.
            self.lost -= set(change.target)
            log.warning("line-up change: %s", change.reason)
            self._lineup_handover(f"line-up change: {change.reason}", t_s)

    def _lineup_handover(self, reason: str, t_s: float) -> None:
        """A line-up decision: the MPC (designed on every station) hands over to the PID; where the PID is
        in command already (or Manual), the decision is recorded as a transition to the same mode."""
        mode = self.modes.mode
        if mode == Mode.AUTO and self.operating is not self.pid:
            self._fall_back("pid", reason, t_s)
        else:
            self._pending.append(Transition(t_s, mode, mode, reason, "controller"))

    def _estimate_viscosity(self, line, pv: ProcessValues) -> None:
        """The steady balance at the reconciled flow and the measured speeds, low-passed; only near steady."""
        rec = line.rec if line is not None else None
        if rec is None or not rec.determinate or not all(pv.running[k] for k in self.planner.lineup):
            return
        if abs(self.safety.acceleration_m3_s2) > VISCOSITY_STEADY_M3_S2:
            return
        nu = viscosity_from_balance(self.split.line, rec.flow_m3_s, pv.speeds)
        if nu is None or not math.isfinite(nu) or nu <= 0.0:
            return
        # In logs, each sample's pull bounded: near the rough-pipe limit one noisy flow gives any viscosity.
        step = min(max(math.log(nu / self.viscosity_m2_s), -VISCOSITY_SAMPLE_LOG), VISCOSITY_SAMPLE_LOG)
        self._nu_samples += 1
        # The first samples averaged (the datasheet's oil is only a guess), then the slow low-pass.
        g = max(self.cycle_s / (VISCOSITY_FILTER_S + self.cycle_s), 1.0 / self._nu_samples)
        self.viscosity_m2_s *= math.exp(g * step)

    def _station_diagnostics(self, readings: dict) -> dict[str, str]:
        """Each station's state as its PLC reports it (``nps1_state``: running, stopped, tripped,
        stopped_locally, local_mode), for the records and the operators."""
        out = {}
        for st in self.plant.pipeline.stations:
            state = "running" if readings.get(station_tag(st.name, "running")) else "stopped"
            for role in ("local_mode", "stopped_locally", "tripped"):  # the last set one wins: a trip above all
                if readings.get(station_tag(st.name, role)):
                    state = role
            out[f"{st.name.lower()}_state"] = state
        return out

    def _lineup_diagnostics(self) -> dict[str, float | str | bool]:
        p = self.planner
        out: dict[str, float | str | bool] = {
            "lineup": p.name(),
            "lineup_ranges": p.ranges_text(self.viscosity_m2_s),
            "lineup_advice": p.name(p.advice) if p.advice is not None else "",
            "line_viscosity_m2_s": self.viscosity_m2_s,
        }
        if p.change is not None:
            out["lineup_change"] = p.change.reason
        return out

    def _track_others(self, pv: ProcessValues, sp: float, diagnostics: dict) -> None:
        """Controllers not in command follow the speeds applied this cycle, for a bumpless take-over."""
        for ctl in {id(c): c for c in (self.operating, self.pid)}.values():
            if ctl is self._in_command:
                continue
            if ctl is self.pid and not pv.flow_ok:
                continue  # the PID has nothing to track without a flow; the MPC bridges the gap itself
            ctl.track(pv, sp, self.applied)
            if ctl is self.operating and ctl is not self.pid:
                for k, v in (getattr(ctl, "last_diagnostics", None) or {}).items():
                    diagnostics.setdefault(k, v)
