"""The built-in scenarios of the 520 km five-station line, the energy of a run, and a trip's own surge.

The runs are the offline study (the lumped plant, the station PLCs, the control core) judged on the plant's
truth; the energy is checked against the pump curves and efficiencies, independently of the pressures the
metric reads.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from controller.settings import load_controller_settings
from oilline.config import G_M_S2, ConfigError, PlantConfig, line_config_path, load_plant_config
from oilline.hydraulics.line import Line
from oilline.hydraulics.steady import steady_point_for_flow
from oilline.scenarios import Scenario, builtin_scenarios, load_scenario, scenario_plant_config
from oilline.signals import station_tag
from oilpipe.study import evaluate, run_scenario

TRUNK = ("trunk-startup", "trunk-viscosity", "trunk-station-trip", "trunk-day")


def test_the_trunk_scenarios_run_on_their_own_line():
    assert set(TRUNK) <= set(builtin_scenarios())
    trunk = load_plant_config(line_config_path("trunk-520"))
    for name in TRUNK:
        sc = load_scenario(name)
        assert sc.plant_config == "lines/trunk-520.toml"
        assert scenario_plant_config(sc) == trunk
    # The study's scenarios stay on the study's line; an explicit config wins over the scenario's.
    assert scenario_plant_config(load_scenario("paper")) == load_plant_config()
    assert scenario_plant_config(load_scenario("trunk-day"), line_config_path("study")) == load_plant_config()


def test_a_scenario_naming_a_missing_line_is_refused_with_its_path():
    sc = Scenario.model_validate({"name": "x", "duration_s": 3600.0, "plant_config": "lines/nowhere.toml"})
    with pytest.raises((ConfigError, FileNotFoundError), match="nowhere.toml"):
        scenario_plant_config(sc)


def _steady(flow: float, seconds: float) -> Scenario:
    return Scenario.model_validate({
        "name": "steady", "duration_s": seconds, "start_from_rest": False,
        "setpoint": [{"t_s": 0.0, "flow_m3_s": flow}],
    })


def _energy_from_pump_curves(rec) -> float:
    """Each running station's head from its pump curve at its true speed and the true flow, over its efficiencies."""
    cfg = rec.plant
    rho = cfg.pipeline.density_kg_m3
    q = rec.column("flow_true_m3_s")
    total_j = 0.0
    for st in cfg.pipeline.stations:
        n = rec.column(station_tag(st.name, "speed"))
        on = rec.column(station_tag(st.name, "running")) > 0.5
        head = np.maximum(st.pump.a0_m * n * n - st.pump.a1_s2_m5 * q * q, 0.0)
        eta = np.array([st.pump.efficiency(float(a), float(b)) for a, b in zip(n, q, strict=True)]) * st.drive_efficiency
        total_j += float(np.sum(np.where(on, rho * G_M_S2 * q * head / eta, 0.0)) * rec.scenario.cycle_s)
    return total_j / 3.6e6


def test_the_energy_of_a_run_is_the_stations_electric_power_over_time():
    cfg = PlantConfig()
    rec = run_scenario(_steady(0.55, 600.0), cfg, load_controller_settings(None), "pid")
    met = evaluate(rec)
    assert met["energy_kwh"] == pytest.approx(_energy_from_pump_curves(rec), rel=1e-6)
    assert met["energy_kwh"] == pytest.approx(sum(met["station_energy_kwh"].values()), rel=1e-12)
    assert set(met["station_energy_kwh"]) == {"NPS1", "NPS2"}
    # Steady operation: the steady point's power for the run's duration, and its specific energy.
    point = steady_point_for_flow(Line.from_config(cfg), 0.55, 4e-6)
    assert met["energy_kwh"] == pytest.approx(sum(point.power_kw) * 600.0 / 3600.0, rel=0.01)
    assert met["delivered_m3"] == pytest.approx(0.55 * 600.0, rel=0.01)
    assert met["specific_energy_kwh_m3"] == pytest.approx(point.specific_energy_kwh_m3, rel=0.01)


@pytest.mark.parametrize("controller", ["pid", "mpc"])
def test_the_energy_optimal_split_saves_on_the_same_run(controller):
    """At 0.605 m3/s on the study's line the energy rule's steady point draws 2 % less than the centre rule's:
    the PID's split map and the MPC's steady target both settle there."""
    cfg = PlantConfig()
    base = load_controller_settings(None)
    runs = {}
    for rule in ("centre", "energy"):
        settings = base.model_copy(update={"split": base.split.model_copy(update={"rule": rule})})
        rec = run_scenario(_steady(0.605, 1200.0), cfg, settings, controller)
        runs[rule] = evaluate(rec)
        assert runs[rule]["limit_violation_cycles"] == 0
    line = Line.from_config(cfg)
    expected = 1.0 - (sum(steady_point_for_flow(line, 0.605, 4e-6, "energy").power_kw)
                      / sum(steady_point_for_flow(line, 0.605, 4e-6, "centre").power_kw))
    saving = 1.0 - runs["energy"]["energy_kwh"] / runs["centre"]["energy_kwh"]
    print(f"saving {saving * 100:.2f} % of {runs['centre']['energy_kwh']:.0f} kWh (steady points: {expected * 100:.2f} %)")
    assert expected > 0.01
    assert saving == pytest.approx(expected, abs=0.003)
    assert runs["energy"]["iae_m3"] < 2.0 * runs["centre"]["iae_m3"] + 0.5


def test_a_station_trip_on_the_trunk_is_replanned_without_a_line_stop_and_its_own_surge_is_counted_apart():
    sc = load_scenario("trunk-station-trip")
    rec = run_scenario(sc, scenario_plant_config(sc), load_controller_settings(None), "pid")
    met = evaluate(rec)
    assert met["limit_violation_cycles"] == 0
    assert met["fallback_cycles"] == 0 and met["sensor_faults_flagged"] == []
    t = rec.column("t_s")
    modes = rec.strings("mode")
    assert set(modes) == {"Auto"}  # no stop, no fallback: the line keeps running
    after = t > 2400.0
    running = {s.name: rec.column(station_tag(s.name, "running")) for s in rec.plant.pipeline.stations}
    assert np.all(running["HPS1"][after] == 1.0) and np.all(running["PS2"][after] == 1.0)
    assert all(np.all(running[n][after] == 0.0) for n in ("PS3", "PS4", "PS5"))
    # Re-planned to the line-up that can: the flow settles at the highest it holds, and the setpoint that no
    # line-up without PS3 reaches is reported as such.
    q = rec.column("flow_true_m3_s")
    assert 1.15 < float(np.mean(q[t > 4800.0])) < 1.26 and np.ptp(q[t > 4800.0]) < 0.01
    assert met["setpoint_unreachable_s"] > 3000.0
    assert met["min_line_pressure_bar"] >= rec.plant.limits.line_pressure_min_bar
    # The trip's run-down raises the upstream discharges faster than the rate limit for a few cycles,
    # while the safety layer holds every speed: counted, and not as the controller's violation.
    assert met["trip_surge_cycles"] >= 1
    assert met["max_pressure_rate_bar_s"] > rec.plant.limits.pressure_rate_max_bar_s
    # The same record with one command raised in the surge: that cycle is the controller's.
    i = int(np.searchsorted(t, 1800.0))
    forged = copy.copy(rec)
    forged.rows = copy.deepcopy(rec.rows)
    forged.rows[i][station_tag("HPS1", "speed_cmd")] += 0.002
    assert evaluate(forged)["limit_violation_cycles"] >= 1


def test_under_the_mpc_the_trip_is_replanned_too_and_the_pid_runs_the_reduced_line_up():
    """The MPC is designed for the whole line-up: on HPS1 + PS2 alone the PID takes over (Fallback), with no
    line stop and no limit broken."""
    sc = load_scenario("trunk-station-trip").model_copy(update={"duration_s": 3000.0})
    rec = run_scenario(sc, scenario_plant_config(sc), load_controller_settings(None), "mpc")
    met = evaluate(rec)
    assert met["limit_violation_cycles"] == 0 and met["sensor_faults_flagged"] == []
    modes = rec.strings("mode")
    t = rec.column("t_s")
    assert set(modes[: int(np.searchsorted(t, 1800.0))]) == {"Auto"}
    assert set(modes[int(np.searchsorted(t, 1800.0)):]) == {"Fallback"}
    assert [tr["reason"] for tr in rec.transitions if tr["to"] == "Fallback"][0].startswith("station PS3 tripped")


def test_the_trunk_viscosity_change_holds_every_limit_and_the_mpc_beats_the_pid():
    """The heavier batch on the 520 km line, 50 min past it (the start-up from rest of a five-station line under
    both controllers: tests/test_n_station_study.py)."""
    sc = load_scenario("trunk-viscosity").model_copy(update={"duration_s": 4800.0})
    met = {}
    for controller in ("pid", "mpc"):
        rec = run_scenario(sc, scenario_plant_config(sc), load_controller_settings(None), controller)
        met[controller] = m = evaluate(rec)
        assert m["limit_violation_cycles"] == 0 and m["sensor_faults_flagged"] == []
        # The heavier batch (+50 %) throws the MPC's estimator out of its innovation bound for a while: the
        # PID holds the line until it has caught up, then the MPC is back in command.
        assert m["fallback_cycles"] <= (60 if controller == "mpc" else 0)
        assert rec.strings("mode")[-1] == "Auto"
        assert m["time_outside_band_s"] == 0.0
        assert m["specific_energy_kwh_m3"] is not None and 2.0 < m["specific_energy_kwh_m3"] < 6.0
    print(f"IAE pid {met['pid']['iae_m3']:.2f} m3, mpc {met['mpc']['iae_m3']:.2f} m3")
    assert met["mpc"]["iae_m3"] < met["pid"]["iae_m3"]
