"""Closed loop on lines of 1, 3 and 5 stations: the PID baseline and the MPC through start-up, operation and stop.

Each line's operating points come from its physics (the feasible range of the whole line at both of the
run's viscosities), the run is the offline study (the lumped plant, the station PLCs, the control core with
its validation, cross-check, safety layer and start/stop plans), and it is judged on the plant's truth.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_steady_n_stations import _line_five, _line_one, _line_three

from controller.settings import load_controller_settings
from controller.split import SplitMap
from controller.startup import startup_plan, stop_plan
from oilline.config import PlantConfig
from oilline.hydraulics.line import Line
from oilline.hydraulics.steady import feasible_flow_range
from oilline.scenarios import Scenario
from oilline.signals import station_tag
from oilpipe.study import evaluate, run_scenario

LINES = {1: _line_one, 3: _line_three, 5: _line_five}
NU_A, NU_B = 4e-6, 5e-6


def _config(line: Line) -> PlantConfig:
    return PlantConfig(pipeline=line.pipeline, limits=line.limits, numerics=line.numerics)


def _scenario(line: Line) -> Scenario:
    """Start-up from rest to 40 % of the range both viscosities share, the oil thickens, a step to 70 %, a stop."""
    lo = max(feasible_flow_range(line, NU_A)[0], feasible_flow_range(line, NU_B)[0])
    hi = min(feasible_flow_range(line, NU_A)[1], feasible_flow_range(line, NU_B)[1])
    return Scenario.model_validate({
        "name": f"line-{len(line.pipeline.stations)}", "duration_s": 6000.0, "startup_s": 2400.0,
        "setpoint": [{"t_s": 0.0, "flow_m3_s": lo + 0.4 * (hi - lo)}, {"t_s": 3600.0, "flow_m3_s": lo + 0.7 * (hi - lo)}],
        "viscosity": [{"t_s": 0.0, "m2_s": NU_A}, {"t_s": 3000.0, "m2_s": NU_B}],
        "events": [{"kind": "command", "t_s": 4500.0, "command": "stop"}],
    })


@pytest.mark.parametrize("controller", ["pid", "mpc"])
@pytest.mark.parametrize("stations", [1, 3, 5])
def test_the_controllers_run_any_line_within_every_limit(stations, controller):
    line = LINES[stations]()
    cfg = _config(line)
    sc = _scenario(line)
    rec = run_scenario(sc, cfg, load_controller_settings(None), controller)
    met = evaluate(rec)
    names = [s.name for s in cfg.pipeline.stations]
    assert met["limit_violation_cycles"] == 0
    assert met["fallback_cycles"] == 0
    assert met["sensor_faults_flagged"] == []  # no transmitter is blamed for the line's own transients
    # Every station with a suction limit reported, and above it while running.
    for st in cfg.pipeline.stations[1:]:
        assert met[f"min_{st.name.lower()}_suction_bar"] >= st.suction_pressure_min_bar
    t = rec.column("t_s")
    q, sp = rec.column("flow_true_m3_s"), rec.column("setpoint_m3_s")
    modes = rec.strings("mode")
    # In operation, settled: within 2 % of the setpoint, 5 min after the start, the viscosity change and the step.
    settled = np.array([md == "Auto" for md in modes]) & (
        ((t > 2700.0) & (t < 3000.0)) | ((t > 3300.0) & (t < 3600.0)) | ((t > 3900.0) & (t < 4500.0)))
    assert settled.sum() > 550
    assert np.max(np.abs(q[settled] - sp[settled]) / sp[settled]) < 0.02
    # The stop releases every station; the column, left to its friction, runs down (a long line coasts for
    # longer than the run: "Stopped" comes once the flow is below startup.stopped_flow_m3_s).
    assert modes[-1] in ("Stopping", "Stopped") and "Auto" not in modes[int(np.searchsorted(t, 4600.0)):]
    at_stop = q[np.searchsorted(t, 4500.0)]
    print(f"flow at the stop {at_stop:.4f}, at the end {q[-1]:.4f} m3/s")
    assert q[-1] < 0.1 * at_stop and np.all(np.diff(q[t > 5700.0]) <= 1e-12)
    assert all(rec.rows[-1][station_tag(n, "running")] == 0.0 for n in names)
    # Every station ran in operation.
    op = (t > 2700.0) & (t < 4500.0)
    for n in names:
        assert np.all(rec.column(station_tag(n, "running"))[op] > 0.5)


@pytest.mark.parametrize("stations", [3, 5])
def test_start_up_engages_the_stations_in_order_and_the_stop_releases_them_backwards(stations):
    line = LINES[stations]()
    split = SplitMap(_config(line))
    settings = load_controller_settings(None).startup
    q = 0.5 * (split.flow_min_m3_s + split.flow_max_m3_s)
    plan = startup_plan(split, q, 2400.0, settings)
    starts = plan.run_from_s
    assert starts[0] == 0.0 and list(starts) == sorted(starts) and len(set(starts)) == stations
    assert plan.speeds(0.0) == (0.0,) * stations
    assert plan.speeds(2400.0) == pytest.approx(split.speeds(q))
    for k in range(1, stations):
        before = plan.running(starts[k] - 1.0)
        assert before[k] is False and all(before[:k]) and plan.running(starts[k])[k]
    stop = stop_plan(split, split.speeds(q), q, 1200.0, settings)
    ends = stop.run_from_s
    assert ends[0] == float("inf") and list(ends[1:]) == sorted(ends[1:], reverse=True)
    assert stop.speeds(1200.0) == (0.0,) * stations
    assert stop.running(1199.0) == (True,) + (False,) * (stations - 1)
    # No speed rises on the way down.
    table = stop.table
    assert np.all(np.diff(table, axis=0) <= 1e-12)
