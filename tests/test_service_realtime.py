"""Faults that need real time: the plant link dropped, the controller hung; plus the HTTP endpoints.

Plant and controller run on their own clocks at ten times real time
(``--time-scale 10``: a 2 s model cycle every 0.2 s of wall time), so the
stations' heartbeat watchdog (3 cycles = 6 model seconds = 0.6 wall
seconds) and a 30 s link loss (3 wall seconds) fit a short test.
"""

from __future__ import annotations

import json
import signal
import time

from test_service_support import (
    ProcessSet,
    admin,
    http_get,
    metric,
    read_plant,
    service_toml,
    wait_until,
    write_scenario,
)

from controller.service.historian import read_cycles, read_events, read_measurements
from oilline.config import PlantConfig

SCALE = 10.0
WALL_CYCLE_S = 2.0 / SCALE
WATCHDOG_WALL_S = 3 * WALL_CYCLE_S  # plant_sim.plc.PlcConfig.watchdog_cycles = 3
PLANT = PlantConfig()
RATE = PLANT.limits.speed_rate_max_per_cycle
BUDGETS = "read_budget_s = 0.05\ncompute_budget_s = 0.08\nwrite_budget_s = 0.04\n"


def start_real_time(procs: ProcessSet, tmp):
    sc = write_scenario(tmp / "steady.toml", "steady", 86400.0)
    plant = procs.plant(sc, lockstep=False, time_scale=SCALE)
    cfg = service_toml(tmp / "service.toml", tmp, plant.modbus_port, lockstep=False, time_scale=SCALE,
                       timeout_s=0.05, retries=0, budgets=BUDGETS, reconnect_max_s=0.8)
    ctl = procs.controller(cfg, "--controller", "mpc")
    db = tmp / "historian.sqlite"
    # The plant ran on its own before the controller came: its watchdog has the stations in local mode.
    # The controller takes them back (hold, PID) and returns to Auto after 30 healthy cycles.
    wait_until(lambda: db.exists() and len(rows := read_cycles(db)) >= 45 and all(r["mode"] == "Auto" for r in
                                                                                   rows[-10:]),
               40, 0.2, what="Auto after the take-over")
    return plant, ctl, db


def test_link_dropped_for_30_s(procs, tmp_path):
    plant, ctl, db = start_real_time(procs, tmp_path)
    before = read_cycles(db)
    assert before[0]["reason"] == "take over" or before[0]["mode"] == "Fallback"
    assert all(r["mode"] == "Auto" for r in before[-10:])
    # (The start jitter is a benchmark's figure, bench/bench_service.py jitter, not asserted here.)
    admin(plant, cmd="no_answer", duration_s=30.0 / SCALE)  # 30 model seconds without an answer

    def recovered():
        rows = read_cycles(db)[len(before):]
        return rows if any(r["link"] == "down" for r in rows) and rows[-1]["mode"] == "Auto" and \
            rows[-1]["link"] == "up" else None

    rows = wait_until(recovered, 20, 0.2, "recovery to Auto after the link came back")
    assert ctl.alive
    down = [r for r in rows if r["link"] == "down"]
    assert all(r["wrote"] == 0 and r["healthy"] == 0 for r in down)  # nothing written while the link was down
    assert 5 <= len(down) <= 20  # about 3 s of 0.2 s cycles, each bounded by the request timeout
    events = read_events(db)
    msgs = [(e["kind"], e["message"]) for e in events]
    assert any(k == "alarm" and m.startswith("plant link lost") for k, m in msgs)
    assert ("alarm_cleared", "plant link restored") in msgs
    # While the controller could not reach them, the stations' own watchdog held the plant in local mode.
    assert ("alarm", "NPS1 in local mode (station watchdog or release)") in msgs
    fb = [e for e in events if e["kind"] == "mode_change" and e["data"]["to"] == "Fallback"
          and e["t_s"] >= before[-1]["t_s"]]
    assert fb[0]["data"]["reason"] == "plant link lost"
    # Back from local without a bump: the first command after the link returned starts from the actual speed.
    meas = read_measurements(db)
    first = next(r for r in rows if r["link"] == "up" and r["id"] > down[-1]["id"] and r["wrote"])
    actual = meas[first["id"]]["nps1_speed"]["value"]
    assert abs(first["speed_cmd_1"] - actual) <= RATE + 2e-3
    state = read_plant(plant.modbus_port)
    assert not state["nps1_local_mode"] and not state["nps2_local_mode"]
    for r in read_cycles(db):
        assert 0.5 - 1e-12 <= r["speed_cmd_1"] <= 1.1 + 1e-12 and 0.5 - 1e-12 <= r["speed_cmd_2"] <= 1.1 + 1e-12


def test_hung_controller_hands_the_stations_to_their_watchdog(procs, tmp_path):
    plant, ctl, db = start_real_time(procs, tmp_path)
    port = ctl.info["metrics"]["port"]
    code, body = http_get(port, "/healthz")
    assert code == 200 and json.loads(body)["live"] is True
    assert http_get(port, "/readyz")[0] == 200
    assert not read_plant(plant.modbus_port)["nps1_local_mode"]
    ctl.signal(signal.SIGSTOP)
    # Its expiry to the scan is tested on an injected clock (test_shipped_watchdog); here: it happens.
    state = wait_until(lambda: (s := read_plant(plant.modbus_port))["nps1_local_mode"] and s["nps2_local_mode"]
                       and s, 5, 0.02, "the stations in local mode")
    assert state["nps1_mode_request"] == 0  # the PLC released the supervisor's remote request
    time.sleep(1.0)
    ctl.signal(signal.SIGCONT)
    wait_until(lambda: not (s := read_plant(plant.modbus_port))["nps1_local_mode"] and not s["nps2_local_mode"], 5,
               0.05, "the stations back in remote")
    assert ctl.alive
    code, text = http_get(port, "/metrics")
    assert code == 200
    assert metric(text, "oilpipe_controller_overruns_total") >= 1  # the cycles it slept through
    assert metric(text, "oilpipe_controller_cycles_total") >= 30
    assert metric(text, "process_resident_memory_bytes") > 1e6
    assert 'oilpipe_controller_mode{mode="Auto"}' in text or 'oilpipe_controller_mode{mode="Fallback"}' in text
    msgs = [e["message"] for e in read_events(db, "alarm")]
    assert "NPS1 in local mode (station watchdog or release)" in msgs
    ctl.signal(signal.SIGTERM)
    assert ctl.wait(15) == 0
    assert any(r["overrun"] for r in read_cycles(db))
