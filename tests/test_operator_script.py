"""The operator side of a scenario (controller/script.py), the one loop of the study and the lockstep
service: what it applies when, what a refusal gives, and that a warm restart does not replay history.
On a real control core, in-process."""

from __future__ import annotations

from controller.core import ControlCore
from controller.modes import Mode
from controller.script import OperatorScript
from controller.settings import ControllerSettings
from oilline.config import PlantConfig
from oilline.scenarios import (
    CommandEvent,
    LineupEvent,
    ManualSpeedEvent,
    ModeEvent,
    Scenario,
    SensorFaultEvent,
    SetpointStep,
)

PLANT = PlantConfig()
STATIONS = [s.name for s in PLANT.pipeline.stations]


def _core(setpoint: float = 0.55) -> ControlCore:
    return ControlCore(PLANT, ControllerSettings(), 2.0, setpoint, 600.0, operating="pid")


def _scenario(**kw) -> Scenario:
    base = dict(name="script", duration_s=1200.0, startup_s=600.0)
    return Scenario(**(base | kw))


def test_a_start_from_rest_begins_with_the_operators_start_then_the_events_in_time_order():
    sc = _scenario(events=(ModeEvent(t_s=0.0, mode="manual"),
                           SensorFaultEvent(t_s=10.0, tag="flow_m3_s", fault="spike", magnitude=0.1),
                           CommandEvent(t_s=900.0, command="stop")))
    core = _core()
    script = OperatorScript(sc, 0.0, STATIONS)
    first = script.apply(core, 0.0, 0.0)
    # The start is the first thing at 0 s, whatever else the scenario puts there; the plant's events
    # (a transmitter fault) are not the script's.
    assert [(a.kind, a.what, a.accepted) for a in first][0] == ("command", "start", True)
    assert core.modes.mode == Mode.STARTING
    # Manual during the start-up is refused by the mode machine: recorded, not raised, the run goes on.
    assert [(a.kind, a.command, a.accepted) for a in first[1:]] == [("mode", "manual", False)]
    assert first[1].error and first[1].mode == str(Mode.STARTING)
    assert script.apply(core, 2.0, 2.0) == []
    assert [e.kind for e in script.events] == ["command"]
    stop = script.apply(core, 900.0, 900.0)
    assert [(a.kind, a.command) for a in stop] == [("command", "stop")]
    assert script.events == []


def test_the_setpoint_is_applied_when_the_programme_changes_and_a_bad_one_is_refused():
    sc = _scenario(start_from_rest=False, setpoint=(SetpointStep(t_s=0.0, flow_m3_s=0.55),
                                                    SetpointStep(t_s=100.0, flow_m3_s=0.60),
                                                    SetpointStep(t_s=200.0, flow_m3_s=3.0)))
    core = _core(0.55)
    script = OperatorScript(sc, 0.0, STATIONS)
    assert script.apply(core, 0.0, 0.0) == []  # the core starts at the programme's first setpoint
    assert script.apply(core, 98.0, 98.0) == []
    step = script.apply(core, 100.0, 100.0)
    assert [(a.kind, a.value, a.accepted) for a in step] == [("setpoint", 0.60, True)]
    assert core.op.setpoint_m3_s == 0.60
    assert script.apply(core, 102.0, 102.0) == []  # once, not every cycle
    bad = script.apply(core, 200.0, 200.0)
    assert [(a.kind, a.value, a.accepted) for a in bad] == [("setpoint", 3.0, False)]
    assert "outside" in bad[0].error
    assert core.op.setpoint_m3_s == 0.60  # the refused value never reached the core
    assert script.apply(core, 202.0, 202.0) == []  # and is not asked again every cycle


def test_manual_speeds_and_a_lineup_are_checked_by_the_core():
    sc = _scenario(start_from_rest=False, events=(
        ModeEvent(t_s=10.0, mode="manual"),
        ManualSpeedEvent(t_s=12.0, station=STATIONS[0].lower(), speed=0.80),
        ManualSpeedEvent(t_s=14.0, station="NPS9", speed=0.80),
        ManualSpeedEvent(t_s=16.0, station=STATIONS[1], speed=1.90),
        LineupEvent(t_s=18.0),
    ))
    core = _core(0.55)
    core.take_over((0.83, 0.52), (True, True), Mode.AUTO, 0.0)
    script = OperatorScript(sc, 0.0, STATIONS)
    got = [a for t in (10.0, 12.0, 14.0, 16.0, 18.0) for a in script.apply(core, t, t)]
    assert [(a.kind, a.accepted) for a in got] == [("mode", True), ("manual_speed", True), ("manual_speed", False),
                                                   ("manual_speed", False), ("lineup", False)]
    assert core.op.manual_speeds[0] == 0.80
    assert core.op.manual_speeds[1] != 1.90  # above the station's speed range: refused
    assert "outside" in got[3].error
    assert "needs the line in operation" in got[4].error  # no line-up change in Manual
    assert got[4].mode == str(Mode.MANUAL)


def test_a_warm_restart_does_not_replay_what_happened_before_it():
    sc = _scenario(events=(ModeEvent(t_s=700.0, mode="fallback"), ModeEvent(t_s=800.0, mode="auto")))
    script = OperatorScript(sc, 750.0, STATIONS)  # the service came back at 750 s of plant time
    assert [(e.kind, e.mode) for e in script.events] == [("mode", "auto")]  # no start, no fallback again
