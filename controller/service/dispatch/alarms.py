"""Dispatch alarms: what is wrong this cycle, and each alarm's active / acknowledged state.

Pure logic, no OPC UA: :class:`AlarmEvaluator` turns a cycle's result into
one :class:`Verdict` per alarm; :class:`AlarmBook` keeps the state of each
alarm (active, acknowledged, severity, level) and says which changed, so the
server fires one event per change. An alarm that clears while
unacknowledged stays retained until an operator acknowledges it.

=========================  ====================================================  =========
alarm                      active when                                           severity
=========================  ====================================================  =========
<NPS>DischargePressureHigh discharge >= p_max - margin (High), >= p_max (HighHigh)  600/900
<NPS>DifferentialHigh      discharge - suction >= dp_max - margin / >= dp_max     600/900
<NPS>SuctionPressureLow    running and suction <= p_min + margin / <= p_min       600/900
FlowOutOfBand              Auto/Fallback and |flow - active setpoint| > band       500
                           for longer than the delay
SetpointUnreachable        the controller reports the setpoint cannot be held     600
FallbackActive             mode Fallback (hold: 800)                              700
PlantLinkLost              the service reports the link down, or every tag is     900
                           missing this cycle
SensorBad                  a signal fails validation for N cycles in a row        500
HistorianFault             the service reports its historian or warm-restart      700
                           state cannot be written
=========================  ====================================================  =========

A pressure that is itself flagged bad is not judged: the alarm keeps its
state (SensorBad tells about the signal). Clearing needs the value back past
the threshold by ``HYSTERESIS_BAR``.
"""

from __future__ import annotations

import uuid
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the dispatch process does not import the numerics
    from controller.core import CycleResult
from controller.modes import Mode
from controller.service.dispatch.config import AlarmConfig
from oilline.config import PlantConfig

__all__ = ["AlarmDef", "Verdict", "AlarmState", "AlarmEvaluator", "AlarmBook", "alarm_definitions"]

HYSTERESIS_BAR = 0.2
KNOWN_EVENT_IDS = 32
SEV_HIGH, SEV_HIGHHIGH = 600, 900


@dataclass(frozen=True)
class AlarmDef:
    name: str
    source: str
    """Path below Pipeline of the variable the alarm is about."""
    kind: str
    """``limit`` (levels High/HighHigh or Low/LowLow, with limits) or ``discrete``."""
    condition_class: str
    """``process`` or ``system``."""
    description: str
    limits: dict[str, float] = field(default_factory=dict)
    """For limit alarms: HighLimit/HighHighLimit or LowLimit/LowLowLimit. [unit of the source]"""


@dataclass(frozen=True)
class Verdict:
    active: bool
    severity: int = 0
    message: str = ""
    level: str = ""
    cause: str = ""
    """What is wrong, in words that change only when the fault does (the message's numbers change every
    cycle): a new cause is a new event, so the condition's Message names it (a store failing besides another)."""


KEEP = None  # an evaluator's "no judgement this cycle"


def alarm_definitions(plant: PlantConfig, cfg: AlarmConfig) -> list[AlarmDef]:
    lim = plant.limits
    defs: list[AlarmDef] = []
    dp_max = lim.station_dp_max_mpa * 10.0
    for st in plant.pipeline.stations[:2]:
        p = f"Stations/{st.name}"
        defs.append(AlarmDef(f"{st.name}DischargePressureHigh", f"{p}/DischargePressure", "limit", "process",
                             f"{st.name} discharge pressure near or above the line maximum",
                             {"HighLimit": lim.pressure_max_bar - cfg.pressure_margin_bar,
                              "HighHighLimit": lim.pressure_max_bar}))
        defs.append(AlarmDef(f"{st.name}DifferentialHigh", f"{p}/DischargePressure", "limit", "process",
                             f"{st.name} station differential pressure near or above its maximum",
                             {"HighLimit": dp_max - cfg.dp_margin_bar, "HighHighLimit": dp_max}))
        if st.suction_pressure_min_bar is not None:
            defs.append(AlarmDef(f"{st.name}SuctionPressureLow", f"{p}/SuctionPressure", "limit", "process",
                                 f"{st.name} suction pressure near or below its minimum while running",
                                 {"LowLimit": st.suction_pressure_min_bar + cfg.suction_margin_bar,
                                  "LowLowLimit": st.suction_pressure_min_bar}))
    defs += [
        AlarmDef("FlowOutOfBand", "Flow", "discrete", "process", "flow outside its band around the setpoint"),
        AlarmDef("SetpointUnreachable", "FlowSetpoint", "discrete", "process",
                 "the controller cannot hold the setpoint within the limits"),
        AlarmDef("FallbackActive", "ControlState", "discrete", "process", "the controller is in Fallback"),
        AlarmDef("PlantLinkLost", "PlantLinkOk", "discrete", "system", "no tags from the plant"),
        AlarmDef("SensorBad", "BadSignals", "discrete", "system", "a measurement fails validation"),
        AlarmDef("HistorianFault", "ControllerStatus", "discrete", "system",
                 "the controller's historian or warm-restart state cannot be written (control goes on)"),
    ]
    return defs


def _high(value: float, d: AlarmDef, was: str, what: str, unit: str) -> Verdict:
    hh, h = d.limits["HighHighLimit"], d.limits["HighLimit"]
    hyst = HYSTERESIS_BAR
    if value >= hh or (was == "HighHigh" and value >= hh - hyst):
        return Verdict(True, SEV_HIGHHIGH, f"{what} {value:.2f} {unit} at or above the limit {hh:g} {unit}", "HighHigh")
    if value >= h or (was and value >= h - hyst):
        return Verdict(True, SEV_HIGH, f"{what} {value:.2f} {unit} near the limit {hh:g} {unit}", "High")
    return Verdict(False)


def _low(value: float, d: AlarmDef, was: str, what: str, unit: str) -> Verdict:
    ll, low = d.limits["LowLowLimit"], d.limits["LowLimit"]
    hyst = HYSTERESIS_BAR
    if value <= ll or (was == "LowLow" and value <= ll + hyst):
        return Verdict(True, SEV_HIGHHIGH, f"{what} {value:.2f} {unit} at or below the limit {ll:g} {unit}", "LowLow")
    if value <= low or (was and value <= low + hyst):
        return Verdict(True, SEV_HIGH, f"{what} {value:.2f} {unit} near the limit {ll:g} {unit}", "Low")
    return Verdict(False)


class AlarmEvaluator:
    """One verdict per alarm and cycle; ``None`` for "not judged, keep the state"."""

    def __init__(self, plant: PlantConfig, cfg: AlarmConfig):
        self.plant, self.cfg = plant, cfg
        self.defs = {d.name: d for d in alarm_definitions(plant, cfg)}
        self._out_of_band_since: float | None = None
        self._bad_cycles: dict[str, int] = {}

    def evaluate(self, res: CycleResult, levels: dict[str, str], link_ok: bool,
                 historian_fault: str = "", historian_cause: str = "") -> dict[str, Verdict | None]:
        """``levels``: each alarm's current level ("" when inactive), for the hysteresis;
        ``historian_fault``: what the service cannot write ("" when it can); ``historian_cause``: which of its
        stores fail (``historian``, ``state``), whose change is a new event."""
        out: dict[str, Verdict | None] = {}
        pv, bad = res.pv, res.bad
        for k, st in enumerate(self.plant.pipeline.stations[:2]):
            tag = st.name.lower()
            dis_bad = f"{tag}_discharge_pressure_bar" in bad
            suc_bad = f"{tag}_suction_pressure_bar" in bad
            name = f"{st.name}DischargePressureHigh"
            out[name] = KEEP if dis_bad else _high(pv.discharge_bar[k], self.defs[name], levels.get(name, ""),
                                                   f"{st.name} discharge", "bar")
            name = f"{st.name}DifferentialHigh"
            out[name] = KEEP if dis_bad or suc_bad else _high(
                pv.discharge_bar[k] - pv.suction_bar[k], self.defs[name], levels.get(name, ""),
                f"{st.name} differential", "bar")
            name = f"{st.name}SuctionPressureLow"
            if name in self.defs:
                running = res.run[k] and pv.speeds[k] > 0.0 and res.mode not in (Mode.STOPPED, Mode.STOPPING)
                out[name] = (KEEP if suc_bad else
                             _low(pv.suction_bar[k], self.defs[name], levels.get(name, ""), f"{st.name} suction", "bar")
                             if running else Verdict(False))
        out["FlowOutOfBand"] = self._flow_band(res)
        d = res.diagnostics
        unreachable = res.status == "setpoint_unreachable" or bool(d.get("setpoint_unreachable", False))
        out["SetpointUnreachable"] = (
            Verdict(True, 600, f"setpoint {res.setpoint_m3_s:.3f} m3/s cannot be held within the limits")
            if unreachable else Verdict(False))
        if res.mode == Mode.FALLBACK:
            sev = 800 if res.fallback_kind == "hold" else 700
            out["FallbackActive"] = Verdict(True, sev, f"Fallback ({res.fallback_kind or 'pid'}): {res.reason}")
        else:
            out["FallbackActive"] = Verdict(False)
        everything_missing = bool(bad) and all(r == "missing" for r in bad.values()) and len(bad) >= len(
            self._measured_tags())
        lost = not link_ok or everything_missing
        out["PlantLinkLost"] = Verdict(True, 900, "no tags from the plant: the controller holds its commands") \
            if lost else Verdict(False)
        for tag in list(self._bad_cycles):
            if tag not in bad:
                del self._bad_cycles[tag]
        for tag in bad:
            self._bad_cycles[tag] = self._bad_cycles.get(tag, 0) + 1
        persistent = sorted(t for t, n in self._bad_cycles.items() if n >= self.cfg.sensor_bad_delay_cycles)
        if persistent and not lost:  # a lost link is one alarm, not one per signal
            out["SensorBad"] = Verdict(True, 500, "bad signals: " + ", ".join(f"{t} ({bad[t]})" for t in persistent))
        else:
            out["SensorBad"] = Verdict(False)
        out["HistorianFault"] = Verdict(True, 700, historian_fault, cause=historian_cause) \
            if historian_fault else Verdict(False)
        return out

    def _measured_tags(self) -> list[str]:
        names = ["flow_m3_s"]
        for s in self.plant.pipeline.stations:
            p = s.name.lower()
            names += [f"{p}_suction_pressure_bar", f"{p}_discharge_pressure_bar", f"{p}_speed"]
        return names

    def _flow_band(self, res: CycleResult) -> Verdict | None:
        if res.mode not in (Mode.AUTO, Mode.FALLBACK):
            self._out_of_band_since = None
            return Verdict(False)
        if not res.pv.flow_ok:
            return KEEP
        sp = res.setpoint_m3_s
        band = self.cfg.flow_band_fraction * max(sp, 1e-3)
        err = res.pv.flow_m3_s - sp
        if abs(err) <= band:
            self._out_of_band_since = None
            return Verdict(False)
        if self._out_of_band_since is None:
            self._out_of_band_since = res.t_s
        if res.t_s - self._out_of_band_since >= self.cfg.flow_band_delay_s:
            return Verdict(True, 500, f"flow {res.pv.flow_m3_s:.3f} m3/s is {err * 1e3:+.0f} l/s off the setpoint "
                                      f"{sp:.3f} m3/s for {res.t_s - self._out_of_band_since:.0f} s")
        return Verdict(False)


@dataclass
class AlarmState:
    name: str
    active: bool = False
    acked: bool = True
    severity: int = 0
    level: str = ""
    message: str = ""
    cause: str = ""
    changed_wall: float = 0.0
    event_id: bytes | None = None
    """EventId of the last event fired for this alarm: what an Acknowledge must name."""
    acked_by: str = ""
    comment: str = ""
    known_ids: deque = field(default_factory=lambda: deque(maxlen=KNOWN_EVENT_IDS))
    """EventIds of this alarm's recent events: an Acknowledge naming one of them after the alarm was
    acknowledged is BadConditionBranchAlreadyAcked, not BadEventIdUnknown."""
    last_severity: int = 0
    """Severity of the event before the last one (LastSeverity of the condition)."""
    severity_of_last_event: int = 0

    @property
    def retain(self) -> bool:
        return self.active or not self.acked

    def new_event(self) -> bytes:
        """A fresh EventId for the event about to be fired for this state."""
        self.last_severity = self.severity_of_last_event or max(1, self.severity)
        self.event_id = uuid.uuid4().bytes
        self.known_ids.append(self.event_id)
        self.severity_of_last_event = max(1, self.severity)
        return self.event_id

    def to_doc(self) -> dict[str, Any]:
        return {"active": self.active, "acked": self.acked, "severity": max(1, self.severity),
                "last_severity": self.last_severity or max(1, self.severity), "level": self.level,
                "message": self.message, "changed_wall": self.changed_wall,
                "event_id": self.event_id.hex() if self.event_id else "", "acked_by": self.acked_by,
                "comment": self.comment, "retain": self.retain}


class AlarmBook:
    """State of every alarm; ``update`` returns the names whose state changed (each needs an event)."""

    def __init__(self, names: list[str]):
        self.states = {n: AlarmState(n) for n in names}

    def levels(self) -> dict[str, str]:
        return {n: s.level for n, s in self.states.items()}

    def update(self, verdicts: dict[str, Verdict | None], wall: float) -> list[str]:
        changed: list[str] = []
        for name, v in verdicts.items():
            if v is None:
                continue
            s = self.states[name]
            if v.active and (not s.active or v.level != s.level or v.severity > s.severity or v.cause != s.cause):
                s.active, s.acked, s.acked_by, s.comment = True, False, "", ""
                s.severity, s.level, s.message, s.changed_wall = v.severity, v.level, v.message, wall
                s.cause = v.cause
                changed.append(name)
            elif v.active:
                s.message = v.message  # same state, fresher numbers: no new event
            elif s.active:
                s.active, s.level, s.cause, s.changed_wall = False, "", "", wall
                s.message = f"{name} cleared"
                changed.append(name)
        return changed

    def acknowledge(self, name: str, event_id: bytes | None, user: str, comment: str = "") -> str:
        """``ok``, ``unknown`` (no such alarm), ``event_id`` (not the latest event), or ``already``."""
        s = self.states.get(name)
        if s is None:
            return "unknown"
        if event_id is not None and event_id not in s.known_ids:
            return "event_id"
        if s.acked:
            return "already"
        if event_id is not None and event_id != s.event_id:
            return "event_id"  # an older event of a condition that changed since: name the latest
        s.acked, s.acked_by, s.comment = True, user, comment
        return "ok"

    def unacknowledged(self) -> list[str]:
        return [n for n, s in self.states.items() if not s.acked]
