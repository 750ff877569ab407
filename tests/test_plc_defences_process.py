"""The plant process defends itself, over loopback: allowed writers, active controller, stale frames,
pressure overrides against a faulty writer, local stop, the event log.

Real plant processes (``python -m plant_sim.process``), real pymodbus and asyncua clients. A rogue
client binds to 127.0.0.2 (Linux routes all of 127.0.0.0/8 to the loopback interface); the allowed
writer is 127.0.0.1, the default. Waits are on events (``wait_until``), never on fixed sleeps.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from asyncua import Client, ua
from pymodbus.client import ModbusTcpClient
from test_plant_process import (
    CODEC,
    IR,
    ROOT,
    STEADY_QUIET,
    TABLE,
    UNIT,
    Lockstep,
    f32,
    plant,
    scenario_file,
    twin,
)
from test_service_support import wait_until

from oilline.config import load_plant_config
from oilline.tagcodec import next_counter

ROGUE = "127.0.0.2"
CFG = load_plant_config()
P_MAX = CFG.limits.pressure_max_bar
DP_MAX = CFG.limits.station_dp_max_mpa * 10.0
S2_MIN = CFG.pipeline.stations[1].suction_pressure_min_bar
ILLEGAL_FUNCTION = 1


def decode(raw):
    return CODEC.decode_registers("input_register", IR[0], raw)


def lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def refused(response, code: int = ILLEGAL_FUNCTION) -> bool:
    return response.isError() and response.exception_code == code


def hr_values(ls: Lockstep) -> dict:
    return {k: r.value for k, r in ls.read_hr().items()}


def status(p) -> dict:
    answer = p.admin(cmd="status")
    assert answer["ok"], answer
    return answer


# ---------------------------------------------------------------- allowed writers


def test_a_writer_outside_the_allowed_addresses_changes_nothing(tmp_path):
    sc = scenario_file(tmp_path, STEADY_QUIET)
    truth, events = tmp_path / "truth.jsonl", tmp_path / "events.jsonl"
    core = twin(sc)
    cmd = dict(core.initial_commands)
    with plant("--scenario", sc, "--lockstep", "--truth-log", str(truth), "--event-log", str(events)) as p:
        assert p.info["allowed_writers"] == ["127.0.0.1"]
        ctl = Lockstep(p.port)  # the controller, from 127.0.0.1

        def step():
            raw = ctl.step()
            cmd.update({"heartbeat": ctl.heartbeat, "step_request": ctl.ack})
            assert core.step(cmd).input_image == raw, "the wire differs from the twin fed the controller's commands"
            return raw

        for _ in range(3):
            step()
        hr0, coils0 = hr_values(ctl), ctl.read_coils()
        rogue = ModbusTcpClient("127.0.0.1", port=p.port, timeout=3, retries=0, source_address=(ROGUE, 0))
        assert rogue.connect()
        assert not rogue.read_input_registers(IR[0], count=IR[1], device_id=UNIT).isError(), "reads are open"
        assert not rogue.read_coils(0, count=4, device_id=UNIT).isError()
        speeds = CODEC.encode_holding({"nps1_speed_setpoint": 1.1, "nps2_speed_setpoint": 1.1})[0][1]
        attempts = {
            "fc16 speeds": lambda: rogue.write_registers(0, speeds, device_id=UNIT),
            "fc16 speeds+heartbeat": lambda: rogue.write_registers(
                0, [*speeds, next_counter(ctl.heartbeat)], device_id=UNIT),
            "fc6 heartbeat": lambda: rogue.write_register(4, next_counter(ctl.heartbeat), device_id=UNIT),
            "fc5 run off": lambda: rogue.write_coil(2, False, device_id=UNIT),
            "fc15 coils": lambda: rogue.write_coils(0, [False, True, False, True], device_id=UNIT),
            "fc22 mode local": lambda: rogue.mask_write_register(address=5, and_mask=0, or_mask=0, device_id=UNIT),
            "fc23 step": lambda: rogue.readwrite_registers(read_address=0, read_count=2, write_address=7,
                                                            values=[next_counter(ctl.ack)], device_id=UNIT),
        }
        for what, attempt in attempts.items():
            assert refused(attempt()), what
        assert hr_values(ctl) == hr0 and ctl.read_coils() == coils0, "a refused write changed a register"
        for _ in range(5):  # the controller steps on: the model never saw the rogue's writes
            step()
        assert not any(ctl.read_di()[f"{s}_{b}"] for s in ("nps1", "nps2") for b in ("local_mode", "tripped"))
        st = status(p)
        assert st["refused_by_reason"]["writer_not_allowed"] == len(attempts)
        assert st["active_controller"].startswith("modbus 127.0.0.1:")
        # One event and one log line for the peer and reason (rate-limited), the rest counted.
        refusals = [e for e in lines(events) if e["kind"] == "write_refused"]
        assert len(refusals) == 1 and refusals[0]["peer"].startswith(f"modbus {ROGUE}:")
        assert refusals[0]["detail"]["reason"] == "writer_not_allowed" and refusals[0]["detail"]["exception"] == 1
        assert {"t_s", "wall_time", "kind", "station", "peer", "detail"} <= set(refusals[0])
        assert p.stderr().count("writer_not_allowed") == 1
        rogue.close()
        ctl.close()
    rows = lines(truth)
    assert len(rows) == 9  # the initial state and 8 steps
    assert all(r["running"] == [True, True] and r["tripped"] == [False, False] for r in rows)
    assert rows[-1]["speeds"] == pytest.approx(list(core.outputs.speeds), abs=0)


def test_allow_writer_option_replaces_the_config_and_holds_for_opcua_too(tmp_path):
    sc = scenario_file(tmp_path, STEADY_QUIET)
    with plant("--scenario", sc, "--lockstep", "--allow-writer", f"{ROGUE}/32", "--opcua", "--opcua-endpoint",
               "opc.tcp://127.0.0.1:0/oilpipe/plant") as p:
        assert p.info["allowed_writers"] == [f"{ROGUE}/32"]
        local = ModbusTcpClient("127.0.0.1", port=p.port, timeout=3, retries=0)
        assert local.connect()
        assert refused(local.write_register(4, 1, device_id=UNIT))  # 127.0.0.1 is no writer now
        ctl = Lockstep(p.port, source=ROGUE)
        out = decode(ctl.step(nps1_speed_setpoint=0.81))
        assert out["step_ack"].value == 1

        async def opcua_write_from_loopback():
            async with Client(p.info["opcua"], timeout=5) as c:
                idx = await c.get_namespace_index(TABLE.opcua.namespace_uri)
                node = c.get_node(ua.NodeId(TABLE.tag("nps1_speed_setpoint").opcua, idx))
                hb = c.get_node(ua.NodeId(TABLE.tag("heartbeat").opcua, idx))
                before = await node.read_value()  # reads are open
                codes = await c.write_values(
                    [node, hb], [ua.DataValue(ua.Variant(0.5, ua.VariantType.Float)),
                                 ua.DataValue(ua.Variant(ctl.heartbeat + 1, ua.VariantType.UInt16))],
                    raise_on_partial_error=False)
                return before, [x.value for x in codes], await node.read_value()

        before, codes, after = asyncio.run(opcua_write_from_loopback())
        assert codes == [ua.StatusCodes.BadUserAccessDenied] * 2
        assert before == after == f32(0.81)
        assert ctl.read_hr()["heartbeat"].value == ctl.heartbeat
        st = status(p)
        assert st["refused_by_reason"]["writer_not_allowed"] == 2  # one Modbus write, one OPC UA request
        local.close()
        ctl.close()
    bad = subprocess.run([sys.executable, "-m", "plant_sim.process", "--allow-writer", "10.0.0.0/40"],
                         capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert bad.returncode == 2 and "allowed_writers" in bad.stderr and "Traceback" not in bad.stderr


# ---------------------------------------------------------------- active controller, stale frames


def test_stale_frames_are_refused_and_a_newer_heartbeat_takes_over(tmp_path):
    sc = scenario_file(tmp_path, STEADY_QUIET)
    events = tmp_path / "events.jsonl"
    with plant("--scenario", sc, "--lockstep", "--event-log", str(events)) as p:
        a = Lockstep(p.port)
        a.step(nps1_speed_setpoint=0.82)
        hb = a.heartbeat
        before = hr_values(a)
        # After a partition the old write arrives again: the same heartbeat (or an older one) is refused
        # entirely, setpoints included; so is a heartbeat more than half the counter ahead.
        for old in (hb, (hb - 1) & 0xFFFF, (hb + 40000) & 0xFFFF):
            frame = CODEC.encode_holding({"nps1_speed_setpoint": 0.95, "nps2_speed_setpoint": 0.6, "heartbeat": old})
            assert len(frame) == 1 and frame[0][0] == 0  # one FC 16 write, registers 0-4
            assert refused(a.client.write_registers(0, frame[0][1], device_id=UNIT)), old
        assert hr_values(a) == before
        assert status(p)["refused_by_reason"]["stale_heartbeat"] == 3
        # A second allowed connection may not write while A is the active controller ...
        b = Lockstep(p.port)
        assert b.heartbeat == hb
        sp = CODEC.encode_holding({"nps1_speed_setpoint": 0.7})[0]
        assert refused(b.client.write_registers(sp[0], sp[1], device_id=UNIT))
        assert refused(b.client.write_coil(2, False, device_id=UNIT))  # NPS-2 run
        assert refused(b.client.write_coil(3, True, device_id=UNIT))  # NPS-2 trip reset
        assert status(p)["refused_by_reason"]["not_active_controller"] == 3
        # ... unless it takes over with a newer heartbeat (a restarted controller continues the counter),
        # in the same request as its commands: here all eight holding registers in one FC 16 write.
        out = decode(b.step(nps1_speed_setpoint=0.81, nps2_speed_setpoint=0.52, nps1_mode_request="remote",
                            nps2_mode_request="remote"))
        assert out["nps1_speed_target"].value == f32(0.81)
        st = status(p)
        a_port, b_port = a.client.socket.getsockname()[1], b.client.socket.getsockname()[1]
        assert st["active_controller"].startswith(f"modbus 127.0.0.1:{b_port} ")
        # A is no longer the active controller: its coils are refused, its next heartbeat is stale.
        assert refused(a.client.write_coil(0, True, device_id=UNIT))
        assert refused(a.client.write_register(4, next_counter(hb), device_id=UNIT))
        # B's connection closes: no active controller, and an allowed writer's coils are accepted again.
        b.close()
        wait_until(lambda: status(p)["active_controller"] is None, 10.0, what="active controller cleared on close")
        assert not a.client.write_coil(0, True, device_id=UNIT).isError()
        # A takes over again; then its heartbeat stalls (step requests only): the watchdog clears it.
        a.heartbeat, a.ack = next_counter(b.heartbeat), a.read_ir()["step_ack"].value  # B stepped meanwhile
        a.step(beat=False, heartbeat=a.heartbeat)
        assert status(p)["active_controller"].startswith(f"modbus 127.0.0.1:{a_port} ")
        for _ in range(3):
            a.step(beat=False)
        di = a.read_di()
        assert di["nps1_local_mode"] and di["nps2_local_mode"]
        assert status(p)["active_controller"] is None
        a.close()
    changes = [e["detail"]["reason"] for e in lines(events) if e["kind"] == "active_controller"]
    assert changes == ["first accepted heartbeat", "takeover with a newer heartbeat", "its connection closed",
                       "first accepted heartbeat", "the station watchdog expired"]
    kinds = [e["kind"] for e in lines(events)]
    assert "local_mode" in kinds and kinds.count("write_refused") == 2  # one per reason and minute


# ---------------------------------------------------------------- a faulty writer against the overrides


def check_truth(rows: list[dict]) -> dict:
    """Every running station's discharge and dP, NPS-2's suction while it runs, no trip; the extremes."""
    worst = {"discharge_bar": 0.0, "dp_bar": 0.0, "nps2_suction_bar": float("inf")}
    for r in rows:
        assert r["tripped"] == [False, False] and r["running"] == [True, True], r["t_s"]
        for d, s in zip(r["discharge_bar"], r["suction_bar"], strict=True):
            worst["discharge_bar"] = max(worst["discharge_bar"], d)
            worst["dp_bar"] = max(worst["dp_bar"], d - s)
        worst["nps2_suction_bar"] = min(worst["nps2_suction_bar"], r["suction_bar"][1])
    assert worst["discharge_bar"] <= P_MAX, worst
    assert worst["dp_bar"] <= DP_MAX, worst
    assert worst["nps2_suction_bar"] >= S2_MIN, worst
    return worst


@pytest.mark.parametrize("model", ["lumped", "moc"])
def test_a_faulty_writer_commanding_full_speed_in_lockstep_breaks_no_limit(tmp_path, model):
    truth, events = tmp_path / "truth.jsonl", tmp_path / "events.jsonl"
    with plant("--scenario", scenario_file(tmp_path, STEADY_QUIET), "--lockstep", "--plant-model", model,
               "--truth-log", str(truth), "--event-log", str(events)) as p:
        ls = Lockstep(p.port)
        for _ in range(300):  # 10 min of plant time
            out = decode(ls.step(nps1_speed_setpoint=1.1, nps2_speed_setpoint=1.1))
        di = ls.read_di()
        assert di["nps1_cutback_active"] and di["nps2_cutback_active"]
        assert CODEC.word_bits("nps2_status_word", out["nps2_status_word"].value)["cutback_active"]
        assert not di["nps1_tripped"] and not di["nps2_tripped"]
        assert out["nps1_speed_target"].value < 1.0 and out["nps2_speed_target"].value < 1.0
        st = status(p)["stations"]
        assert st["NPS1"]["override"] == "dp" and st["NPS2"]["override"] == "suction"
        ls.close()
    worst = check_truth(lines(truth))
    print(f"faulty writer, lockstep, {model}: " + ", ".join(f"{k} {v:.3f}" for k, v in worst.items()))
    starts = {(e["station"], e["detail"]["limit"]) for e in lines(events) if e["kind"] == "override_start"}
    assert {("NPS1", "dp"), ("NPS2", "suction")} <= starts


def test_a_faulty_writer_commanding_full_speed_in_real_time_breaks_no_limit(tmp_path):
    truth = tmp_path / "truth.jsonl"
    with plant("--scenario", scenario_file(tmp_path, STEADY_QUIET), "--time-scale", "25",
               "--truth-log", str(truth)) as p:
        c = ModbusTcpClient("127.0.0.1", port=p.port, timeout=3, retries=0)
        assert c.connect()
        hb = c.read_holding_registers(4, count=1, device_id=UNIT).registers[0]
        stop = threading.Event()
        errors: list = []

        def faulty_writer():  # writes 1.1/1.1 with a fresh heartbeat as fast as it can, between the steps
            nonlocal hb
            speeds = CODEC.encode_holding({"nps1_speed_setpoint": 1.1, "nps2_speed_setpoint": 1.1})[0][1]
            while not stop.is_set():
                hb = next_counter(hb)
                r = c.write_registers(0, [*speeds, hb], device_id=UNIT)
                if r.isError():
                    errors.append(r)
                time.sleep(0.005)

        th = threading.Thread(target=faulty_writer, daemon=True)
        th.start()
        reader = ModbusTcpClient("127.0.0.1", port=p.port, timeout=3, retries=0)
        assert reader.connect()

        def sim_time() -> float:
            r = reader.read_input_registers(IR[0], count=IR[1], device_id=UNIT)
            return decode(r.registers)["sim_time_s"].value

        wait_until(lambda: sim_time() >= 400.0, 120.0, interval_s=0.2, what="400 s of plant time")
        stop.set()
        th.join(10)
        assert not errors, errors[:3]
        di = CODEC.decode_bits("discrete_input", 0, reader.read_discrete_inputs(0, count=11, device_id=UNIT).bits)
        assert di["nps1_cutback_active"] and di["nps2_cutback_active"] and not di["nps2_tripped"]
        reader.close()
        c.close()
    worst = check_truth(lines(truth))
    print("faulty writer, real time x25: " + ", ".join(f"{k} {v:.3f}" for k, v in worst.items()))


# ---------------------------------------------------------------- local stop


def test_local_stop_clears_the_run_coil_refuses_run_until_the_release(tmp_path):
    truth, events = tmp_path / "truth.jsonl", tmp_path / "events.jsonl"
    with plant("--scenario", scenario_file(tmp_path, STEADY_QUIET), "--lockstep", "--truth-log", str(truth),
               "--event-log", str(events)) as p:
        ls = Lockstep(p.port)
        ls.step()
        cli = [sys.executable, "-m", "plant_sim.admin", "--admin", f"127.0.0.1:{p.info['admin']['port']}"]
        done = subprocess.run([*cli, "local-stop", "NPS2"], capture_output=True, text=True, timeout=30, cwd=ROOT)
        assert done.returncode == 0 and json.loads(done.stdout)["ok"], done.stdout + done.stderr
        out = decode(ls.step())
        word = CODEC.word_bits("nps2_status_word", out["nps2_status_word"].value)
        assert word["stopped_locally"] and not word["running"] and not word["run_command"]
        assert ls.read_di()["nps2_stopped_locally"] and not ls.read_di()["nps1_stopped_locally"]
        assert ls.read_coils()["nps2_run"] is False, "the PLC writes the run coil back to 0"
        # The supervisor asks for run: refused while latched, the coil is cleared again.
        ls.coils(nps2_run=True)
        for _ in range(3):
            out = decode(ls.step(nps2_speed_setpoint=0.52))
            assert ls.read_coils()["nps2_run"] is False and not ls.read_di()["nps2_running"]
        assert out["nps2_speed"].value < 0.52 - 0.1  # the drive ramps down
        assert p.admin(cmd="local_release", station="NPS2")["ok"]
        ls.step()
        di = ls.read_di()
        assert not di["nps2_stopped_locally"] and not di["nps2_running"], "starts on the next run command only"
        ls.coils(nps2_run=True)
        ls.step(nps2_speed_setpoint=0.52)
        assert ls.read_di()["nps2_running"] and ls.read_coils()["nps2_run"] is True
        assert p.admin(cmd="local_stop", station="NPS9")["ok"] is False  # unknown stations are refused
        ls.close()
    rows = lines(truth)
    stopped = [r["t_s"] for r in rows if r["stopped_locally"][1]]
    assert stopped == [4.0, 6.0, 8.0, 10.0]
    assert all(not r["running"][1] for r in rows if r["t_s"] in stopped)
    ev = [(e["kind"], e["station"], e["detail"].get("source")) for e in lines(events)]
    assert ("local_stop", "NPS2", "admin") in ev and ("local_release", "NPS2", "admin") in ev


def test_scenario_local_stop_event_and_its_release(tmp_path):
    sc = scenario_file(tmp_path, STEADY_QUIET + """
[[events]]
kind = "local_stop"
t_s = 10.0
station = "NPS1"
end_s = 20.0
""")
    core = twin(sc)
    cmd = dict(core.initial_commands)
    with plant("--scenario", sc, "--lockstep") as p:
        ls = Lockstep(p.port)
        seen = {}
        for _ in range(12):
            raw = ls.step()
            cmd.update({"heartbeat": ls.heartbeat, "step_request": ls.ack})
            res = core.step(cmd)
            cmd.update(res.write_backs)
            assert res.input_image == raw
            seen[res.time_s] = CODEC.word_bits("nps1_status_word", decode(raw)["nps1_status_word"].value)
        assert [t for t, w in seen.items() if w["stopped_locally"]] == [10.0, 12.0, 14.0, 16.0, 18.0]
        assert ls.read_coils()["nps1_run"] is False and not seen[24.0]["running"]
        ls.close()
