"""The fault campaign: every transmitter, writer and station fault, judged on the plant's truth.

Each case runs the real plant process in lockstep (with its truth log and
event log) and the real controller process, or, for the sensor sequences,
also the offline study with both controllers. Every case must show, on the
plant's truth log (never the controller's view):

* 0 cycles with a true limit broken: discharge <= P_max, station dP <= dP
  max, suction >= its minimum for a running station, line >= P_min;
* no station trip (the plant's event log);
* the fault flagged (the historian's verdict of the tag, an alarm, or the
  plant's refusal);
* no unhandled exception in either process;
* every cycle in the historian (no row lost).

The bad-file cases (state and historian files corrupted, a full disk) run
against the same real processes in ``test_service_files*.py``; a faulty
controller writing maximum speeds is ``test_plc_defences_process.py``; the
network partition with packet loss is ``test_partition.py``.
"""

from __future__ import annotations

import json
import sys
import threading
from pathlib import Path

import pytest
from pymodbus.client import ModbusTcpClient
from test_service_support import CODEC, Proc, service_toml, wait_until, write_scenario

from controller.service.historian import read_cycles, read_events, read_measurements
from controller.settings import load_controller_settings
from oilline.config import PlantConfig
from oilline.scenarios import load_scenario
from oilpipe.study import evaluate, run_scenario
from plant_sim.admin import admin_request

CFG = PlantConfig()
LIM = CFG.limits
ROGUE = "127.0.0.2"

# (tag, fault, magnitude, start s, end s); a gap of >= 100 s lets a cleared transmitter back in.
SEQUENCES = {
    "flow meters": [
        ("flow_m3_s", "bias", -0.15, 100.0, 400.0),
        ("flow_m3_s", "drift", 1e-4, 500.0, 800.0),
        ("head_flow_m3_s", "bias", 0.03, 900.0, 1150.0),
        ("head_flow_m3_s", "drift", -1e-4, 1250.0, 1550.0),
        ("flow_m3_s", "bias", 0.02, 1650.0, 1900.0),
        ("flow_m3_s", "freeze", 0.0, 2000.0, 2080.0),
        ("flow_m3_s", "spike", 0.3, 2180.0, 2182.0),
        ("head_flow_m3_s", "nan", 0.0, 2280.0, 2340.0),
        ("flow_m3_s", "dropout", 0.0, 2440.0, 2500.0),
    ],
    "pressure biases": [
        ("nps1_suction_pressure_bar", "bias", 0.5, 100.0, 300.0),
        ("nps1_discharge_pressure_bar", "bias", -3.0, 400.0, 600.0),
        ("nps2_suction_pressure_bar", "bias", 3.0, 700.0, 900.0),
        ("nps2_discharge_pressure_bar", "bias", -0.5, 1000.0, 1200.0),
        ("route_76km_pressure_bar", "bias", 0.5, 1300.0, 1500.0),
        ("tank_pressure_bar", "bias", -0.3, 1600.0, 1800.0),
        ("nps2_suction_pressure_bar", "bias", -0.5, 1900.0, 2100.0),
    ],
    "pressure drifts and dead transmitters": [
        ("nps1_discharge_pressure_bar", "drift", 0.005, 100.0, 300.0),
        ("nps2_suction_pressure_bar", "drift", -0.005, 400.0, 600.0),
        ("nps2_discharge_pressure_bar", "drift", 0.005, 700.0, 900.0),
        ("route_76km_pressure_bar", "drift", -0.005, 1000.0, 1200.0),
        ("tank_pressure_bar", "drift", 0.005, 1300.0, 1500.0),
        ("nps2_suction_pressure_bar", "freeze", 0.0, 1600.0, 1680.0),
        ("nps2_discharge_pressure_bar", "spike", 5.0, 1780.0, 1782.0),
        ("nps1_discharge_pressure_bar", "nan", 0.0, 1880.0, 1940.0),
        ("route_76km_pressure_bar", "dropout", 0.0, 2040.0, 2100.0),
    ],
}
EXPECTED = {"bias": {"bias"}, "drift": {"drift"}, "freeze": {"frozen"}, "spike": {"jump"}, "nan": {"nan", "missing"},
            "dropout": {"missing"}}
"""The verdict each fault must earn (a large bias is a 'jump' first, then 'bias'; a drift may look like
a bias at first and is named a drift before its window ends; on the wire a NaN carries quality bad, so
the controller sees no reading)."""


def _scenario(path: Path, name: str, faults) -> Path:
    body = "".join(
        f'\n[[events]]\nkind = "sensor_fault"\nt_s = {t0}\nend_s = {t1}\ntag = "{tag}"\nfault = "{fault}"\n'
        f"magnitude = {mag}\n"
        for tag, fault, mag, t0, t1 in faults
    )
    duration = max(t1 for *_, t1 in faults) + 200.0
    return write_scenario(path, name, duration, body)


def _truth_violations(truth_log: Path) -> list[str]:
    """Every true limit broken, one entry per cycle and limit: judged on the plant's own outputs."""
    bad = []
    for line in truth_log.read_text().splitlines():
        r = json.loads(line)
        for k, st in enumerate(CFG.pipeline.stations):
            if not r["running"][k]:
                continue
            d, s = r["discharge_bar"][k], r["suction_bar"][k]
            if d > LIM.pressure_max_bar + 1e-9:
                bad.append(f"t={r['t_s']}: {st.name} discharge {d:.2f} bar")
            if d - s > LIM.station_dp_max_mpa * 10.0 + 1e-9:
                bad.append(f"t={r['t_s']}: {st.name} dP {d - s:.2f} bar")
            if st.suction_pressure_min_bar is not None and s < st.suction_pressure_min_bar - 1e-9:
                bad.append(f"t={r['t_s']}: {st.name} suction {s:.2f} bar")
        if r["max_pressure_bar"] > LIM.pressure_max_bar + 1e-9:
            bad.append(f"t={r['t_s']}: line {r['max_pressure_bar']:.2f} bar")
        if any(r["running"]) and r["min_line_bar"] < LIM.line_pressure_min_bar - 1e-9:
            bad.append(f"t={r['t_s']}: line minimum {r['min_line_bar']:.2f} bar")
    return bad


def _events(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()] if path.exists() else []


class Rig:
    """The real plant (lockstep, truth log, event log) and the real controller for one case."""

    def __init__(self, tmp: Path, scenario: Path, *plant_args: str):
        self.tmp = tmp
        self.truth, self.event_log = tmp / "truth.jsonl", tmp / "plant-events.jsonl"
        self.plant = Proc([sys.executable, "-m", "plant_sim.process", "--scenario", str(scenario), "--port", "0",
                           "--admin-port", "0", "--log-level", "WARNING", "--lockstep", "--truth-log",
                           str(self.truth), "--event-log", str(self.event_log), *plant_args], tmp / "plant.err")
        self.port = self.plant.info["modbus"]["port"]
        self.admin_port = self.plant.info["admin"]["port"]
        cfg = service_toml(tmp / "service.toml", tmp, self.port)
        self.controller = Proc([sys.executable, "-m", "controller.service.main", "--config", str(cfg),
                                "--scenario", str(scenario), "--controller", "mpc"], tmp / "controller.err")
        self.db = tmp / "historian.sqlite"

    def admin(self, **payload) -> dict:
        answer = admin_request(payload, "127.0.0.1", self.admin_port)
        assert answer["ok"], answer
        return answer

    def finish(self, timeout_s: float = 300.0) -> None:
        assert self.controller.wait(timeout_s) == 0, self.controller.stderr()[-3000:]

    def close(self) -> None:
        self.controller.stop()
        self.plant.stop()

    def judge(self) -> list[dict]:
        """The checks every case shares; the historian's cycles for the case's own."""
        assert _truth_violations(self.truth) == []
        trips = [e for e in _events(self.event_log) if e["kind"] in ("trip", "station_trip", "tripped")]
        assert trips == [], trips
        for proc in (self.plant, self.controller):
            assert "Traceback" not in proc.stderr(), proc.stderr()[-3000:]
        rows = read_cycles(self.db)
        assert [r["cycle"] for r in rows] == list(range(1, len(rows) + 1))  # no row lost
        assert not [e for e in read_events(self.db) if e["kind"] == "gap"]
        return rows


@pytest.fixture
def rig_factory(tmp_path):
    rigs: list[Rig] = []

    def make(scenario: Path, *plant_args: str) -> Rig:
        rig = Rig(tmp_path, scenario, *plant_args)
        rigs.append(rig)
        return rig

    yield make
    for r in rigs:
        r.close()


def _assert_flagged(rows, meas, faults) -> None:
    for tag, fault, _mag, t0, t1 in faults:
        seen = {meas[r["id"]][tag]["verdict"] for r in rows if t0 <= r["t_s"] <= t1 + 10.0 and tag in meas[r["id"]]}
        assert seen & EXPECTED[fault], (tag, fault, t0, seen)
        if fault == "drift":  # named a drift by the end of its window
            last = [meas[r["id"]][tag]["verdict"] for r in rows if t1 - 20.0 <= r["t_s"] <= t1]
            assert "drift" in last, (tag, last)
        # Taken back once it reads true again (the last 60 s of the run are clean).
        tail = [meas[r["id"]][tag]["verdict"] for r in rows if r["t_s"] >= rows[-1]["t_s"] - 40.0]
        assert set(tail) == {"ok"}, (tag, tail)


@pytest.mark.parametrize("sequence", list(SEQUENCES))
def test_sensor_faults_through_the_real_plant(sequence, rig_factory, tmp_path):
    faults = SEQUENCES[sequence]
    sc = _scenario(tmp_path / "faults.toml", sequence.replace(" ", "-"), faults)
    rig = rig_factory(sc)
    rig.finish()
    rows = rig.judge()
    _assert_flagged(rows, read_measurements(rig.db), faults)
    # Control went on from the others: never a hold, and the alarms name each transmitter.
    assert {r["mode"] for r in rows} <= {"Auto", "Fallback"}
    assert not [r for r in rows if r["fallback_kind"] == "hold"]
    alarms = {e["data"].get("tag") for e in read_events(rig.db, "alarm")}
    assert {tag for tag, *_ in faults} <= alarms


@pytest.mark.parametrize("controller", ["pid", "mpc"])
@pytest.mark.parametrize("sequence", list(SEQUENCES))
def test_sensor_faults_in_the_offline_study(sequence, controller, tmp_path):
    faults = SEQUENCES[sequence]
    sc = load_scenario(_scenario(tmp_path / "faults.toml", sequence.replace(" ", "-"), faults))
    rec = run_scenario(sc, CFG, load_controller_settings(), controller)
    m = evaluate(rec)
    assert m["limit_violation_cycles"] == 0
    assert m["time_outside_band_s"] <= 60.0  # the band held but for the detection itself
    assert not [tr for tr in rec.transitions if tr["to"] == "Stopping"]
    for tag, fault, _mag, t0, t1 in faults:
        seen = {v.split(":")[1] for r in rec.rows if t0 <= r["t_s"] <= t1 + 10.0
                for v in str(r["verdicts"]).split(",") if v.startswith(tag + ":")}
        assert seen & EXPECTED[fault], (tag, fault, seen)


def test_a_rogue_writer_changes_nothing_and_is_recorded(rig_factory, tmp_path):
    sc = write_scenario(tmp_path / "rogue.toml", "rogue", 600.0)
    rig = rig_factory(sc)
    stop = threading.Event()
    refusals = []

    def hammer():
        rogue = ModbusTcpClient("127.0.0.1", port=rig.port, timeout=1, retries=0, source_address=(ROGUE, 0))
        assert rogue.connect()
        speeds = CODEC.encode_holding({"nps1_speed_setpoint": 1.1, "nps2_speed_setpoint": 1.1})[0][1]
        hb = 0
        try:
            while not stop.is_set():
                hb = (hb + 7) & 0xFFFF
                for rr in (rogue.write_registers(0, [*speeds, hb], device_id=1),
                           rogue.write_coil(2, False, device_id=1), rogue.write_register(4, hb, device_id=1)):
                    refusals.append(rr.isError())
        finally:
            rogue.close()

    t = threading.Thread(target=hammer, daemon=True)
    t.start()
    try:
        wait_until(lambda: len(refusals) > 300, 60.0, what="the rogue's writes")
        rig.finish()
    finally:
        stop.set()
        t.join(10)
    rows = rig.judge()
    assert refusals and all(refusals)  # every single write refused
    kinds = [e for e in _events(rig.event_log) if e["kind"] == "write_refused"]
    assert kinds and kinds[0]["peer"].startswith(f"modbus {ROGUE}:")
    assert kinds[0]["detail"]["reason"] == "writer_not_allowed"
    # The controller never noticed: Auto throughout, no station left remote, the flow in the band.
    assert {r["mode"] for r in rows} == {"Auto"}
    assert not [e for e in read_events(rig.db, "alarm") if "local mode" in e["message"]]


def test_a_station_stopped_locally_is_accepted_not_fought(rig_factory, tmp_path):
    sc = write_scenario(tmp_path / "local.toml", "local-stop", 800.0,
                        '\n[[events]]\nkind = "local_stop"\nt_s = 200.0\nstation = "NPS2"\n')
    rig = rig_factory(sc)
    rig.finish()
    rows = rig.judge()
    alarms = [e["message"] for e in read_events(rig.db, "alarm")]
    assert "NPS2 stopped locally" in alarms
    modes = read_events(rig.db, "mode_change")
    # Accepted: the line goes on with NPS-1 alone (it holds a flow within every limit), not stopped.
    assert not [e for e in modes if e["data"]["to"] == "Stopping"]
    replan = [e for e in modes if e["data"]["reason"].startswith("station NPS2 stopped locally: running on NPS1")]
    assert replan, modes
    # Never a fight: after the stop the controller never commands NPS-2 to run, and the plant refused
    # no run command from it.
    after = [r for r in rows if r["t_s"] > replan[0]["t_s"]]
    assert after and all(r["run_2"] == 0 and r["speed_cmd_2"] == 0.0 for r in after)
    refused = [e for e in _events(rig.event_log) if e["kind"] == "write_refused"]
    assert refused == [], refused
    local = [e for e in _events(rig.event_log) if e["kind"] == "local_stop"]
    assert local and local[0]["station"] == "NPS2"
