"""The study's scenario through the controller service and the plant process, in lockstep.

The plant process applies the scenario's plant side (viscosity jump, noise
seed); the service applies its operator side (the setpoint, the start) as the
offline study does. The plant exposes measured tags only; the true values the
study's metrics need are recovered by replaying the historian's commands
through the plant's own core (``replay_study_record``), which is checked bit
for bit against the measured values the historian holds.
"""

from __future__ import annotations

import math

import pytest
from test_service_support import ProcessSet, free_port, service_toml, write_scenario

from controller.service.historian import read_cycles, read_runs
from controller.settings import ControllerSettings
from oilline.config import PlantConfig
from oilline.scenarios import load_scenario
from oilpipe.replay import replay_study_record
from oilpipe.study import evaluate, run_scenario

COMPARED = (
    "iae_m3", "ise_m6_s", "itae_m3_s", "max_abs_error_l_s", "time_outside_band_s", "overshoot_pct",
    "settling_time_s", "k_dist", "min_line_pressure_bar", "min_nps2_suction_bar", "max_pressure_bar",
    "max_station_dp_mpa", "max_pressure_rate_bar_s", "limit_violation_cycles", "disturbance_response_s",
    "a_hat_error_pct_before_jump", "qp_failures", "fallback_cycles", "setpoint_unreachable_s",
)


def run_hil(procs: ProcessSet, tmp, scenario: str, io: str = "modbus", controller: str = "mpc",
            timeout_s: float = 240.0):
    """Plant + controller in lockstep on one scenario until the controller ends it; the historian path."""
    endpoint = f"opc.tcp://127.0.0.1:{free_port()}/oilpipe/plant" if io == "opcua" else None
    plant = procs.plant(scenario, lockstep=True, opcua_endpoint=endpoint)
    cfg = service_toml(tmp / f"service-{io}.toml", tmp, plant.modbus_port, io=io, opcua_endpoint=endpoint)
    ctl = procs.controller(cfg, "--scenario", str(scenario), "--controller", controller)
    assert ctl.wait(timeout_s) == 0, ctl.stderr()[-3000:]
    assert ctl.wait_record("stopped", 5)["cycles"] == load_scenario(scenario).cycles
    plant.stop()
    return tmp / "historian.sqlite"


def close_enough(a, b, rel: float = 0.01, abs_tol: float = 1e-9) -> bool:
    if a is None or b is None:
        return a is b
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return abs(a - b) <= rel * abs(b) + abs_tol


def test_paper_through_the_service_matches_the_offline_study(procs, tmp_path):
    """The full 150 min paper run (4500 cycles), MPC, Modbus TCP, lockstep: metrics within 1 %."""
    scenario = load_scenario("paper")
    db = run_hil(procs, tmp_path, "paper")
    rec, check = replay_study_record(db, scenario, PlantConfig(), "mpc")
    assert check == {"cycles": scenario.cycles, "measurement_mismatches": 0, "time_mismatches": 0}
    offline = run_scenario(scenario, PlantConfig(), ControllerSettings(), "mpc")
    hil, ref = evaluate(rec), evaluate(offline)
    bad = {k: (hil[k], ref[k]) for k in COMPARED if not close_enough(hil[k], ref[k])}
    assert not bad, f"service vs offline study differ by more than 1 %: {bad}"
    assert hil["limit_violation_cycles"] == 0 and hil["time_outside_band_s"] == 0.0
    # Cycle by cycle: the same modes, and commands that differ only by the float32 registers' rounding.
    assert rec.strings("mode") == offline.strings("mode")
    for k in (1, 2):
        diff = max(abs(a - b) for a, b in zip(rec.column(f"nps{k}_speed_cmd"), offline.column(f"nps{k}_speed_cmd"),
                                               strict=True))
        assert diff < 1e-4, f"NPS{k} commands differ by {diff}"
    rows = read_cycles(db)
    assert [r["cycle"] for r in rows] == list(range(1, scenario.cycles + 1))
    assert all(r["healthy"] == 1 and r["wrote"] == 1 for r in rows)


def test_both_io_paths_run_the_same_scenario(procs, tmp_path):
    """Modbus TCP and OPC UA clients on the same short scenario: identical commands, cycle by cycle."""
    sc = write_scenario(tmp_path / "short.toml", "short", 240.0,
                        viscosity="[{ t_s = 0.0, m2_s = 4.0e-6 }, { t_s = 80.0, m2_s = 5.5e-6 }]")
    results = {}
    for io in ("modbus", "opcua"):
        sub = tmp_path / io
        sub.mkdir()
        db = run_hil(procs, sub, sc, io=io, timeout_s=120.0)
        assert read_runs(db)[0]["io"] == io
        results[io] = read_cycles(db)
    a, b = results["modbus"], results["opcua"]
    assert len(a) == len(b) == 120
    for ra, rb in zip(a, b, strict=True):
        assert (ra["mode"], ra["run_1"], ra["run_2"]) == (rb["mode"], rb["run_1"], rb["run_2"])
        assert ra["speed_cmd_1"] == pytest.approx(rb["speed_cmd_1"], abs=1e-9)
        assert ra["speed_cmd_2"] == pytest.approx(rb["speed_cmd_2"], abs=1e-9)
        assert ra["plant_time_s"] == rb["plant_time_s"]
    # And both are the offline study's run of the same scenario.
    scenario = load_scenario(sc)
    offline = run_scenario(scenario, PlantConfig(), ControllerSettings(), "mpc")
    assert max(abs(r["speed_cmd_1"] - o["nps1_speed_cmd"]) for r, o in zip(b, offline.rows, strict=True)) < 1e-4
