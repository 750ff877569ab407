"""The operator side of a scenario: its setpoints and its operators' events, applied to the control core.

One loop for the offline study and the lockstep service: both call :meth:`OperatorScript.apply` before the
cycle's step, and each records the returned actions in its own way (the study as transitions, the service as
historian events). The plant's side of a scenario (the oil, transmitter faults, trips, local stops) is the
plant's to play: the study's plant loop or the plant process.
"""

from __future__ import annotations

from dataclasses import dataclass

from controller.core import ControlCore
from oilline.scenarios import CommandEvent, LineupEvent, ManualSpeedEvent, ModeEvent, Scenario

__all__ = ["OperatorEvent", "OperatorScript", "ScriptAction"]

OperatorEvent = ModeEvent | ManualSpeedEvent | CommandEvent | LineupEvent
"""The events of a scenario that are the operators' (the rest are the plant's)."""


@dataclass(frozen=True)
class ScriptAction:
    """One thing the script did to the core, and whether the core took it."""

    kind: str
    """``setpoint`` or the scenario event's kind (``mode``, ``command``, ``lineup``, ``manual_speed``)."""
    what: str
    """What was asked, in words (``auto``, ``manual_speed NPS1 = 0.8``, the line-up change's reason)."""
    accepted: bool
    error: str = ""
    """Why the core refused it."""
    value: float | None = None
    """The setpoint asked for. [m3/s]"""
    command: str = ""
    """The mode or command word of a ``mode`` or ``command`` event."""
    mode: str = ""
    """The core's mode when it was asked."""


class OperatorScript:
    """A scenario's operator events in time order, and its setpoint programme.

    Events before ``from_t_s`` (the plant time when a service started) are history and do not fire again
    after a warm restart. A scenario that starts from rest begins with the operator's ``start`` at 0 s.
    """

    def __init__(self, scenario: Scenario, from_t_s: float, stations: list[str]):
        self.scenario = scenario
        self.stations = [s.lower() for s in stations]
        events: list[OperatorEvent] = [e for e in scenario.events if isinstance(e, OperatorEvent)]
        if scenario.start_from_rest:
            events.insert(0, CommandEvent(t_s=0.0, command="start"))
        self.events = sorted((e for e in events if e.t_s >= from_t_s - 1e-9), key=lambda e: e.t_s)
        self._last_setpoint: float | None = None

    @property
    def done_at_s(self) -> float:
        """Plant time of the scenario's last cycle. [s]"""
        return (self.scenario.cycles - 1) * self.scenario.cycle_s

    def apply(self, core: ControlCore, t_plant: float, t_core: float) -> list[ScriptAction]:
        """The setpoint of ``t_plant`` when it changed, then every event due by then; ``t_core`` is the core's
        clock for the commands. A refusal is an action too: the run goes on, as after an operator's."""
        actions: list[ScriptAction] = []
        sp = self.scenario.setpoint_at(t_plant)
        if sp != self._last_setpoint:
            self._last_setpoint = sp
            if sp != core.op.setpoint_m3_s:
                mode = str(core.modes.mode)
                try:
                    core.set_setpoint(sp)
                    actions.append(ScriptAction("setpoint", f"setpoint = {sp}", True, value=sp, mode=mode))
                except ValueError as exc:
                    actions.append(ScriptAction("setpoint", f"setpoint = {sp}", False, str(exc), value=sp,
                                                mode=mode))
        while self.events and self.events[0].t_s <= t_plant + 1e-9:
            actions.append(self._one(core, self.events.pop(0), t_core))
        return actions

    def _one(self, core: ControlCore, ev: OperatorEvent, t_core: float) -> ScriptAction:
        mode = str(core.modes.mode)
        command: str = ev.mode if isinstance(ev, ModeEvent) else ev.command if isinstance(ev, CommandEvent) else ""
        what = command
        try:
            if command:
                core.command(command, t_core, user="scenario")
            elif isinstance(ev, LineupEvent):
                what = core.apply_lineup(t_core, user="scenario", lineup=ev.stations or None)
            elif isinstance(ev, ManualSpeedEvent):
                what = f"manual_speed {ev.station} = {ev.speed}"
                core.set_manual_speed(self.stations.index(ev.station.lower()), ev.speed)
        except (PermissionError, ValueError) as exc:
            return ScriptAction(ev.kind, what, False, str(exc), command=command, mode=mode)
        return ScriptAction(ev.kind, what, True, command=command, mode=mode)
