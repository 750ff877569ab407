"""The PID baseline on the study's scenario, through the offline study and its CLI."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from controller.pid import simc_tuning
from controller.settings import ControllerSettings, PidSettings
from controller.split import SplitMap
from oilline.config import PlantConfig
from oilline.scenarios import load_scenario
from oilpipe.study import evaluate, run_scenario

METRIC_KEYS = {
    "iae_m3", "ise_m6_s", "itae_m3_s", "max_abs_error_l_s", "time_outside_band_s", "overshoot_pct",
    "settling_time_s", "k_dist", "min_line_pressure_bar", "min_nps2_suction_bar", "max_pressure_bar",
    "max_station_dp_mpa", "max_pressure_rate_bar_s", "limit_violation_cycles", "cycle_compute_ms",
}


@pytest.fixture(scope="module")
def paper_pid():
    rec = run_scenario(load_scenario("paper"), PlantConfig(), ControllerSettings(), "pid")
    return rec, evaluate(rec)


def test_simc_tuning_from_the_model():
    split = SplitMap(PlantConfig())
    t = simc_tuning(split, 0.55, PidSettings(closed_loop_time_constant_s=10.0, dead_time_s=2.0))
    assert t.plant_gain == pytest.approx(1.0, abs=1e-3)  # the split map inverts the static gain
    assert 27.0 < t.plant_time_constant_s < 29.0
    assert t.kc == pytest.approx(t.plant_time_constant_s / (t.plant_gain * 12.0), rel=1e-12)
    assert t.ti_s == pytest.approx(min(t.plant_time_constant_s, 48.0))


def test_pid_holds_the_band_and_every_limit_on_paper(paper_pid):
    rec, met = paper_pid
    assert met["time_outside_band_s"] == 0.0  # through the viscosity jump
    assert met["limit_violation_cycles"] == 0
    assert met["max_abs_error_l_s"] < 11.0
    assert met["min_nps2_suction_bar"] >= 8.0
    assert met["max_pressure_bar"] <= 40.0 and met["max_station_dp_mpa"] <= 3.5
    assert met["max_pressure_rate_bar_s"] <= 0.5
    assert 0.0 < met["k_dist"] < 1.0  # closed loop rejects part of the open-loop flow change


def test_startup_reaches_the_operating_point_and_hands_over(paper_pid):
    rec, _ = paper_pid
    modes = rec.strings("mode")
    t = rec.column("t_s")
    q = rec.column("flow_true_m3_s")
    i_handover = modes.index("Auto")
    assert t[i_handover] == pytest.approx(1800.0)
    assert abs(q[i_handover] - 0.55) < 0.011
    # Bumpless: the first commands in Auto move no more than the rate limit allows.
    n1 = rec.column("nps1_speed_cmd")
    assert abs(n1[i_handover] - n1[i_handover - 1]) <= 0.02 + 1e-12
    assert all(m in ("Starting", "Auto") for m in modes)


def test_shutdown_reaches_rest_without_violations():
    rec = run_scenario(load_scenario("shutdown"), PlantConfig(), ControllerSettings(), "pid")
    met = evaluate(rec)
    assert met["limit_violation_cycles"] == 0
    assert rec.strings("mode")[-1] == "Stopped"
    assert rec.column("flow_true_m3_s")[-1] < 0.005
    assert rec.column("nps1_speed")[-1] == 0.0 and rec.column("nps2_speed")[-1] == 0.0


def test_study_cli_writes_metrics_timeseries_and_report(tmp_path):
    out = tmp_path / "study"
    proc = subprocess.run(
        [sys.executable, "-m", "oilpipe.cli", "study", "--scenario", "paper", "--controllers", "pid", "--out", str(out)],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["scenario"] == "paper" and doc["plant_model"] == "lumped" and doc["dt_s"] == 2.0
    assert doc["wall_s"] > 0
    met = doc["controllers"]["pid"]
    assert METRIC_KEYS <= set(met)
    assert set(met["cycle_compute_ms"]) == {"p50", "p99", "max"}
    assert all(v is None or not isinstance(v, float) or math.isfinite(v) for v in met.values())
    lines = (out / "timeseries.csv").read_text().splitlines()
    assert len(lines) == 1 + 4500
    header = lines[0].split(",")
    for col in ("t_s", "flow_true_m3_s", "flow_measured_m3_s", "setpoint_m3_s", "nps1_speed_cmd", "nps2_speed_cmd",
                "nps1_suction_bar", "nps1_discharge_bar", "nps2_suction_bar", "nps2_discharge_bar", "min_line_bar", "mode"):
        assert col in header
    html = (out / "report.html").read_text()
    for fig in ("fig_flow.png", "fig_station_pressures.png", "fig_iae_ise.png", "fig_profiles.png", "fig_error.png",
                "fig_min_pressure.png"):
        assert fig in html and (out / fig).stat().st_size > 10_000


def test_cli_reports_bad_input_clearly(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "oilpipe.cli", "study", "--scenario", "nope", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 2
    assert "unknown scenario 'nope'" in proc.stderr and "paper" in proc.stderr
    proc = subprocess.run(
        [sys.executable, "-m", "oilpipe.cli", "study", "--controllers", "fuzzy", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 2 and "fuzzy" in proc.stderr


def _pv(flow: float, speeds: tuple[float, float]):
    from controller.base import ProcessValues

    return ProcessValues(t_s=0.0, flow_m3_s=flow, speeds=speeds, suction_bar=(1.0, 10.0), discharge_bar=(30.0, 30.0))


@pytest.mark.unit
def test_a_pid_that_never_followed_the_flow_averages_before_it_moves_the_pumps():
    """Campaign seed 2, runs 22 and 65: a take-over of a running line at 0.011 m3/s of meter noise set the
    integrator from the first sample (2.3 sigma low) and held the flow 15 l/s off the setpoint for a minute.
    Now the applied speeds are held for ``settle_samples`` cycles and the integrator starts from their mean."""
    from controller.pid import PidController
    from controller.safety import SpeedLimits

    plant = PlantConfig()
    split = SplitMap(plant)
    settings = PidSettings(settle_samples=10)
    sp = 0.55
    applied = split.speeds(sp)
    true_flow = split.flow_for_speeds(applied)
    rng = np.random.default_rng(5)
    flows = [true_flow - 0.03, *(true_flow + 0.011 * rng.standard_normal(9)), true_flow]
    pid = PidController(split, settings, SpeedLimits(plant, 2.0), sp)
    outs = [pid.step(_pv(q, applied), sp, applied) for q in flows]
    # Ten cycles: the applied speeds, flagged as settling; then the PID acts.
    assert all(o.speeds == pytest.approx(applied) and o.diagnostics["pid_settling"] for o in outs[:10])
    assert "pid_settling" not in outs[10].diagnostics
    # The integrator started from the ten samples' mean, not from the outlier: with the last sample at the
    # true flow, the demand is the applied one within the mean's own noise (kc * 3 sigma / sqrt(10)).
    demand = outs[10].diagnostics["pid_demand_m3_s"]
    kc = pid.tuning.kc
    mean = float(np.mean(flows[:10]))
    assert demand == pytest.approx(split.flow_for_speeds(applied) + kc * (mean - true_flow), abs=1e-9)
    assert abs(demand - true_flow) < kc * 3 * 0.011 / math.sqrt(10)
    # One sample would have left kc * 0.03 in the integrator: the flow read low, the pumps slowed.
    one = PidController(split, PidSettings(settle_samples=0), SpeedLimits(plant, 2.0), sp)
    one.track(_pv(flows[0], applied), sp, applied)
    first = one.step(_pv(true_flow, applied), sp, applied).diagnostics["pid_demand_m3_s"]
    assert first - true_flow == pytest.approx(-kc * 0.03, rel=0.05)
