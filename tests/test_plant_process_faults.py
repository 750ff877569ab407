"""Fault injection as it shows on the wire (admin channel and scenario events), and the OPC UA face."""

from __future__ import annotations

import asyncio
import math
import time

import pytest
from asyncua import Client, ua
from pymodbus.client import ModbusTcpClient
from pyModbusTCP.client import ModbusClient
from test_plant_process import (
    CODEC,
    HR,
    IR,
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

from oilline.tagcodec import NAN_REGISTERS, OVER_RANGE_REGISTERS
from plant_sim.sensors import true_signals


def decode(raw):
    return CODEC.decode_registers("input_register", IR[0], raw)


def regs_of(raw, name):
    t = TABLE.tag(name)
    return raw[t.address - IR[0] : t.end - IR[0]]


def test_each_sensor_fault_kind_on_the_wire(tmp_path):
    sc = scenario_file(tmp_path, STEADY_QUIET)
    core = twin(sc)
    faults = [
        ("flow_m3_s", "freeze", 0.0),
        ("nps2_suction_pressure_bar", "bias", -1.5),
        ("nps1_discharge_pressure_bar", "drift", 0.01),
        ("route_76km_pressure_bar", "spike", 5.0),
        ("tank_pressure_bar", "nan", 0.0),
        ("nps1_suction_pressure_bar", "dropout", 0.0),
        ("nps2_discharge_pressure_bar", "out_of_range", 0.0),
        ("head_flow_m3_s", "bias", -0.02),  # the head-station meter takes faults like any measurement
    ]
    with plant("--scenario", sc, "--lockstep") as p:
        ls = Lockstep(p.port)
        cmd = dict(core.initial_commands)

        def step(**kw):
            raw = ls.step(**kw)
            sent = {k: f32(v) if isinstance(v, float) else v for k, v in kw.items()}  # as the registers carry them
            cmd.update({"heartbeat": ls.heartbeat, "step_request": ls.ack, **sent})
            res = core.step(cmd)
            assert res.input_image == raw, "wire and twin differ"
            return raw, true_signals(core.outputs, core.config.pipeline)

        before, _ = step()
        for tag, fault, mag in faults:
            answer = p.admin(cmd="sensor_fault", tag=tag, fault=fault, magnitude=mag, duration_s=10.0)
            assert answer["ok"], answer
            core.add_sensor_fault(tag, fault, mag, 10.0)
        t0 = core.time_s
        series = []
        for _ in range(4):  # the flow moves: NPS-1 speeds up
            raw, true = step(nps1_speed_setpoint=0.9)
            series.append((raw, true, core.time_s))
        q = [decode(r)["quality_word"].value for r, _, _ in series]
        for (raw, true, t), word in zip(series, q, strict=True):
            d = decode(raw)
            assert d["flow_m3_s"].value == decode(series[0][0])["flow_m3_s"].value  # frozen ...
            assert d["nps2_suction_pressure_bar"].value == f32(true["nps2_suction_pressure_bar"] - 1.5)
            assert d["nps1_discharge_pressure_bar"].value == f32(true["nps1_discharge_pressure_bar"] + 0.01 * (t - t0))
            assert regs_of(raw, "tank_pressure_bar") == NAN_REGISTERS and d["tank_pressure_bar"].status == "nan"
            assert regs_of(raw, "nps1_suction_pressure_bar") == regs_of(before, "nps1_suction_pressure_bar")
            assert d["nps1_suction_pressure_bar"].status == "no_reading"
            assert regs_of(raw, "nps2_discharge_pressure_bar") == OVER_RANGE_REGISTERS
            assert d["nps2_discharge_pressure_bar"].status == "out_of_range"
            assert d["head_flow_m3_s"].value == f32(true["head_flow_m3_s"] - 0.02)
            # Quality: the PLC sees NaN, no reading and out-of-range; freeze, bias, drift, spike look good.
            bad = {TABLE.tag(n).quality_bit for n in
                   ("tank_pressure_bar", "nps1_suction_pressure_bar", "nps2_discharge_pressure_bar")}
            assert word == 0x3FF & ~sum(1 << b for b in bad)
        assert series[-1][1]["flow_m3_s"] > series[0][1]["flow_m3_s"] + 1e-3, "... while the true flow rose"
        spikes = [decode(r)["route_76km_pressure_bar"].value - f32(tr["route_76km_pressure_bar"])
                  for r, tr, _ in series]
        assert spikes[0] == pytest.approx(5.0, abs=1e-5) and all(abs(s) < 1e-5 for s in spikes[1:])
        # After duration_s every tag is clean again.
        raw, true = step()
        d = decode(raw)
        assert d["quality_word"].value == 0x3FF
        assert d["head_flow_m3_s"].value == f32(true["head_flow_m3_s"])
        assert d["flow_m3_s"].value == f32(true["flow_m3_s"])
        assert d["nps2_suction_pressure_bar"].value == f32(true["nps2_suction_pressure_bar"])
        # Unknown tags are refused by the admin channel, not silently ignored.
        assert p.admin(cmd="sensor_fault", tag="no_such_tag", fault="nan")["ok"] is False
        assert p.admin(cmd="sensor_fault", tag="flow_m3_s", fault="wobble")["ok"] is False
        ls.close()


def test_station_trip_and_viscosity_change_from_the_admin_channel(tmp_path):
    sc = scenario_file(tmp_path, STEADY_QUIET)
    with plant("--scenario", sc, "--lockstep") as p:
        ls = Lockstep(p.port)
        q0 = decode(ls.step())["flow_m3_s"].value
        assert p.admin(cmd="viscosity", m2_s=5.5e-6)["ok"]
        for _ in range(60):
            out = decode(ls.step())
        drop = q0 - out["flow_m3_s"].value
        assert 0.008 < drop < 0.016, drop  # physics-check.md: -12.3 l/s open loop at fixed speeds
        assert p.admin(cmd="status")["viscosity_m2_s"] == 5.5e-6
        assert p.admin(cmd="station_trip", station="NPS2")["ok"]
        out = decode(ls.step())
        di = ls.read_di()
        assert di["nps2_tripped"] and not di["nps2_running"] and not di["nps1_tripped"]
        assert CODEC.enum_name("nps2_trip_cause", out["nps2_trip_cause"].value) == "external"
        assert p.admin(cmd="station_trip", station="NPS9")["ok"] is False
        ls.close()


def test_no_answer_and_latency_from_the_admin_channel():
    with plant("--lockstep") as p:
        c = ModbusTcpClient("127.0.0.1", port=p.port, timeout=0.3, retries=0)
        assert c.connect()

        def read():
            t = time.monotonic()
            try:
                r = c.read_input_registers(IR[0], count=IR[1], device_id=UNIT)
                ok = not r.isError()
            except Exception:  # pymodbus raises ModbusIOException on a timeout
                ok = False
            return ok, time.monotonic() - t

        assert read()[0]
        assert p.admin(cmd="no_answer", duration_s=1.0)["ok"]
        mb = ModbusClient(host="127.0.0.1", port=p.port, unit_id=UNIT, auto_open=True, timeout=0.3)
        assert mb.write_single_register(HR[0] + 4, 4242) is False  # dropped: never written
        assert read()[0] is False
        time.sleep(1.0)
        c.close()
        assert c.connect()
        assert read()[0], "still silent after the no-answer window"
        assert mb.read_holding_registers(HR[0] + 4, 1) == [0]
        assert p.admin(cmd="status")["comm"]["dropped_requests"] >= 2

        assert p.admin(cmd="latency", latency_s=0.15, duration_s=5.0)["ok"]
        slow = ModbusTcpClient("127.0.0.1", port=p.port, timeout=2.0, retries=0)
        assert slow.connect()
        t = time.monotonic()
        assert not slow.read_input_registers(IR[0], count=IR[1], device_id=UNIT).isError()
        assert time.monotonic() - t >= 0.15  # a lower bound: no load makes an answer early
        delayed = p.admin(cmd="status")["comm"]["delayed_requests"]
        assert delayed >= 1
        assert p.admin(cmd="clear")["ok"]
        assert not slow.read_input_registers(IR[0], count=IR[1], device_id=UNIT).isError()
        assert p.admin(cmd="status")["comm"]["delayed_requests"] == delayed  # answered without the delay
        slow.close()
        mb.close()
        c.close()


def test_scenario_events_reach_the_wire(tmp_path):
    sc = scenario_file(tmp_path, STEADY_QUIET + """
[[events]]
kind = "sensor_fault"
t_s = 10.0
end_s = 14.0
tag = "flow_m3_s"
fault = "bias"
magnitude = 0.1

[[events]]
kind = "station_trip"
t_s = 20.0
station = "NPS2"

[[events]]
kind = "plant_fault"
t_s = 30.0
end_s = 40.0
fault = "latency"
latency_s = 0.2

[[events]]
kind = "plant_fault"
t_s = 50.0
end_s = 60.0
fault = "no_answer"

[[events]]
kind = "mode"
t_s = 4.0
mode = "manual"
""")
    core = twin(sc)
    # --time-scale 20: a 10 s plant fault lasts 0.5 wall seconds.
    with plant("--scenario", sc, "--lockstep", "--time-scale", "20") as p:
        ls = Lockstep(p.port, timeout_s=2.0)
        cmd = dict(core.initial_commands)
        by_time = {}
        for _ in range(15):  # to t = 30 s
            raw = ls.step()
            cmd.update({"heartbeat": ls.heartbeat, "step_request": ls.ack})
            assert core.step(cmd).input_image == raw
            by_time[core.time_s] = (decode(raw), true_signals(core.outputs, core.config.pipeline))
        for t in (10.0, 12.0):
            d, tr = by_time[t]
            assert d["flow_m3_s"].value == f32(tr["flow_m3_s"] + 0.1)
        for t in (8.0, 14.0):
            d, tr = by_time[t]
            assert d["flow_m3_s"].value == f32(tr["flow_m3_s"])
        assert by_time[18.0][0]["nps2_status_word"].value & 0b10 == 0
        assert CODEC.word_bits("nps2_status_word", by_time[20.0][0]["nps2_status_word"].value)["tripped"]
        # t = 30: the latency window is open now.
        t = time.monotonic()
        ls.read_ir_raw()
        assert time.monotonic() - t >= 0.2
        time.sleep(0.5)
        for _ in range(9):  # to t = 48 s
            ls.step()
        # The step to t = 50 s opens the no-answer window once its own answer is out.
        r = ls.client.write_registers(HR[0] + 4, [ls.heartbeat + 1, 1, 1, ls.ack + 1], device_id=UNIT)
        assert not r.isError()
        mb = ModbusClient(host="127.0.0.1", port=p.port, unit_id=UNIT, auto_open=True, timeout=0.2)
        assert mb.read_input_registers(IR[0], IR[1]) is None
        time.sleep(0.6)
        regs = mb.read_input_registers(IR[0], IR[1])
        assert regs is not None and decode(regs)["sim_time_s"].value == 50.0
        mb.close()
        ls.close()


def test_opcua_serves_the_same_tags(tmp_path):
    sc = scenario_file(tmp_path, STEADY_QUIET)
    with plant("--scenario", sc, "--lockstep", "--opcua", "--opcua-endpoint",
               "opc.tcp://127.0.0.1:0/oilpipe/plant") as p:
        ls = Lockstep(p.port)
        for _ in range(3):
            ls.step()
        assert p.admin(cmd="sensor_fault", tag="tank_pressure_bar", fault="nan")["ok"]
        assert p.admin(cmd="sensor_fault", tag="nps1_suction_pressure_bar", fault="dropout")["ok"]
        modbus = decode(ls.step())
        di = ls.read_di()
        hr = ls.read_hr()
        coils = ls.read_coils()

        async def check():
            async with Client(p.info["opcua"], timeout=5) as c:
                idx = await c.get_namespace_index(TABLE.opcua.namespace_uri)
                node = {t.name: c.get_node(ua.NodeId(t.opcua, idx)) for t in TABLE.tags}
                # Every tag: the same value as on Modbus, the measurement quality as its status code.
                for t in TABLE.tags:
                    dv = await node[t.name].read_data_value(raise_on_bad_status=False)
                    if t.table == "input_register":
                        r = modbus[t.name]
                        if r.status == "nan":
                            assert dv.StatusCode.value == ua.StatusCodes.BadSensorFailure, t.name
                            continue
                        expected = r.value
                        if r.status == "no_reading":
                            assert dv.StatusCode.value == ua.StatusCodes.UncertainLastUsableValue
                        else:
                            assert dv.StatusCode.is_good(), t.name
                    elif t.table == "discrete_input":
                        expected = di[t.name]
                    elif t.table == "coil":
                        expected = coils[t.name]
                    else:
                        expected = hr[t.name].value
                    assert dv.Value.Value == expected, t.name
                assert (await node["sim_time_s"].read_data_type_as_variant_type()) == ua.VariantType.Double
                assert (await node["sim_time_s"].read_value()) == pytest.approx(8.0)
                eu = await node["flow_m3_s"].get_child(f"{idx}:EURange")
                assert (await eu.read_value()).High == 2.0
                # The Modbus client is the active controller: a setpoint alone is refused, nothing applied.
                with pytest.raises(ua.UaStatusCodeError) as exc:
                    await node["nps1_speed_setpoint"].write_value(
                        ua.DataValue(ua.Variant(0.7, ua.VariantType.Float)))
                assert exc.value.code == ua.StatusCodes.BadUserAccessDenied
                # A stale heartbeat (not newer than the last accepted one) is refused too.
                hb = await node["heartbeat"].read_value()
                with pytest.raises(ua.UaStatusCodeError) as exc:
                    await node["heartbeat"].write_value(ua.DataValue(ua.Variant(hb, ua.VariantType.UInt16)))
                assert exc.value.code == ua.StatusCodes.BadUserAccessDenied
                # Setpoint and a newer heartbeat in one request take over as the active controller.
                await c.write_values([node["nps1_speed_setpoint"], node["heartbeat"]],
                                     [ua.DataValue(ua.Variant(0.81, ua.VariantType.Float)),
                                      ua.DataValue(ua.Variant(hb + 1, ua.VariantType.UInt16))])
                status = p.admin(cmd="status")
                assert status["active_controller"].startswith("opcua 127.0.0.1:"), status
                assert status["refused_by_reason"]["not_active_controller"] == 1
                assert status["refused_by_reason"]["stale_heartbeat"] == 1
                # Writes: good ones reach the PLC (visible on Modbus), bad ones are refused.
                with pytest.raises(ua.UaStatusCodeError) as exc:
                    await node["nps1_speed_setpoint"].write_value(
                        ua.DataValue(ua.Variant(1.5, ua.VariantType.Float)))
                assert exc.value.code == ua.StatusCodes.BadOutOfRange
                with pytest.raises(ua.UaStatusCodeError) as exc:
                    await node["flow_m3_s"].write_value(ua.DataValue(ua.Variant(1.0, ua.VariantType.Float)))
                assert exc.value.code == ua.StatusCodes.BadNotWritable
                with pytest.raises(ua.UaStatusCodeError) as exc:
                    await node["step_request"].write_value(ua.DataValue(ua.Variant(9, ua.VariantType.UInt16)))
                assert exc.value.code == ua.StatusCodes.BadOutOfRange
                # A lockstep step over OPC UA: the write returns once the new values are published.
                ack = await node["step_ack"].read_value()
                await node["heartbeat"].write_value(ua.DataValue(ua.Variant(hb + 2, ua.VariantType.UInt16)))
                await node["step_request"].write_value(ua.DataValue(ua.Variant(ack + 1, ua.VariantType.UInt16)))
                assert await node["step_ack"].read_value() == ack + 1
                return await node["nps1_speed_target"].read_value()

        target = asyncio.run(check())
        assert target == f32(0.81)  # within one cycle's rate limit of the steady 0.829
        assert ls.read_hr()["nps1_speed_setpoint"].value == f32(0.81)
        # The session closed with the client: no active controller until the next accepted heartbeat.
        wait_until(lambda: p.admin(cmd="status")["active_controller"] is None, 10.0, what="active controller cleared")
        assert decode(ls.read_ir_raw())["step_ack"].value == modbus["step_ack"].value + 1
        assert math.isnan(decode(ls.read_ir_raw())["tank_pressure_bar"].value)
        ls.close()
