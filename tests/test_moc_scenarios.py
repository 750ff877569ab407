"""The built-in transient scenarios validate and say what they are meant to test."""

from __future__ import annotations

from oilline.config import PlantConfig
from oilline.scenarios import CommandEvent, StationTripEvent, builtin_scenarios, load_scenario

STATIONS = {s.name for s in PlantConfig().pipeline.stations}


def test_the_moc_scenarios_are_built_in():
    assert {"paper-moc", "pump-trip", "emergency-shutdown"} <= set(builtin_scenarios())


def test_paper_moc_is_the_paper_run_on_the_moc_plant():
    paper, moc = load_scenario("paper"), load_scenario("paper-moc")
    assert paper.plant_model == "lumped" and moc.plant_model == "moc"
    same = {"duration_s", "cycle_s", "startup_s", "start_from_rest", "setpoint", "viscosity", "noise", "events"}
    for field in same:
        assert getattr(moc, field) == getattr(paper, field), field


def test_pump_trip_trips_one_station_in_steady_operation():
    sc = load_scenario("pump-trip")
    assert sc.plant_model == "moc" and not sc.start_from_rest
    trips = [e for e in sc.events if isinstance(e, StationTripEvent)]
    assert len(trips) == 1 and trips[0].station in STATIONS
    assert 0.0 < trips[0].t_s < sc.duration_s - 600.0  # time left to watch the waves settle
    assert sc.setpoint_at(trips[0].t_s) == 0.55


def test_emergency_shutdown_stops_from_steady_operation():
    sc = load_scenario("emergency-shutdown")
    assert sc.plant_model == "moc" and not sc.start_from_rest
    stops = [e for e in sc.events if isinstance(e, CommandEvent) and e.command == "stop"]
    assert len(stops) == 1 and stops[0].t_s < sc.duration_s - 1200.0
