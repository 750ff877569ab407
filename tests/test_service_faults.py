"""Faults against the real plant process in lockstep: the controller stays up, the speeds stay in range.

Sensor faults come from the plant's scenario (frozen flow meter, pressure
spikes); the QP failure from an MPC settings file; the process faults from
the test (plant killed and restarted, controller killed with SIGKILL and
restarted). Where true values matter they are recovered by replaying the
historian through the plant's core (see ``test_service_paper``).
"""

from __future__ import annotations

import signal

import pytest
from test_service_support import (
    ProcessSet,
    free_port,
    read_plant,
    service_toml,
    wait_until,
    write_scenario,
)

from controller.service.historian import (
    read_cycles,
    read_events,
    read_measurements,
    read_runs,
)
from oilline.config import PlantConfig
from oilline.scenarios import load_scenario
from oilpipe.replay import replay_study_record
from oilpipe.study import evaluate

PLANT = PlantConfig()
SPEED_MIN = [s.speed_min for s in PLANT.pipeline.stations]
SPEED_MAX = [s.speed_max for s in PLANT.pipeline.stations]
RATE = PLANT.limits.speed_rate_max_per_cycle


def assert_speeds_in_range(rows) -> None:
    for r in rows:
        for k in (1, 2):
            v = r[f"speed_cmd_{k}"]
            if r[f"run_{k}"]:
                assert SPEED_MIN[k - 1] - 1e-12 <= v <= SPEED_MAX[k - 1] + 1e-12, (r["cycle"], k, v)
            else:
                assert v == 0.0


def run_to_end(procs: ProcessSet, tmp, scenario, *args: str, timeout_s: float = 120.0):
    plant = procs.plant(scenario)
    cfg = service_toml(tmp / "service.toml", tmp, plant.modbus_port)
    ctl = procs.controller(cfg, "--scenario", str(scenario), *args)
    assert ctl.wait(timeout_s) == 0, ctl.stderr()[-3000:]
    return tmp / "historian.sqlite"


# ---------------------------------------------------------------- sensor faults


@pytest.fixture(scope="module")
def sensor_fault_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sensors")
    body = "".join(f"""
[[events]]
kind = "sensor_fault"
t_s = 100.0
end_s = 200.0
tag = "{tag}"
fault = "freeze"
""" for tag in ("flow_m3_s", "head_flow_m3_s")) + """
[[events]]
kind = "sensor_fault"
t_s = 420.0
end_s = 490.0
tag = "flow_m3_s"
fault = "freeze"
""" + "".join(f"""
[[events]]
kind = "sensor_fault"
t_s = {t:.1f}
end_s = {t + 2:.1f}
tag = "nps2_suction_pressure_bar"
fault = "spike"
magnitude = 6.0
""" for t in (300.0, 340.0, 380.0))
    sc = write_scenario(tmp / "sensors.toml", "sensors", 500.0, body)
    ps = ProcessSet(tmp)
    try:
        db = run_to_end(ps, tmp, sc, "--controller", "mpc")
    finally:
        ps.close()
    return sc, db


def test_frozen_flow_meters_are_caught_and_the_speeds_are_held(sensor_fault_run):
    sc, db = sensor_fault_run
    rows = read_cycles(db)
    meas = read_measurements(db)
    assert len(rows) == 250
    frozen = [r for r in rows if meas[r["id"]]["flow_m3_s"]["verdict"] == "frozen" and r["t_s"] < 300.0]
    assert frozen, "the frozen flow meter was never flagged"
    assert all(100.0 <= r["t_s"] < 202.0 for r in frozen)
    assert all(meas[r["id"]]["head_flow_m3_s"]["verdict"] == "frozen" for r in frozen)
    # Flagged at the fifth identical reading, and flagged until the fault ends.
    assert frozen[0]["t_s"] == pytest.approx(108.0)
    assert len(frozen) >= 45
    # Both meters dead: the flow loop cannot run on the pump curves alone: Fallback 'hold', commands still.
    for r in frozen:
        assert (r["mode"], r["fallback_kind"]) == ("Fallback", "hold")
    assert len({(r["speed_cmd_1"], r["speed_cmd_2"]) for r in frozen[1:]}) == 1
    modes = [e for e in read_events(db, "mode_change")]
    assert any(e["data"]["to"] == "Fallback" and "flow measurement bad" in e["data"]["reason"] for e in modes)
    assert any(e["data"]["to"] == "Auto" and e["data"]["reason"].startswith("recovered") for e in modes)
    alarms = [e["message"] for e in read_events(db, "alarm")]
    assert "flow_m3_s: frozen" in alarms and "head_flow_m3_s: frozen" in alarms
    assert rows[-1]["mode"] == "Auto"
    assert_speeds_in_range(rows)


def test_one_frozen_meter_is_replaced_by_the_others_and_auto_goes_on(sensor_fault_run):
    sc, db = sensor_fault_run
    rows = read_cycles(db)
    meas = read_measurements(db)
    late = [r for r in rows if 420.0 <= r["t_s"] < 490.0]
    frozen = [r for r in late if meas[r["id"]]["flow_m3_s"]["verdict"] == "frozen"]
    assert len(frozen) >= 30 and frozen[0]["t_s"] == pytest.approx(428.0)
    for r in frozen:
        assert r["mode"] == "Auto" and "flow_m3_s" in r["diagnostics"]["substituted"].split(",")
        assert meas[r["id"]]["head_flow_m3_s"]["verdict"] == "ok"
    # The true flow stayed in the band while the meter was replaced by the head meter and the pumps.
    rec, check = replay_study_record(db, load_scenario(sc), PLANT, "mpc")
    true = {row["t_s"]: row["flow_true_m3_s"] for row in rec.rows}
    assert all(abs(true[r["t_s"]] - 0.55) < 0.011 for r in frozen)


def test_pressure_spikes_are_rejected_without_leaving_auto(sensor_fault_run):
    sc, db = sensor_fault_run
    rows = read_cycles(db)
    meas = read_measurements(db)
    spiked = [r["t_s"] for r in rows if meas[r["id"]]["nps2_suction_pressure_bar"]["verdict"] == "jump"]
    assert spiked == [300.0, 340.0, 380.0]  # one flagged sample per spike, no more
    for r in rows:
        if 290.0 <= r["t_s"] <= 400.0:
            assert r["mode"] == "Auto", (r["t_s"], r["mode"], r["reason"])
    # The true plant never saw a limit broken, through both faults.
    rec, check = replay_study_record(db, load_scenario(sc), PLANT, "mpc")
    assert check["measurement_mismatches"] == 0
    met = evaluate(rec)
    assert met["limit_violation_cycles"] == 0
    assert met["max_abs_error_l_s"] < 11.0  # within the 2 % band although the meter froze for 100 s


# ---------------------------------------------------------------- QP failure


def test_failing_qp_walks_the_ladder_to_the_pid_and_back(procs, tmp_path):
    """A slack penalty of 1e300 makes every QP numerically unsolvable (Clarabel: NumericalError)."""
    settings = tmp_path / "controller.toml"
    settings.write_text('operating_controller = "mpc"\n[adaptive.mpc]\nslack_penalty = 1e300\n')
    sc = write_scenario(tmp_path / "qp.toml", "qp", 300.0,
                        viscosity="[{ t_s = 0.0, m2_s = 4.0e-6 }, { t_s = 100.0, m2_s = 5.5e-6 }]")
    db = run_to_end(procs, tmp_path, sc, "--controller-config", str(settings))
    rows = read_cycles(db)
    assert len(rows) == 150
    failed = [r for r in rows if r["qp_status"].startswith("failed")]
    assert failed and all(r["status"] == "qp_failed" for r in failed)
    # Ladder: shifted plan / hold for a few cycles, then the PID takes over; back to Auto when healthy.
    modes = read_events(db, "mode_change")
    to_pid = [e for e in modes if e["data"]["to"] == "Fallback"]
    assert to_pid and all(e["data"]["reason"] == "MPC fallback ladder reached the PID" for e in to_pid)
    # The filter started from the meter averages settle_updates samples (holding the speeds) before the
    # first QP; then a few held cycles on the ladder.
    from controller.settings import ControllerSettings

    settle_s = ControllerSettings().adaptive.kalman.settle_updates * 2.0
    assert to_pid[0]["t_s"] <= settle_s + 10.0
    assert any(e["data"]["reason"].startswith("recovered from: MPC fallback ladder") for e in modes)
    pid_rows = [r for r in rows if r["mode"] == "Fallback"]
    assert len(pid_rows) > 100 and all(r["fallback_kind"] == "pid" for r in pid_rows)
    assert_speeds_in_range(rows)
    rec, check = replay_study_record(db, load_scenario(sc), PLANT, "mpc")
    assert check["measurement_mismatches"] == 0
    met = evaluate(rec)
    assert met["limit_violation_cycles"] == 0
    assert met["time_outside_band_s"] == 0.0  # the PID holds the flow through the viscosity jump


# ---------------------------------------------------------------- process faults


def long_scenario(tmp):
    return write_scenario(tmp / "long.toml", "long", 86400.0)


def rows_of(db, run_id=None):
    try:
        return read_cycles(db, run_id)
    except Exception:  # the file may not exist yet
        return []


def test_plant_killed_and_restarted(procs, tmp_path):
    sc = long_scenario(tmp_path)
    port = free_port()
    plant = procs.plant(sc, port=port)
    cfg = service_toml(tmp_path / "service.toml", tmp_path, port)
    ctl = procs.controller(cfg, "--controller", "mpc")
    db = tmp_path / "historian.sqlite"
    wait_until(lambda: len(rows_of(db)) >= 40, 30, what="40 cycles")
    plant.signal(signal.SIGKILL)
    plant.wait(5)
    wait_until(lambda: sum(r["link"] == "down" for r in rows_of(db)) >= 3, 15, what="cycles without link")
    n_killed = next(i for i, r in enumerate(rows_of(db)) if r["link"] == "down")
    assert ctl.alive
    plant2 = procs.plant(sc, port=port, name="plant-again")
    wait_until(lambda: sum(r["link"] == "up" for r in rows_of(db)[n_killed:]) >= 80, 60,
               what="80 cycles after the plant came back")
    assert ctl.alive
    rows = rows_of(db)
    down = [r for r in rows if r["link"] == "down"]
    assert down and all(r["wrote"] == 0 and r["healthy"] == 0 for r in down)  # no writes, no heartbeat
    events = read_events(db)
    msgs = [e["message"] for e in events]
    assert any(m.startswith("plant link lost") for m in msgs) and "plant link restored" in msgs
    to_fb = [e for e in events if e["kind"] == "mode_change" and e["data"]["to"] == "Fallback"]
    assert to_fb and to_fb[0]["data"]["reason"] == "plant link lost"
    # Back in Auto on its own after the healthy cycles, from the new plant's actual speeds (no bump).
    assert rows[-1]["mode"] == "Auto"
    first_up = next(r for r in rows[n_killed:] if r["link"] == "up")
    assert first_up["plant_time_s"] == 0.0  # a new plant process: its time starts again
    up_times = [r["t_s"] for r in rows if r["link"] == "up"]
    assert all(b > a for a, b in zip(up_times, up_times[1:], strict=False))  # the core's time never goes back
    assert_speeds_in_range(rows)
    prev = None
    for r in rows:
        if r["wrote"] and prev is not None and prev["wrote"]:
            assert abs(r["speed_cmd_1"] - prev["speed_cmd_1"]) <= RATE + 1e-9
            assert abs(r["speed_cmd_2"] - prev["speed_cmd_2"]) <= RATE + 1e-9
        prev = r if r["wrote"] else None
    state = read_plant(plant2.modbus_port)
    assert state["nps1_local_mode"] is False and state["nps1_running"] is True
    ctl.signal(signal.SIGTERM)
    assert ctl.wait(15) == 0


def test_controller_killed_and_restarted_takes_over_warm(procs, tmp_path):
    sc = long_scenario(tmp_path)
    plant = procs.plant(sc)
    cfg = service_toml(tmp_path / "service.toml", tmp_path, plant.modbus_port)
    db = tmp_path / "historian.sqlite"
    first = procs.controller(cfg, "--controller", "mpc", name="first")
    wait_until(lambda: len(rows_of(db)) >= 150, 40, what="150 cycles")
    first.signal(signal.SIGKILL)
    first.wait(5)
    steps = read_plant(plant.modbus_port)["step_ack"]
    run1 = rows_of(db, 1)
    # Killed at any moment, at most the cycle in flight is lost: every step the plant made has its row,
    # except the one whose write was answered just before the kill.
    assert steps - len(run1) in (0, 1)
    assert [r["cycle"] for r in run1] == list(range(1, len(run1) + 1))
    second = procs.controller(cfg, "--controller", "mpc", name="second")
    wait_until(lambda: len(rows_of(db, 2)) >= 40, 40, what="40 cycles of the restarted controller")
    assert second.alive
    run2 = rows_of(db, 2)
    takeover = [e for e in read_events(db, "service") if e["run_id"] == 2][0]
    assert takeover["data"]["mode"] == "Auto" and "old" in takeover["data"]["state"]
    # The heartbeat counter goes on from the plant's register: the last row's, or one more if the write of
    # the lost cycle in flight reached the plant.
    assert takeover["data"]["heartbeat"] == run1[-1]["heartbeat"] + (steps - len(run1))
    assert all(r["mode"] == "Auto" for r in run2)
    # No bump: the restarted controller continues from the plant's actual speeds.
    assert abs(run2[0]["speed_cmd_1"] - run1[-1]["speed_cmd_1"]) <= RATE + 1e-9
    assert abs(run2[0]["speed_cmd_2"] - run1[-1]["speed_cmd_2"]) <= RATE + 1e-9
    # The plant's time runs on across the restart. If the write of the cycle in flight reached the plant, that
    # cycle's row is the one lost: exactly one plant time, the one after run 1's last row, has no row.
    lost = steps - len(run1)
    times = sorted({r["plant_time_s"] for r in run1 + run2})
    expected = [2.0 * i for i in range(len(times) + lost)]
    missing = sorted(set(expected) - set(times))
    assert set(times) <= set(expected)
    assert missing == ([run1[-1]["plant_time_s"] + 2.0] if lost else [])
    assert len(read_runs(db)) == 2
    assert_speeds_in_range(run1 + run2)
    second.signal(signal.SIGTERM)
    assert second.wait(15) == 0


def test_station_trip_reaches_the_core_through_the_tags(procs, tmp_path):
    """NPS2 trips (scenario, plant side): its state bit reaches the core, which re-plans onto NPS1 alone (the
    PID on NPS1's map: the MPC's design needs both stations) instead of stopping the line."""
    from controller.settings import ControllerSettings
    from oilpipe.study import run_scenario

    sc = write_scenario(tmp_path / "trip.toml", "trip", 600.0,
                        '[[events]]\nkind = "station_trip"\nt_s = 60.0\nstation = "NPS2"\n')
    db = run_to_end(procs, tmp_path, sc, "--controller", "mpc")
    rows = read_cycles(db)
    modes = read_events(db, "mode_change")
    assert not [e for e in modes if e["data"]["to"] == "Stopping"]
    replan = [e for e in modes if e["data"]["to"] == "Fallback"]
    assert replan and replan[0]["data"]["reason"].startswith("station NPS2 tripped: running on NPS1 ("), replan
    assert "NPS2 tripped" in [e["message"] for e in read_events(db, "alarm")]
    after = [r for r in rows if r["t_s"] > replan[0]["t_s"]]
    assert after and all(r["mode"] == "Fallback" for r in after)
    assert_speeds_in_range([r for r in rows if r["t_s"] < replan[0]["t_s"]])
    # NPS-1 goes on within its range; nothing is commanded to the tripped station.
    assert all(0.0 < r["speed_cmd_1"] <= SPEED_MAX[0] and r["speed_cmd_2"] == 0.0 for r in after)
    # The same run as the offline study, mode by mode.
    scenario = load_scenario(sc)
    rec, check = replay_study_record(db, scenario, PLANT, "mpc")
    assert check["measurement_mismatches"] == 0
    offline = run_scenario(scenario, PLANT, ControllerSettings(), "mpc")
    assert rec.strings("mode") == offline.strings("mode")
    assert evaluate(rec)["limit_violation_cycles"] == evaluate(offline)["limit_violation_cycles"]
