"""The operators' desk in the cycle process: commands, the dispatch alarms, snapshots.

The dispatch OPC UA server runs in its own process (:mod:`.process`);
what it shows and what it may change is decided here, next to the control
core, by :class:`OperatorDesk`:

* :meth:`OperatorDesk.execute` answers one command from the dispatch
  process (start, stop, mode, setpoint, manual speed, ramp rate,
  acknowledge) through the :class:`~controller.service.handle.ControllerHandle`:
  the state, range and rate checks and the audit happen here, so the
  answer (``{"code": "Good" | "Bad...", ...}``) is the status code the
  OPC UA client gets. The role and type checks of the request itself stay
  in the dispatch process.
* :meth:`OperatorDesk.publish` evaluates the dispatch alarms
  (:mod:`controller.service.dispatch.alarms`) on each cycle's result. The
  alarm book lives here: a restarted dispatch process shows the same
  conditions, acknowledged or not, and every change of an alarm (active,
  cleared, escalated, acknowledged) is written to the service historian as
  a ``dispatch_alarm`` event with the cycle.
* :meth:`OperatorDesk.snapshot` is what crosses the channel each cycle:
  the result's values, the operator state, the alarms, the metrics.

Nothing here waits for the dispatch process.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

from controller.core import ControlCore, CycleResult
from controller.modes import Mode
from controller.service.dispatch.alarms import AlarmBook, AlarmEvaluator
from controller.service.dispatch.config import DispatchConfig
from controller.service.handle import ControllerHandle, RequestRefused
from controller.service.historian import Event
from oilline.config import PlantConfig

__all__ = ["OperatorDesk", "result_doc", "MODE_COMMANDS"]

MODE_COMMANDS = ("start", "stop", "auto", "manual", "fallback")
_ACK_CODES = {"ok": "Good", "event_id": "BadEventIdUnknown", "already": "BadConditionBranchAlreadyAcked",
              "unknown": "BadNodeIdUnknown"}
_DIAG = ("flow_estimate_m3_s", "disturbance_estimate_m3_s", "a_hat", "qp_status", "setpoint_unreachable",
         "lineup", "lineup_advice", "lineup_ranges", "lineup_change")


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def result_doc(res: CycleResult) -> dict[str, Any]:
    """The parts of a cycle's result the dispatch process shows (JSON-ready)."""
    pv = res.pv
    diag: dict[str, Any] = {}
    for k in _DIAG:
        v = res.diagnostics.get(k)
        diag[k] = v if isinstance(v, str | bool) else _num(v)
    return {
        "t_s": res.t_s, "mode": str(res.mode), "fallback_kind": res.fallback_kind, "reason": res.reason,
        "status": res.status, "setpoint": res.setpoint_m3_s, "speeds": [float(v) for v in res.speeds],
        "run": [bool(r) for r in res.run],
        "pv": {"flow": _num(pv.flow_m3_s), "flow_ok": pv.flow_ok, "speeds": [_num(v) for v in pv.speeds],
               "suction": [_num(v) for v in pv.suction_bar], "discharge": [_num(v) for v in pv.discharge_bar]},
        "bad": dict(res.bad), "diag": diag, "compute_ms": _num(res.compute_ms),
    }


class OperatorDesk:
    """Commands, dispatch alarms and snapshots of one control core (cycle process)."""

    def __init__(self, core: ControlCore, handle: ControllerHandle, plant: PlantConfig, config: DispatchConfig,
                 model_clock: Callable[[], float], event_sink: Callable[[Event], None]):
        self.core = core
        self.handle = handle
        self.plant = plant
        self.config = config
        self.event_sink = event_sink
        """Where the alarm events raised between two cycles (acknowledgements) go: the next cycle's events."""
        handle.setpoint_min_interval_s = config.commands.setpoint_min_interval_s
        handle.clock = model_clock
        self.evaluator = AlarmEvaluator(plant, config.alarms)
        self.book = AlarmBook(list(self.evaluator.defs))
        self.link_ok = True
        self.historian_fault = ""
        self.historian_cause = ""
        self.results: Counter[str] = Counter()
        self.ready = True
        """False until the service has taken the plant over: commands are refused (BadInvalidState) until then."""
        self.stations = [s.name for s in plant.pipeline.stations[:2]]

    # ------------------------------------------------------------------ the cycle's hooks
    def set_plant_link(self, ok: bool) -> None:
        self.link_ok = bool(ok)

    def set_historian_fault(self, message: str, cause: str = "") -> None:
        """``message`` for the operators ("" when every store writes); ``cause``: which stores fail."""
        self.historian_fault = str(message or "")
        self.historian_cause = str(cause or "") if self.historian_fault else ""

    def publish(self, result: CycleResult | None, events: list[Event]) -> None:
        """Evaluate the dispatch alarms on this cycle's result (the last one while the link is down)."""
        res = result if result is not None else self.handle.latest
        if res is None:
            return
        verdicts = self.evaluator.evaluate(res, self.book.levels(), self.link_ok, self.historian_fault,
                                           self.historian_cause)
        for name in self.book.update(verdicts, time.time()):
            s = self.book.states[name]
            s.new_event()
            what = "active" if s.active else "cleared"
            events.append(self._event(name, what, res.t_s))

    def _event(self, name: str, transition: str, t_s: float | None, user: str | None = None) -> Event:
        s, d = self.book.states[name], self.evaluator.defs[name]
        text = s.message if transition != "acknowledged" else f"{name} acknowledged: {s.comment}".rstrip(": ")
        return Event("dispatch_alarm", f"{name} {transition}: {text}" if transition != "acknowledged" else text,
                     t_s, "dispatch", user,
                     {"alarm": name, "transition": transition, "condition_class": d.condition_class,
                      "source": d.source, **s.to_doc()})

    # ------------------------------------------------------------------ commands
    def execute(self, doc: dict[str, Any]) -> dict[str, Any]:
        """One command from the dispatch process; the answer carries the OPC UA status code."""
        out = self._execute(doc)
        self.results["accepted" if out["code"] == "Good" else "refused"] += 1
        return out

    def _execute(self, doc: dict[str, Any]) -> dict[str, Any]:
        op = doc.get("op")
        user = str(doc.get("user") or "unknown")[:64]
        h = self.handle
        if not self.ready:
            return {"code": "BadInvalidState", "message": "the controller has not taken the plant over yet"}
        try:
            if op == "command":
                command = doc.get("command")
                if command not in MODE_COMMANDS:
                    return {"code": "BadInvalidArgument", "message": f"unknown command {command!r}"}
                h.request(command, user)
                if command == "manual":
                    self._seed_manual_speeds(user)
                return {"code": "Good"}
            if op == "setpoint":
                value = doc.get("value")
                h.set_setpoint(value, user)
                return {"code": "Good", "target": float(value)}
            if op == "manual_speed":
                k, value = int(doc["station"]), doc.get("value")
                if not 0 <= k < len(self.core.plant.pipeline.stations):
                    return {"code": "BadNodeIdUnknown", "message": f"no station {k}"}
                if h.mode != Mode.MANUAL:
                    msg = f"manual speeds only in Manual, not {h.mode}"
                    h.audit(user, f"manual_speed[{k}]", value, False, f"BadInvalidState: {msg}")
                    return {"code": "BadInvalidState", "message": msg}
                h.set_manual_speed(k, value, user)
                return {"code": "Good"}
            if op == "lineup":
                stations = [str(n)[:32] for n in (doc.get("stations") or [])][:16]
                return self._apply_lineup(user, stations)
            if op == "ramp_rate":
                value = doc.get("value")
                hi = self.config.commands.ramp_rate_max_m3_s_per_min
                if isinstance(value, bool) or not isinstance(value, int | float) or not 0.0 < value <= hi:
                    msg = f"ramp rate outside (0, {hi}] m3/s/min"
                    h.audit(user, "ramp_rate", value, False, f"BadOutOfRange: {msg}")
                    return {"code": "BadOutOfRange", "message": msg}
                old = h.setpoint_rate_m3_s_per_min
                h.setpoint_rate_m3_s_per_min = float(value)
                h.audit(user, "ramp_rate", value, True, f"was {old}")
                return {"code": "Good"}
            if op == "ack":
                return self._acknowledge(user, str(doc.get("name", "")), doc.get("event_id"),
                                         str(doc.get("comment", ""))[:512])
            if op == "ack_all":
                names = self.book.unacknowledged()
                for name in names:
                    self.book.acknowledge(name, None, user, "AcknowledgeAll")
                    self.book.states[name].new_event()
                    h.audit(user, f"acknowledge {name}", "AcknowledgeAll", True)
                    self.event_sink(self._event(name, "acknowledged", None, user))
                if not names:
                    h.audit(user, "acknowledge all", 0, True, "nothing to acknowledge")
                return {"code": "Good", "count": len(names),
                        "alarms": {n: self.book.states[n].to_doc() for n in names}}
        except RequestRefused as exc:  # the handle audited it
            return {"code": exc.code, "message": str(exc)}
        except (KeyError, TypeError, ValueError) as exc:
            return {"code": "BadInvalidArgument", "message": f"malformed {op} command: {exc}"}
        return {"code": "BadInvalidArgument", "message": f"unknown operation {op!r}"}

    def _apply_lineup(self, user: str, stations: list[str]) -> dict[str, Any]:
        """Between cycles (the desk runs in the cycle process): the change starts from the last cycle's time
        and is planned from then on; refused with the core's reason when it cannot start."""
        h = self.handle
        what = "+".join(stations) or "advised"
        latest = h.latest
        if latest is None:
            h.audit(user, "apply line-up", what, False, "BadInvalidState: no cycle yet")
            return {"code": "BadInvalidState", "message": "no cycle yet"}
        try:
            change = self.core.apply_lineup(float(latest.t_s), user=user, lineup=stations or None)
        except PermissionError as exc:
            h.audit(user, "apply line-up", what, False, f"BadInvalidState: {exc}")
            return {"code": "BadInvalidState", "message": str(exc)}
        h.audit(user, "apply line-up", what, True, change)
        return {"code": "Good", "change": change}

    def _acknowledge(self, user: str, name: str, event_id: Any, comment: str) -> dict[str, Any]:
        try:
            eid = bytes.fromhex(event_id) if isinstance(event_id, str) and event_id else None
        except ValueError:
            eid = b"?"
        if eid is None:
            eid = b"?"  # Acknowledge always names an event
        outcome = self.book.acknowledge(name, eid, user, comment)
        code = _ACK_CODES[outcome]
        if outcome != "ok":
            self.handle.audit(user, f"acknowledge {name}", event_id, False, f"{code}: {outcome}")
            return {"code": code, "message": outcome}
        s = self.book.states[name]
        s.new_event()
        self.handle.audit(user, f"acknowledge {name}", comment, True)
        self.event_sink(self._event(name, "acknowledged", None, user))
        return {"code": "Good", "alarms": {name: s.to_doc()}}

    def _seed_manual_speeds(self, user: str) -> None:
        """Enter Manual at the speeds running now (the core keeps the manual speeds of an earlier
        Manual period and only seeds them the first time; these requests follow the mode request)."""
        core = self.core
        for k, speed in enumerate(core.applied):
            st = core.plant.pipeline.stations[k]
            if st.speed_min <= speed <= st.speed_max:
                self.handle.set_manual_speed(k, speed, user)

    # ------------------------------------------------------------------ what the dispatch process shows
    def static(self) -> dict[str, Any]:
        """What the address space is built from (sent once per dispatch process)."""
        core = self.core
        tuning = core.pid.tuning
        return {
            "ranges": {k: [float(lo), float(hi)] for k, (lo, hi) in dict(core.validator.ranges).items()},
            "cycle_s": float(core.cycle_s), "operating": core.operating_name, "pid_kc": float(tuning.kc),
            "pid_ti_s": float(tuning.ti_s),
            "setpoint_min_interval_s": float(self.config.commands.setpoint_min_interval_s),
        }

    def snapshot(self, cycle: int, result: CycleResult | None) -> dict[str, Any]:
        """The dispatch part of a snapshot (the service adds metrics, station states, channel figures)."""
        h, core = self.handle, self.core
        res = result if result is not None else h.latest
        manual = core.op.manual_speeds if core.modes.mode == Mode.MANUAL else None
        return {
            "cycle": cycle, "wall": time.time(), "link_up": self.link_ok,
            "res": result_doc(res) if res is not None else None,
            "mode": str(core.modes.mode), "setpoint": float(core.op.setpoint_m3_s),
            "setpoint_target": h.setpoint_target, "manual": list(manual) if manual else None,
            "ramp_rate": float(h.setpoint_rate_m3_s_per_min), "cycle_count": int(h.cycle_count),
            "overruns": int(h.overruns), "last_cycle_ms": float(h.last_cycle_ms),
            "alarms": {n: s.to_doc() for n, s in self.book.states.items()},
            "stations": self.stations,
        }
