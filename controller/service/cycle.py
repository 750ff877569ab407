"""The soft-PLC cycle: read -> validate/estimate/identify/optimise/clamp -> write -> publish -> record.

:class:`DeadlineTicker` ticks on absolute monotonic deadlines
``t0 + k * period`` (no drift: a late cycle does not shift the next ones; a
cycle that starts more than a period late skips the missed ticks and counts
them as overruns instead of bursting to catch up).

:class:`ControlCycle` runs one cycle (:meth:`ControlCycle.run_once`):

1. **read** every input tag through the tag interface (quality-stamped);
2. **operator side**: the handle's queued requests, then the scenario's
   operator events (lockstep HIL);
3. **compute**: :meth:`controller.core.ControlCore.step` (validation,
   KF -> RLS -> MPC or PID, the mode machine, the clamp) on a one-thread
   executor, so the event loop (the channel to the dispatch process on it)
   stays responsive; it has a hard time limit, past which the cycle is unhealthy;
4. **write** speed setpoints, mode requests, run coils (on change) and the
   heartbeat, only when the cycle is healthy (link up, compute done and
   finite); in lockstep the same write carries the step request, and the
   plant answers once it has stepped;
5. **publish** to the handle's listeners and the dispatch hook (the
   dispatch alarms); the snapshot for the dispatch process goes out at the
   very end of the cycle, with its metrics, without waiting;
6. **record** the cycle in the historian (committed before the next cycle)
   and, every few cycles, the warm-restart state.

On loss of the plant link nothing is written (no heartbeat: the stations'
watchdog takes them to local and holds the plant), an alarm is logged, Auto
falls back to ``hold``, and the core is not stepped (the estimator freezes).
When the link returns, or while a station is in local mode, the core's
applied speeds are re-read from the plant so the next command continues
from what the pumps actually do.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Protocol

from controller.core import ControlCore, CycleResult
from controller.modes import Mode, Transition
from controller.safety import is_finite_speeds
from controller.script import OperatorScript, ScriptAction
from controller.service.config import ServiceConfig
from controller.service.handle import ControllerHandle
from controller.service.historian import CycleRow, Event, Historian
from controller.service.persist import capture_state, save_state
from controller.service.tagio import TagInterface
from controller.service.telemetry import ServiceMetrics
from oilline.signals import station_tag
from oilline.tagcodec import next_counter

__all__ = ["DeadlineTicker", "PlantView", "CycleOutcome", "ControlCycle", "DispatchHook", "MODE_REMOTE",
           "script_event"]

log = logging.getLogger("controller.service.cycle")

MODE_REMOTE = 1
STAGES = ("read", "compute", "write", "publish", "record")
OVERRUN_FRACTION = 0.1
"""A cycle that starts more than this share of the period after its deadline is an overrun."""
PRE_WAKE_S = 0.02
"""The long wait of a cycle ends this long before the deadline; a short wait ends it on time. [s]"""


class DispatchHook(Protocol):
    """What the cycle asks of the dispatch side (:class:`controller.service.dispatch.supervisor.DispatchSupervisor`):
    every call returns at once, whatever the dispatch process does."""

    def new_window(self) -> None:
        """A cycle starts: the per-cycle budgets of what the dispatch process may cost are refilled."""

    def set_plant_link(self, ok: bool) -> None:
        """Whether the cycle reads the plant."""

    def set_historian_fault(self, message: str, cause: str = "") -> None:
        """The historian's (or the warm-restart state's) fault as the operators see it; "" when it cleared."""

    def publish(self, result: CycleResult | None, events: list[Event]) -> None:
        """The dispatch alarms judged on this cycle (the last result when this one has none) and its events."""

    def end_of_cycle(self, cycle_no: int, result: CycleResult | None, station_states: dict[str, dict[str, bool]],
                     service_alarms: list[str]) -> None:
        """The cycle's snapshot to the dispatch process, sent last."""


class DeadlineTicker:
    """Absolute deadlines on the monotonic clock: cycle k starts at ``t0 + k * period``.

    A start later than ``OVERRUN_FRACTION`` of the period is an overrun (the
    previous cycle, or the machine, held it up); a start more than a whole
    period late skips the missed deadlines.
    """

    def __init__(self, period_s: float, clock: Callable[[], float] = time.monotonic):
        self.period_s = period_s
        self.clock = clock
        self.t0: float | None = None
        self.k = 0
        self.overruns = 0
        self.skipped = 0

    async def wait(self) -> tuple[float, bool]:
        """Sleep until the next deadline; ``(start lag [s], overrun)``."""
        if self.t0 is None:
            self.t0 = self.clock()
        deadline = self.t0 + self.k * self.period_s
        now = self.clock()
        while deadline > now:
            # Linux lets a wait of T seconds end up to T / 1000 late (poll/epoll timer slack: 2 ms on a
            # 2 s cycle), so the long wait stops short of the deadline and a short one (slack ~20 us) ends it.
            left = deadline - now
            await asyncio.sleep(left - PRE_WAKE_S if left > 2.0 * PRE_WAKE_S else left)
            now = self.clock()
        lag = now - deadline
        overrun = lag > self.period_s * OVERRUN_FRACTION
        if overrun:
            self.overruns += 1
        missed = int(lag // self.period_s)
        if missed:
            self.skipped += missed
            self.k += missed  # start the next cycle on the grid, never burst to catch up
            lag -= missed * self.period_s
        self.k += 1
        return lag, overrun

    @property
    def scheduled_s(self) -> float:
        """Time of the cycle just started, on the grid, from the first tick. [s]"""
        return (self.k - 1) * self.period_s


@dataclass(frozen=True)
class PlantView:
    """The station states the cycle needs, decoded from the status tags."""

    running: tuple[bool, ...]
    local: tuple[bool, ...]
    tripped: tuple[bool, ...]
    cutback: tuple[bool, ...]
    stopped_locally: tuple[bool, ...]
    """Stopped by an operator at the station (latched by its PLC until released locally)."""
    speeds: tuple[float, ...]
    """Actual speeds: drive feedback when good, else the PLC's speed target. [-]"""
    plant_time_s: float
    step_ack: int

    def states(self, stations: list[str]) -> dict[str, bool]:
        """The station state bits under their tag names, as the core reads them (``nps2_tripped``...)."""
        out: dict[str, bool] = {}
        for k, name in enumerate(stations):
            out[station_tag(name, "running")] = self.running[k]
            out[station_tag(name, "tripped")] = self.tripped[k]
            out[station_tag(name, "local_mode")] = self.local[k]
            out[station_tag(name, "cutback_active")] = self.cutback[k]
            out[station_tag(name, "stopped_locally")] = self.stopped_locally[k]
        return out

    @classmethod
    def from_tags(cls, tagio: TagInterface, stations: list[str]) -> PlantView:
        codec_bits = tagio.table
        words = []
        for name in stations:
            tag = codec_bits.tag(station_tag(name, "status_word"))
            w = int(tagio.value(tag.name) or 0)
            words.append({b: bool(w >> i & 1) for i, b in enumerate(tag.bits)})
        speeds = []
        for name in stations:
            v = tagio.usable(station_tag(name, "speed"))
            if v is None or not math.isfinite(float(v)):
                v = tagio.value(station_tag(name, "speed_target")) or 0.0
            speeds.append(float(v))
        return cls(
            running=tuple(w.get("running", False) for w in words),
            local=tuple(w.get("local_mode", False) for w in words),
            tripped=tuple(w.get("tripped", False) for w in words),
            cutback=tuple(w.get("cutback_active", False) for w in words),
            stopped_locally=tuple(w.get("stopped_locally", False) for w in words),
            speeds=tuple(speeds),
            plant_time_s=float(tagio.value("sim_time_s") or 0.0),
            step_ack=int(tagio.value("step_ack") or 0),
        )


def script_event(action: ScriptAction, t_s: float) -> Event:
    """A scenario's operator action as the historian records an operator's write."""
    data: dict[str, Any] = {"action": action.kind, "accepted": action.accepted}
    if action.kind == "setpoint":
        data["value"] = action.value
        text = action.what if action.accepted else f"setpoint refused: {action.error}"
    elif action.accepted:
        text = f"line-up {action.what}" if action.kind == "lineup" else action.what
    else:
        text = f"{action.kind} refused: {action.error}"
    return Event("operator_write", text, t_s, "scenario", "scenario", data)


@dataclass
class CycleOutcome:
    cycle: int
    t_s: float
    healthy: bool
    link_up: bool
    wrote: bool
    result: CycleResult | None
    stages_s: dict[str, float] = field(default_factory=dict)
    start_lag_s: float = 0.0
    overrun: bool = False


class ControlCycle:
    """One cycle of the service, stage by stage; see the module docstring."""

    def __init__(
        self,
        core: ControlCore,
        handle: ControllerHandle,
        tagio: TagInterface,
        config: ServiceConfig,
        metrics: ServiceMetrics,
        historian: Historian | None = None,
        script: OperatorScript | None = None,
        dispatch: DispatchHook | None = None,
        heartbeat: int = 0,
    ):
        self.core = core
        self.handle = handle
        self.tagio = tagio
        self.cfg = config
        self.metrics = metrics
        self.historian = historian
        self.script = script
        self.dispatch = dispatch
        self.stations = [s.name for s in core.plant.pipeline.stations]
        self.heartbeat = heartbeat
        self.cycle = 0
        self.plant: PlantView | None = None
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="control-numerics")
        self._busy: asyncio.Future | None = None
        self._link_was_up: bool | None = None
        self._coils_written: tuple[bool, ...] | None = None
        self._alarms: dict[str, str] = {}
        self._t_offset = 0.0
        self._t_last: float | None = None
        self._t_last_mono = time.monotonic()
        self._last_view: PlantView | None = None
        self._last_record_ms = math.nan
        self._pending_events: list[Event] = []
        self._resync = True

    # ---------------------------------------------------------------- helpers
    def add_event(self, event: Event) -> None:
        """An event raised outside a cycle (warm restart, operator write): recorded with the next cycle."""
        self._pending_events.append(event)

    def _alarm(self, key: str, active: bool, message: str, t_s: float | None, events: list[Event],
               data=None) -> None:
        if active and key not in self._alarms:
            self._alarms[key] = message
            log.warning("alarm: %s", message, extra={"alarm": key, "t_s": t_s})
            events.append(Event("alarm", message, t_s, data={"alarm": key, **(data or {})}))
        elif not active and key in self._alarms:
            log.info("alarm cleared: %s", self._alarms.pop(key), extra={"alarm": key, "t_s": t_s})
            events.append(Event("alarm_cleared", message, t_s, data={"alarm": key}))

    def _transition_events(self, transitions: tuple[Transition, ...] | list[Transition], events: list[Event]) -> None:
        for tr in transitions:
            log.info("mode %s -> %s: %s (%s)", tr.source, tr.target, tr.reason, tr.by,
                     extra={"from": str(tr.source), "to": str(tr.target), "t_s": tr.t_s})
            events.append(Event("mode_change", f"{tr.source} -> {tr.target}: {tr.reason}", tr.t_s, tr.by,
                                tr.by.split(":", 1)[1] if tr.by.startswith("operator:") else None,
                                {"from": str(tr.source), "to": str(tr.target), "reason": tr.reason}))
            if tr.target == Mode.FALLBACK and tr.source != Mode.FALLBACK:
                self.metrics.fallback_entries += 1

    def _fall_back(self, reason: str, t_s: float, events: list[Event]) -> None:
        """Fall back to 'hold' for a reason only the service sees (link, local mode).

        Goes through the core's own fallback so that the transition is
        published in order with the core's and its healthy-cycle count restarts.
        When the link is down the core's transitions are not collected by a
        step, so they are taken here.
        """
        self.core.fall_back("hold", reason, t_s)
        if not self.tagio.available:
            self._transition_events(list(self.core.take_transitions()), events)

    def core_time(self, plant_time_s: float | None, scheduled_s: float) -> float:
        """The core's time: the plant's in lockstep (kept increasing across a plant restart), else the tick's."""
        if self.cfg.cycle.lockstep and plant_time_s is None:
            return self._t_last if self._t_last is not None else 0.0
        if self.cfg.cycle.lockstep and plant_time_s is not None:
            t = plant_time_s + self._t_offset
            if self._t_last is not None and t <= self._t_last - 1e-9:
                self._t_offset = self._t_last + self.cfg.cycle.cycle_s - plant_time_s
                t = plant_time_s + self._t_offset
        else:
            t = scheduled_s * self.cfg.cycle.time_scale
        self._t_last = t
        self._t_last_mono = time.monotonic()
        return t

    def model_time(self) -> float:
        """The controller's clock between cycles: the last cycle's time, plus the wall time since then
        times the time scale in real time (in lockstep the model time moves only with the steps). [s]"""
        if self._t_last is None:
            return 0.0
        if self.cfg.cycle.lockstep:
            return self._t_last
        return self._t_last + (time.monotonic() - self._t_last_mono) * self.cfg.cycle.time_scale

    def resync_from_plant(self, view: PlantView, t_s: float, events: list[Event]) -> None:
        """Make the core continue from what the plant does now (after a link loss, in local mode)."""
        core = self.core
        if not any(view.running) and any(core.run) and core.modes.mode != Mode.STOPPED:
            core.take_over((0.0,) * len(core.run), (False,) * len(core.run), Mode.STOPPED, t_s)
            events.append(Event("alarm", "no station running on the plant: controller goes to Stopped", t_s,
                                data={"alarm": "plant_stopped"}))
            return
        core.resync(tuple(view.speeds), tuple(view.running))

    # ---------------------------------------------------------------- the stages
    async def _compute(self, readings: dict[str, float | None], t_s: float) -> tuple[CycleResult | None, str]:
        if self._busy is not None and not self._busy.done():
            return None, "compute still busy from an earlier cycle"
        loop = asyncio.get_running_loop()
        fut = loop.run_in_executor(self._executor, self.core.step, readings, t_s)
        done, _ = await asyncio.wait({fut}, timeout=self.cfg.cycle.compute_budget_s)
        if not done:
            self._busy = fut
            return None, f"compute exceeded its {self.cfg.cycle.compute_budget_s:g} s limit"
        try:
            return fut.result(), ""
        except Exception as exc:  # core.step does not raise; if it ever does, the cycle survives it
            log.exception("control core step raised")
            return None, f"core step raised: {exc}"

    def _commands(self, result: CycleResult, healthy: bool, view: PlantView | None) -> dict[str, object]:
        cmd: dict[str, object] = {}
        if healthy:
            for k, name in enumerate(self.stations):
                cmd[station_tag(name, "speed_setpoint")] = float(result.speeds[k])
                if self.cfg.plant.reclaim_remote:
                    cmd[station_tag(name, "mode_request")] = MODE_REMOTE
            cmd["heartbeat"] = next_counter(self.heartbeat)
            if self._coils_written != tuple(result.run):
                for k, name in enumerate(self.stations):
                    cmd[station_tag(name, "run")] = bool(result.run[k])
        if self.cfg.cycle.lockstep and view is not None:
            cmd["step_request"] = next_counter(view.step_ack)
        return cmd

    def _within_limits(self, result: CycleResult) -> bool:
        if not is_finite_speeds(result.speeds):
            return False
        return all(0.0 <= v <= st.speed_max + 1e-12 for v, st in zip(result.speeds, self.core.plant.pipeline.stations,
                                                                      strict=False))

    async def run_once(self, scheduled_s: float, start_lag_s: float = 0.0, overrun: bool = False) -> CycleOutcome:
        cfg = self.cfg
        if self.dispatch is not None:
            self.dispatch.new_window()  # the channel's per-cycle budget: what the dispatch process may cost
        events, self._pending_events = self._pending_events, []
        stages: dict[str, float] = {}
        c0 = time.perf_counter()
        if self._busy is not None and self._busy.done():
            # A step that overran has finished: its speeds were never written; start again from the plant.
            self._busy = None
            self._resync = True

        # 1. read
        link_up = await self.tagio.refresh()
        stages["read"] = time.perf_counter() - c0
        view = PlantView.from_tags(self.tagio, self.stations) if link_up else None
        if view is not None:
            self._last_view = view
        t_s = self.core_time(view.plant_time_s if view else None, scheduled_s)
        if link_up != self._link_was_up:
            if not link_up and self._link_was_up is not None:
                self._alarm("plant_link", True, f"plant link lost: {self.tagio.last_error}", t_s, events)
                if self._busy is None or self._busy.done():
                    self._fall_back("plant link lost", t_s, events)
                self._coils_written = None
            elif link_up:
                self._alarm("plant_link", False, "plant link restored", t_s, events)
                self._resync = True
            self._link_was_up = link_up
        busy = self._busy is not None and not self._busy.done()
        if view is not None and not busy:
            newly_local = False
            for k, name in enumerate(self.stations):
                newly_local |= view.local[k] and f"{name}_local" not in self._alarms
                self._alarm(f"{name}_local", view.local[k], f"{name} in local mode (station watchdog or release)",
                            t_s, events)
                self._alarm(f"{name}_tripped", view.tripped[k], f"{name} tripped", t_s, events)
                self._alarm(f"{name}_cutback", view.cutback[k], f"{name} pressure override or cut-back active",
                            t_s, events)
                self._alarm(f"{name}_stopped_locally", view.stopped_locally[k], f"{name} stopped locally", t_s,
                            events)
            if newly_local:
                self._fall_back("stations in local mode", t_s, events)
            if self._resync or any(view.local):
                self.resync_from_plant(view, t_s, events)
                self._resync = False

        # 2-3. operator side, compute
        result: CycleResult | None = None
        why = "plant link down" if not link_up else ""
        c1 = time.perf_counter()
        if link_up:
            if not busy:
                self.handle.apply_pending(t_s, cfg.cycle.cycle_s)
                if self.script is not None and view is not None:
                    events += [script_event(a, t_s) for a in self.script.apply(self.core, view.plant_time_s, t_s)]
            readings: dict = self.tagio.measurements()
            if view is not None:
                readings.update(view.states(self.stations))  # running, tripped, local mode, cut-back
            result, why = await self._compute(readings, t_s)
            if result is not None and not self._within_limits(result):
                why, result = f"non-finite or out-of-range speeds {result.speeds}", None
        stages["compute"] = time.perf_counter() - c1
        healthy = link_up and result is not None
        self._alarm("compute", bool(link_up and result is None), f"cycle unhealthy: {why}", t_s, events)
        if result is not None:
            self._transition_events(result.transitions, events)
            self._validation_alarms(result, t_s, events)

        # 4. write
        c2 = time.perf_counter()
        wrote = wrote_coils = stepped = False
        if link_up:
            cmd = self._commands(result, healthy, view) if result is not None else (
                {"step_request": next_counter(view.step_ack)} if cfg.cycle.lockstep and view is not None else {})
            if cmd:
                stepped = "step_request" in cmd
                ok = await self.tagio.write(cmd, cfg.plant.step_timeout_s if stepped else None)
                if "heartbeat" in cmd:
                    # Every heartbeat sent is spent, answered or not: a write that timed out here may still
                    # have reached the plant, which refuses a heartbeat it has already accepted.
                    self.heartbeat = int(cmd["heartbeat"])  # type: ignore[call-overload]
                if ok and healthy:
                    wrote = True
                    if any(station_tag(n, "run") in cmd for n in self.stations):
                        wrote_coils = True
                        self._coils_written = tuple(result.run)  # type: ignore[union-attr]
                elif not ok:
                    healthy = False
                    self._coils_written = None
        stages["write"] = time.perf_counter() - c2
        if not wrote:
            self.metrics.writes_skipped += 1

        # 5. publish
        c3 = time.perf_counter()
        if result is not None:
            self.handle.publish(result, overrun)
        if self.dispatch is not None:
            self._publish_dispatch(result, link_up, events)
        stages["publish"] = time.perf_counter() - c3

        # 6. record
        c4 = time.perf_counter()
        self.cycle += 1
        m = self.metrics
        m.cycles = self.cycle
        m.overruns += int(overrun)
        m.unhealthy_cycles += int(not healthy)
        m.mode, m.fallback_kind = str(self.core.modes.mode), self.core.modes.fallback_kind
        m.link_up, m.healthy = link_up, healthy
        m.link_failures = dict(self.tagio.failures)
        self.handle.overruns = m.overruns
        await self._record(t_s, view, result, healthy, link_up, wrote, wrote_coils, overrun, start_lag_s, stages,
                           events, busy)
        stages["record"] = time.perf_counter() - c4
        self._last_record_ms = stages["record"] * 1e3
        total = time.perf_counter() - c0
        budgets = {"read": cfg.cycle.read_budget_s, "compute": cfg.cycle.compute_budget_s,
                   "write": cfg.plant.step_timeout_s if stepped else cfg.cycle.write_budget_s,
                   "publish": cfg.cycle.publish_budget_s, "record": cfg.cycle.record_budget_s}
        for stage, spent in stages.items():
            if spent > budgets[stage]:
                m.stage_over_budget[stage] = m.stage_over_budget.get(stage, 0) + 1
        m.stage_seconds = dict(stages)
        m.observe(total, stages["compute"], start_lag_s)
        m.last_cycle_end = time.monotonic()
        self._send_snapshot(result)
        return CycleOutcome(self.cycle, t_s, healthy, link_up, wrote, result, stages, start_lag_s, overrun)

    def _publish_dispatch(self, result: CycleResult | None, link_up: bool, events: list[Event]) -> None:
        """The dispatch alarms are judged on every cycle (the last result when this one has none); their
        changes are this cycle's events. Nothing here waits for the dispatch process."""
        if self.dispatch is None:
            return
        try:
            self.dispatch.set_plant_link(link_up)
            self.dispatch.publish(result, events)
        except Exception:  # the operators' side must never stop the control cycle
            log.exception("dispatch publish failed")

    def _send_snapshot(self, result: CycleResult | None) -> None:
        """The cycle's snapshot (values, alarms, metrics) to the dispatch process, last: it never waits."""
        if self.dispatch is None:
            return
        v = self._last_view
        states = {} if v is None else {name: {"running": v.running[k], "local_mode": v.local[k],
                                              "tripped": v.tripped[k], "cutback_active": v.cutback[k],
                                              "stopped_locally": v.stopped_locally[k]}
                                       for k, name in enumerate(self.stations)}
        try:
            self.dispatch.end_of_cycle(self.cycle, result, states, sorted(self._alarms))
        except Exception:  # the operators' side must never stop the control cycle
            log.exception("dispatch snapshot failed")

    async def _record(self, t_s, view, result, healthy, link_up, wrote, wrote_coils, overrun, start_lag_s, stages,
                      events, busy) -> None:
        """Historian row and warm-restart state; a failing disk is an alarm, never the end of the cycle.

        The historian keeps what it cannot write in its backlog (it never
        raises); a failing state save is caught here. Either raises an alarm
        (with the next cycle's events), the metrics, readiness and the dispatch
        server's ``HistorianFault``; they clear when writing works again.
        """
        cfg = self.cfg
        save = cfg.state.enabled and self.cycle % cfg.state.every_cycles == 0 and not busy
        h = self.historian
        if h is not None:
            try:
                row = self._row(t_s, view, result, healthy, link_up, wrote, wrote_coils, overrun, start_lag_s,
                                stages, events)
                await h.record(row)
            except Exception as exc:  # never into the cycle
                h.ok, h.error = False, f"{type(exc).__name__}: {exc}"
            m = self.metrics
            m.historian_rows, m.historian_ok, m.historian_backlog = h.rows, h.ok, h.backlog
            m.historian_write_errors, m.historian_dropped_rows = h.write_errors, h.dropped_rows
            waiting = f"{h.backlog} rows waiting"
            self._storage_alarm("historian", h.ok, f"historian cannot write {h.path}: {h.error}; {waiting}"
                                if h.error else f"historian catching up: {waiting}", t_s,
                                {"backlog": h.backlog, "dropped_rows": h.dropped_rows})
        if save:
            try:
                state = capture_state(self.core, t_s, self.heartbeat, view.plant_time_s if view else None)
                if h is not None:
                    await h.run_in_worker(save_state, cfg.state.path, state)
                else:
                    save_state(cfg.state.path, state)
            except Exception as exc:  # disk full, directory removed...: control goes on
                self.metrics.state_save_errors += 1
                self.metrics.state_ok = False
                detail = exc.strerror if isinstance(exc, OSError) and exc.strerror else f"{type(exc).__name__}: {exc}"
                self._storage_alarm("state", False, f"warm-restart state cannot be saved to {cfg.state.path}: "
                                    f"{detail}", t_s)
            else:
                self.metrics.state_ok = True
                self._storage_alarm("state", True, "", t_s)

    def _storage_alarm(self, key: str, ok: bool, message: str, t_s: float, data=None) -> None:
        """Alarm (logged, recorded with the next cycle) and the dispatch server's ``HistorianFault`` for ``key``."""
        self._alarm(key, not ok, message if not ok else f"{key} writing again", t_s, self._pending_events, data)
        if not ok:
            self._alarms[key] = message  # the alarm stays one; its message follows the latest failure
        failing = [k for k in ("historian", "state") if k in self._alarms]
        fault = "; ".join(self._alarms[k] for k in failing)
        if self.dispatch is not None:
            try:
                self.dispatch.set_historian_fault(fault, "+".join(failing))
            except Exception:  # the operators' server must never stop the control cycle
                log.exception("dispatch set_historian_fault failed")

    def _validation_alarms(self, result: CycleResult, t_s: float, events: list[Event]) -> None:
        for tag, why in result.bad.items():
            key = f"bad:{tag}"
            if self._alarms.get(key) != f"{tag}: {why}":
                self._alarms.pop(key, None)
                self._alarm(key, True, f"{tag}: {why}", t_s, events, {"tag": tag, "verdict": why})
        for key in [k for k in self._alarms if k.startswith("bad:") and k[4:] not in result.bad]:
            self._alarm(key, False, f"{key[4:]}: good again", t_s, events)

    def _row(self, t_s, view, result, healthy, link_up, wrote, wrote_coils, overrun, start_lag_s, stages,
             events) -> CycleRow:
        modes = self.core.modes
        d = dict(result.diagnostics) if result is not None else {}
        speeds = result.speeds if result is not None else self.core.applied
        run = result.run if result is not None else self.core.run
        values = {
            "cycle": self.cycle,
            "t_s": t_s,
            "plant_time_s": view.plant_time_s if view else None,
            "step": view.step_ack if view else None,
            "wall_time": time.time(),
            "mode": str(modes.mode),
            "fallback_kind": modes.fallback_kind,
            "reason": modes.reason,
            "status": result.status if result is not None else ("link_down" if not link_up else "compute_failed"),
            "qp_status": str(d.get("qp_status", "")),
            "fallback_rung": float(d.get("fallback_rung", 0) or 0),
            "setpoint_m3_s": self.core.op.setpoint_m3_s,
            "speed_cmd_1": float(speeds[0]),
            "speed_cmd_2": float(speeds[1]),
            "run_1": int(bool(run[0])),
            "run_2": int(bool(run[1])),
            "wrote": int(wrote),
            "wrote_coils": int(wrote_coils),
            "heartbeat": self.heartbeat,
            "healthy": int(healthy),
            "link": "up" if link_up else "down",
            "overrun": int(overrun),
            "start_lag_ms": start_lag_s * 1e3,
            "read_ms": stages["read"] * 1e3,
            "compute_ms": stages["compute"] * 1e3,
            "core_ms": result.compute_ms if result is not None else None,
            "write_ms": stages["write"] * 1e3,
            "publish_ms": stages["publish"] * 1e3,
            "record_ms": self._last_record_ms,
            "flow_estimate_m3_s": _num(d.get("flow_estimate_m3_s")),
            "disturbance_estimate_m3_s": _num(d.get("disturbance_estimate_m3_s")),
            "a_hat": _num(d.get("a_hat")),
            "diagnostics": d,
        }
        snap = self.tagio.snapshot()
        bad = result.bad if result is not None else {}
        meas = {tag: (v, q, s, bad.get(tag, "ok" if result is not None else "not_checked"))
                for tag, (v, q, s) in snap.items()}
        return CycleRow(values, meas, events)

    async def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)


def _num(v) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None
