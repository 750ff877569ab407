"""`oilpipe hil`: two real processes, one scenario, the study's outputs (loopback only)."""

import csv
import json
import subprocess
import sys

import pytest

SHORT = """
name = "hil-short"
description = "10 min of operation from steady state with a setpoint step"
duration_s = {duration}
cycle_s = 2.0
start_from_rest = false
setpoint = [{{ t_s = 0.0, flow_m3_s = 0.55 }}, {{ t_s = 120.0, flow_m3_s = 0.58 }}]
viscosity = [{{ t_s = 0.0, m2_s = 4.0e-6 }}, {{ t_s = 300.0, m2_s = 5.5e-6 }}]
[noise]
flow_sigma_m3_s = 0.005
seed = 7
"""


def _hil(tmp_path, *extra: str, duration: float = 600.0, report: bool = False
         ) -> tuple[subprocess.CompletedProcess, dict]:
    sc = tmp_path / "short.toml"
    sc.write_text(SHORT.format(duration=duration))
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "oilpipe.cli", "hil", "--scenario", str(sc), "--out", str(out),
         *([] if report else ["--no-report"]), *extra],
        capture_output=True, text=True, timeout=400,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc, json.loads((out / "metrics.json").read_text())


def _offline(tmp_path, duration: float = 600.0):
    from controller.settings import load_controller_settings
    from oilline.config import load_plant_config
    from oilline.scenarios import load_scenario
    from oilpipe.study import evaluate, run_scenario

    sc = tmp_path / "short.toml"
    sc.write_text(SHORT.format(duration=duration))
    rec = run_scenario(load_scenario(sc), load_plant_config(), load_controller_settings(), "mpc")
    return evaluate(rec), rec


def test_lockstep_hil_matches_the_offline_study(tmp_path):
    proc, doc = _hil(tmp_path, "--lockstep", report=True)
    met = doc["controllers"]["mpc"]
    assert doc["scenario"] == "hil-short" and doc["plant_model"] == "lumped"
    lines = (tmp_path / "out" / "timeseries.csv").read_text().splitlines()
    assert len(lines) == 1 + 300  # every cycle joined with the plant's truth
    offline, rec = _offline(tmp_path)
    # The same columns as the study's: a verdict per validated tag, station states, line-up, fallback reason.
    cells = list(csv.DictReader(lines))
    header = set(cells[0])
    study_cols = {k for k in rec.rows[0] if k.startswith("verdict_") or k.endswith("_state")}
    assert study_cols and study_cols <= header, study_cols - header
    assert {"lineup", "fallback_reason", "setpoint_unreachable"} <= header
    assert {c["verdict_flow_m3_s"] for c in cells} <= {"ok", "jump", "frozen", "range", "nan", "missing"}
    assert {c["nps1_state"] for c in cells} == {"running"} and {c["lineup"] for c in cells} == {"NPS1+NPS2"}
    for key in ("iae_m3", "ise_m6_s", "max_abs_error_l_s", "max_pressure_bar", "min_nps2_suction_bar"):
        assert met[key] == pytest.approx(offline[key], rel=0.01), key
    assert met["limit_violation_cycles"] == 0
    assert "operator via script" in proc.stdout
    # The transitions are filled as the study's (from the historian's mode_change events), on plant time.
    hil_tr = [(t["from"], t["to"], t["reason"]) for t in doc["transitions"]["mpc"]]
    assert hil_tr == [(t["from"], t["to"], t["reason"]) for t in rec.transitions] and hil_tr, hil_tr
    assert doc["transitions"]["mpc"][0]["t_s"] == 0.0
    assert doc["run"] | {"cycles": None} == {"kind": "hil", "io": "modbus", "lockstep": True, "time_scale": 1.0,
                                             "operator": "script", "watchdog_events": 0, "unmatched_cycles": 0,
                                             "cycles": None}
    assert met["fallback_cycles"] == 0 and "fallback cycles 0, watchdog events 0" in proc.stdout
    # The report: a HIL title with protocol and clock, the pressure profiles, the timeline, units.
    html = (tmp_path / "out" / "report.html").read_text()
    assert "<title>oilpipe HIL: hil-short (Modbus TCP, lockstep)</title>" in html
    assert "Stopped -&gt; Auto: take over" in html and "viscosity 5.5e-06 m2/s" in html
    assert "<td class=unit>m3</td>" in html and html.count("<figcaption>") == 7
    assert (tmp_path / "out" / "fig_profiles.png").stat().st_size > 10_000


def test_timed_hil_applies_operator_events_through_opcua(tmp_path):
    proc, doc = _hil(tmp_path, "--time-scale", "20", duration=300.0)
    assert "operator via opcua" in proc.stdout
    met = doc["controllers"]["mpc"]
    rows = (tmp_path / "out" / "timeseries.csv").read_text().splitlines()
    header = rows[0].split(",")
    sp = [float(r.split(",")[header.index("setpoint_m3_s")]) for r in rows[1:]]
    # The setpoint written by the OPC UA client at t = 120 s reaches the controller, ramped at its rate limit.
    assert sp[0] == pytest.approx(0.55) and max(sp) == pytest.approx(0.58, abs=1e-6)
    assert met["limit_violation_cycles"] == 0
    events = (tmp_path / "out" / "hil" / "controller.log").read_text()
    assert "hil-operator" in events  # the write is audited with the operator's user name
    assert doc["run"]["time_scale"] == 20.0 and doc["run"]["operator"] == "opcua" and not doc["run"]["lockstep"]
    # On a clock the transitions depend on timing (a first cycle over its compute budget records none); the
    # lockstep test above checks them against the study.
    assert isinstance(doc["transitions"]["mpc"], list)
