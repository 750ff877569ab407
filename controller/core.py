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
from dataclasses import dataclass

from controller.base import OperatingController, ProcessValues
from controller.modes import Mode, ModeMachine, Transition
from controller.pid import PidController
from controller.registry import make_operating_controller
from controller.safety import SpeedLimits, clamp_speeds
from controller.settings import ControllerSettings
from controller.split import SplitMap
from controller.startup import SpeedPlan, startup_plan, stop_plan
from controller.validation import SignalRanges, Validator
from oilpipe.config import PlantConfig
from oilpipe.signals import station_tag

__all__ = ["CycleResult", "ControlCore"]

log = logging.getLogger(__name__)

FLOW_TAG = "flow_m3_s"


@dataclass(frozen=True)
class CycleResult:
    """What one cycle decided: the commands to write, and what to publish and record."""

    t_s: float
    mode: Mode
    fallback_kind: str
    reason: str
    speeds: tuple[float, float]
    run: tuple[bool, bool]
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
    manual_speeds: tuple[float, float] | None = None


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
        self.validator = Validator(plant.pipeline, settings.validation, dict(ranges or {}))
        self.modes = ModeMachine()
        self.op = _OperatorState(setpoint_m3_s=setpoint_m3_s)
        self.applied: tuple[float, float] = (0.0, 0.0)
        self.run: tuple[bool, bool] = (False, False)
        self._plan: SpeedPlan | None = None
        self._plan_t0 = 0.0
        self._healthy = 0
        self._bad_flow = 0
        self._bad_pressure = 0
        self._pending: list[Transition] = []
        self._in_command: OperatingController | None = None

    # Operator side -----------------------------------------------------
    def command(self, command: str, t_s: float, user: str = "operator") -> Transition:
        """Operator command (start, stop, auto, manual, fallback); PermissionError if not allowed now."""
        tr = self.modes.request(command, t_s, user)
        self._pending.append(tr)
        if command == "start":
            self._plan = startup_plan(self.split, self.op.setpoint_m3_s, self.startup_s, self.settings.startup)
            self._plan_t0 = t_s
            self.run = (True, False)
        elif command == "stop":
            self._begin_stop(t_s)
        elif command == "manual":
            self.op.manual_speeds = self.applied  # Manual starts where the pumps are, every time
        return tr

    def _begin_stop(self, t_s: float) -> None:
        q = self.validator.last_good(FLOW_TAG)
        if q is None:
            q = self.split.flow_for_speeds(self.applied)
        self._plan = stop_plan(self.split, self.applied, q, self.settings.startup.stop_duration_s, self.settings.startup)
        self._plan_t0 = t_s

    def _check_trips(self, readings: dict, t_s: float) -> None:
        """A tripped station ends operation: a controlled stop of what still runs, never a restart."""
        names = [s.name for s in self.plant.pipeline.stations[:2]]
        tripped = [n for n in names if bool(readings.get(station_tag(n, "tripped")) or False)]
        if not tripped:
            return
        tr = self.modes.protective_stop(f"station tripped: {', '.join(tripped)}", t_s)
        if tr:
            log.warning("%s: controlled stop", tr.reason)
            self._pending.append(tr)
            self._begin_stop(t_s)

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
        self.op.manual_speeds = (cur[0], cur[1])

    def fall_back(self, kind: str, reason: str, t_s: float) -> None:
        """A fallback for a reason only the service sees (plant link lost, a station in local mode)."""
        self._fall_back(kind, reason, t_s)

    def take_transitions(self) -> tuple[Transition, ...]:
        """Transitions not yet returned by a step (the service collects them while the link is down)."""
        out, self._pending = tuple(self._pending), []
        return out

    def resync(self, speeds: tuple[float, float], running: tuple[bool, bool]) -> None:
        """Continue from what the plant does now: the next command starts from the pumps' actual speeds."""
        self.applied = (float(speeds[0]), float(speeds[1]))
        self.run = (bool(running[0]), bool(running[1]))

    def take_over(self, speeds: tuple[float, float], running: tuple[bool, bool], mode: Mode, t_s: float) -> None:
        """Start in a given state from the plant's actual speeds (warm restart, or a study in operation)."""
        self.applied = (float(speeds[0]), float(speeds[1]))
        self.run = running
        self._pending.append(self.modes.force(mode, t_s, "take over"))

    # The cycle ------------------------------------------------------------
    def step(self, readings: dict[str, float | None], t_s: float) -> CycleResult:
        t0 = time.perf_counter()
        verdict = self.validator.validate(readings, t_s)
        self._check_trips(readings, t_s)
        pv = verdict.pv
        sp = self.op.setpoint_m3_s
        diagnostics: dict[str, float | str | bool] = {}
        status = "ok"
        try:
            proposal, status, diagnostics = self._decide(pv, sp, t_s)
        except Exception as exc:  # a controller bug must not stop the cycle
            log.exception("controller fault at t=%.1f s", t_s)
            self._fall_back("hold", f"controller exception: {exc}", t_s)
            proposal, status = self.applied, "controller_exception"
        allow_low = self.modes.mode in (Mode.STARTING, Mode.STOPPING, Mode.STOPPED)
        speeds = clamp_speeds(
            proposal, self.applied, self.limits, self.run, allow_below_min=allow_low,
            flow_m3_s=pv.flow_m3_s if pv.flow_ok else None, suction_bar=pv.suction_bar,
        )
        self.applied = (speeds[0], speeds[1])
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

    def _decide(self, pv: ProcessValues, sp: float, t_s: float) -> tuple[tuple[float, float], str, dict]:
        mode = self.modes.mode
        applied = self.applied
        sick = self._health(pv)
        diagnostics: dict = {}
        self._in_command = None
        if mode == Mode.STOPPED:
            self.run = (False, False)
            return (0.0, 0.0), "ok", diagnostics
        if mode in (Mode.STARTING, Mode.STOPPING):
            if self._plan is None:
                raise RuntimeError(f"{mode} without a speed plan")
            tau = t_s - self._plan_t0
            self.run = (True, self._plan.nps2_running(tau))
            if tau >= self._plan.duration_s:
                flow_ok = pv.flow_ok and pv.flow_m3_s < self.settings.startup.stopped_flow_m3_s
                if mode == Mode.STARTING or flow_ok or tau >= 2 * self._plan.duration_s:
                    tr = self.modes.sequence_done(t_s)
                    if tr:
                        self._pending.append(tr)
                    if mode == Mode.STOPPING:
                        self.run = (False, False)
            return self._plan.speeds(tau), "ok", diagnostics
        if mode == Mode.MANUAL:
            return self.op.manual_speeds or applied, "ok", diagnostics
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
            if sick is None:
                self._healthy += 1
                limit = self.settings.modes.auto_return_healthy_cycles
                if limit is not None and self._healthy >= limit:
                    tr = self.modes.recover(t_s)
                    if tr:
                        self._pending.append(tr)
            else:
                self._healthy = 0
            return out.speeds, out.status, diagnostics
        raise AssertionError(f"unhandled mode {mode}")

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
