"""`oilpipe campaign` (issue 12): reproducible sampling, the model's feasibility verdict, a failing run that
replays as a scenario file, and a reduced campaign through the real command judged on every criterion."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys

import numpy as np
import pytest
import tomli_w

from controller.lineup import LineupAnalysis
from controller.settings import load_controller_settings
from oilline.config import load_plant_config
from oilline.scenarios import (
    NoiseConfig,
    Scenario,
    SensorFaultEvent,
    SetpointStep,
    StationTripEvent,
    ViscosityStep,
    load_scenario,
)
from oilpipe.campaign import (
    SPACE,
    _without_none,
    feasibility,
    feasible_target,
    judge,
    sample_scenario,
)
from oilpipe.study import RunRecord

PLANT = load_plant_config()
SETTINGS = load_controller_settings()


@pytest.fixture(scope="module")
def analysis() -> LineupAnalysis:
    return LineupAnalysis(PLANT, SETTINGS.split.suction_margin_bar, SETTINGS.lineup.pressure_margin_bar)


def test_sampling_is_reproducible_and_stays_in_the_declared_space():
    for run in range(40):
        a, b = sample_scenario(7, run), sample_scenario(7, run)
        assert a.model_dump() == b.model_dump()
        nu_lo, nu_hi = SPACE["viscosity_m2_s"]
        assert all(nu_lo * (1 - 1e-9) <= v.m2_s <= nu_hi * (1 + 1e-9) for v in a.viscosity)
        assert SPACE["flow_sigma_m3_s"][0] <= a.noise.flow_sigma_m3_s <= SPACE["flow_sigma_m3_s"][1]
        assert SPACE["pressure_sigma_bar"][0] <= a.noise.pressure_sigma_bar <= SPACE["pressure_sigma_bar"][1]
        assert all(SPACE["setpoint_m3_s"][0] <= s.flow_m3_s <= SPACE["setpoint_m3_s"][1] for s in a.setpoint)
    assert sample_scenario(7, 0).model_dump() != sample_scenario(7, 1).model_dump()
    assert sample_scenario(7, 0).model_dump() != sample_scenario(8, 0).model_dump()
    # Over many runs every kind of event is drawn.
    kinds = {e.kind for run in range(200) for e in sample_scenario(1, run).events}
    faults = {e.fault for run in range(200) for e in sample_scenario(1, run).events if e.kind == "sensor_fault"}
    assert {"sensor_fault", "station_trip", "command"} <= kinds
    assert faults == {"bias", "drift", "freeze", "spike", "nan", "dropout", "out_of_range"}
    assert any(sample_scenario(1, run).start_from_rest for run in range(200))


def test_a_run_replays_from_the_scenario_file_it_writes(tmp_path):
    for run in (0, 3, 11):
        sc = sample_scenario(2, run)
        path = tmp_path / f"run-{run:03d}.toml"
        path.write_text(tomli_w.dumps(_without_none(sc.model_dump(mode="json"))))
        assert load_scenario(path).model_dump() == sc.model_dump()


def _sc(setpoints, nu=4e-6, events=()):
    return Scenario(name="f", duration_s=1800.0, start_from_rest=False, startup_s=0.0,
                    setpoint=tuple(SetpointStep(t_s=t, flow_m3_s=q) for t, q in setpoints),
                    viscosity=(ViscosityStep(t_s=0.0, m2_s=nu),), noise=NoiseConfig(), events=tuple(events))


def test_feasibility_from_the_model(analysis):
    ok, why = feasibility(_sc([(0.0, 0.55)]), analysis)
    assert ok and why == ""
    ok, why = feasibility(_sc([(0.0, 0.55), (600.0, 0.72)]), analysis)
    assert not ok and "t=600 s: 0.720 m3/s held by no line-up" in why
    # After a trip of NPS-2 only NPS-1 is left: 0.60 is beyond it, 0.45 is not.
    trip = [StationTripEvent(t_s=300.0, station="NPS2")]
    assert not feasibility(_sc([(0.0, 0.60)], events=trip), analysis)[0]
    assert feasibility(_sc([(0.0, 0.45)], events=trip), analysis)[0]
    # The target: the setpoint where it is held, the nearest held flow where it is not.
    t = np.array([0.0, 298.0, 300.0, 1000.0])
    target = feasible_target(_sc([(0.0, 0.60)], events=trip), analysis, t)
    q1 = analysis.feasible_range((0,), 4e-6).flow_max_m3_s
    assert target.tolist() == pytest.approx([0.60, 0.60, q1, q1])


def _rec(sc, errors, transitions=()):
    rec = RunRecord(controller="mpc", scenario=sc, plant=PLANT)
    rec.rows = [{"t_s": 2.0 * k, "flow_true_m3_s": 0.55 + e, "setpoint_m3_s": 0.55, "mode": "Auto"}
                for k, e in enumerate(errors)]
    rec.transitions = list(transitions)
    return rec


def test_judge_counts_the_band_outside_the_event_windows():
    sc = _sc([(0.0, 0.55)], events=[SensorFaultEvent(t_s=400.0, tag="flow_m3_s", fault="freeze")])
    errors = np.zeros(900)
    errors[210:220] = 0.02  # 420-440 s: inside the 5 min after the fault, exempt
    metrics = {"limit_violation_cycles": 0, "iae_m3": 0.0}
    v = judge(sc, _rec(sc, errors), metrics, True)
    assert v["pass_band"] and v["outside_band_quiet_s"] == 0.0
    errors[500:503] = 0.02  # 1000-1006 s: quiet, outside the band
    v = judge(sc, _rec(sc, errors), metrics, True)
    assert not v["pass_band"] and v["outside_band_quiet_s"] == 6.0
    assert judge(sc, _rec(sc, errors), metrics, False)["pass_band"]  # an infeasible run is not judged on the band
    # Handovers: those within 5 min of a fault, and those the line-up planned, are explained.
    tr = [{"t_s": 410.0, "from": "Auto", "to": "Fallback", "reason": "sensor"},
          {"t_s": 1200.0, "from": "Auto", "to": "Fallback", "reason": "line-up change: NPS1"},
          *({"t_s": 1300.0 + k, "from": "Auto", "to": "Fallback", "reason": "innovation"} for k in range(3))]
    v = judge(sc, _rec(sc, np.zeros(900), transitions=tr), metrics, True)
    assert v["handovers"] == 5 and v["unexplained_handovers"] == 3 and not v["pass_handovers"]
    assert not math.isnan(v["iae_target_m3"])


def test_a_reduced_campaign_through_the_command_meets_every_criterion(tmp_path):
    out = tmp_path / "campaign"
    proc = subprocess.run([sys.executable, "-m", "oilpipe.cli", "campaign", "--runs", "10", "--seed", "1",
                           "--workers", "2", "--out", str(out)], capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"] == 10 and summary["pass"]
    for c in ("pid", "mpc"):
        assert summary[c]["pass_limits"] == 10  # no true limit broken, by either controller
        assert summary[c]["pass_handovers"] == 10
    assert summary["mpc"]["pass_band"] == 10
    assert summary["mpc_iae_at_or_below_pid_share"] >= 0.9
    with open(out / "campaign.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 20 and all(r["error"] == "" for r in rows)
    assert all(int(r["limit_violation_cycles"]) == 0 for r in rows)
    page = (out / "index.html").read_text()
    assert page.count("data:image/png;base64,") >= 1 and "Every run" in page
    assert not (out / "failures").exists()
    assert "MPC IAE at or below the PID's" in proc.stdout
    # Any run replays in the study from the files the campaign wrote, to the same figures.
    run = max(rows, key=lambda r: float(r["iae_m3"]))["run"]
    study = tmp_path / "replay"
    done = subprocess.run([sys.executable, "-m", "oilpipe.cli", "study", "--scenario",
                           str(out / "runs" / f"run-{int(run):03d}.toml"), "--controller-config",
                           str(out / "runs" / "controller.toml"), "--no-report", "--out", str(study)],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    replay = json.loads((study / "metrics.json").read_text())["controllers"]
    for r in (r for r in rows if r["run"] == run):
        assert f"{replay[r['controller']]['iae_m3']:.4f}" == r["iae_m3"], (r["controller"], run)
