"""Station PLC behaviour seen on the wire: watchdog and local mode, cut-back, suction trip and its latch."""

from __future__ import annotations

import time

import pytest
from pymodbus.client import ModbusTcpClient
from test_plant_process import (
    CODEC,
    DI,
    HR,
    IR,
    STEADY_QUIET,
    UNIT,
    Lockstep,
    f32,
    plant,
    scenario_file,
)

from oilline.config import load_plant_config
from plant_sim.plc import load_plc_config, local_safe_speeds

PLC = load_plc_config()
CFG = load_plant_config()


def decode(raw):
    return CODEC.decode_registers("input_register", IR[0], raw)


def test_watchdog_local_mode_in_lockstep_exactly_after_watchdog_cycles(tmp_path):
    assert PLC.watchdog_cycles == 3
    with plant("--scenario", scenario_file(tmp_path, STEADY_QUIET), "--lockstep") as p:
        ls = Lockstep(p.port)
        for _ in range(2):
            ls.step()
        entry = decode(ls.read_ir_raw())
        speeds = (entry["nps1_speed"].value, entry["nps2_speed"].value)
        for k in (1, 2):
            ls.step(beat=False, nps1_speed_setpoint=0.9)  # commands still flow, the heartbeat does not
            di = ls.read_di()
            assert not di["nps1_local_mode"] and not di["nps2_local_mode"], f"local after {k} stale cycles"
        out = decode(ls.step(beat=False, nps1_speed_setpoint=0.9))
        di = ls.read_di()
        assert di["nps1_local_mode"] and di["nps2_local_mode"], "not local after 3 stale cycles"
        assert CODEC.word_bits("nps1_status_word", out["nps1_status_word"].value)["local_mode"]
        hr = ls.read_hr()
        assert hr["nps1_mode_request"].value == 0 and hr["nps2_mode_request"].value == 0, "PLC clears the request"
        # Local mode holds the speed at entry (the 0.9 setpoint never took effect: the 2 cycles ramped toward it
        # at the PLC's rate limit).
        held = (out["nps1_speed_target"].value, out["nps2_speed_target"].value)
        assert held[1] == pytest.approx(speeds[1], abs=1e-6)
        assert held[0] == pytest.approx(speeds[0] + 2 * PLC.speed_rate_max_per_s * 2.0, abs=1e-6)
        hold_cycles = int(PLC.local_hold_s / 2.0)
        for _ in range(hold_cycles - 1):
            out = decode(ls.step(beat=False, nps1_speed_setpoint=0.9))
            assert (out["nps1_speed_target"].value, out["nps2_speed_target"].value) == held
        for _ in range(5):  # then the ramp toward the safe speeds at local_ramp_per_s
            prev = out
            out = decode(ls.step(beat=False))
        ramp = PLC.local_ramp_per_s * 2.0
        safe1, safe2 = local_safe_speeds(PLC, CFG)
        t1, t2 = out["nps1_speed_target"].value, out["nps2_speed_target"].value
        assert abs(t1 - safe1) < abs(held[0] - safe1) and abs(t2 - safe2) <= abs(held[1] - safe2)
        assert abs(t1 - prev["nps1_speed_target"].value) <= ramp + 1e-6
        # Heartbeat back but no request: still local. Heartbeat and request: remote in that very cycle.
        ls.step()
        assert ls.read_di()["nps1_local_mode"]
        sp = f32(t1 - 0.01)  # within one scan's rate limit of the local target
        out = decode(ls.step(nps1_mode_request="remote", nps2_mode_request="remote", nps1_speed_setpoint=sp))
        di = ls.read_di()
        assert not di["nps1_local_mode"] and not di["nps2_local_mode"]
        assert out["nps1_speed_target"].value == sp
        ls.close()


def test_watchdog_in_real_time_within_the_configured_time(tmp_path):
    scale = 10.0  # 2 s cycles every 0.2 s of wall time
    cycle_wall = 2.0 / scale
    with plant("--scenario", scenario_file(tmp_path, STEADY_QUIET), "--time-scale", str(scale)) as p:
        c = ModbusTcpClient("127.0.0.1", port=p.port, timeout=3, retries=0)
        assert c.connect()

        def local() -> tuple[bool, bool]:
            r = c.read_discrete_inputs(DI[0], count=DI[1], device_id=UNIT)
            bits = CODEC.decode_bits("discrete_input", DI[0], r.bits[: DI[1]])
            return bits["nps1_local_mode"], bits["nps2_local_mode"]

        hb = 0

        def beat(seconds: float, request: bool = False) -> None:
            nonlocal hb
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                hb = (hb + 1) & 0xFFFF
                regs = [hb, 1, 1] if request else [hb]
                assert not c.write_registers(HR[0] + 4, regs, device_id=UNIT).isError()
                time.sleep(cycle_wall / 4)

        beat(1.0)
        assert local() == (False, False)
        stopped = time.monotonic()
        while local() != (True, True):
            assert time.monotonic() - stopped < 3.0, "the watchdog never fired"
            time.sleep(0.01)
        # When it expires exactly is tested on an injected clock (test_shipped_watchdog): a stopwatch here
        # would start late on a loaded machine and prove nothing either way.
        beat(0.5)
        assert local() == (True, True), "back to remote without a request"
        beat(0.6, request=True)
        assert local() == (False, False)
        c.close()


def test_discharge_above_pmax_cuts_back(tmp_path):
    # The reactive cut-back is the last backstop: here without the overrides (which act before P_max) and
    # without the rate limit, so the discharge does rise above P_max.
    plc = tmp_path / "plc.toml"
    plc.write_text("[plc]\npressure_overrides = false\nspeed_rate_max_per_s = 10.0\n")
    with plant("--scenario", scenario_file(tmp_path, STEADY_QUIET), "--lockstep", "--plc", str(plc)) as p:
        ls = Lockstep(p.port)
        ls.coils(nps2_run=False)
        peak, seen = 0.0, False
        for _ in range(50):
            out = decode(ls.step(nps1_speed_setpoint=1.1))
            peak = max(peak, out["nps1_discharge_pressure_bar"].value)
            seen |= ls.read_di()["nps1_cutback_active"]
        assert seen, "no cut-back although the discharge rose above P_max"
        # Without the interlock 1.1 with NPS-2 off gives about 50 bar. The PLC acts once per 2 s cycle while
        # the drive gains 0.1 per cycle, so the discharge overshoots P_max by a few bar before the cut-back
        # holds it below P_max (docs/plant-simulator.md).
        assert 40.0 < peak < 48.0, peak
        assert out["nps1_discharge_pressure_bar"].value < 40.0
        assert out["nps1_speed"].value < 1.0 and out["nps1_speed_target"].value < 1.0
        ls.close()


def test_nps2_suction_trip_latches_until_reset(tmp_path):
    with plant("--scenario", scenario_file(tmp_path, STEADY_QUIET), "--lockstep") as p:
        ls = Lockstep(p.port)
        tripped_at = None
        for k in range(15):
            out = decode(ls.step(nps1_speed_setpoint=0.7))
            if ls.read_di()["nps2_tripped"]:
                tripped_at = k
                break
        assert tripped_at is not None, "NPS-2 suction fell below 8 bar and it did not trip"
        assert out["nps2_suction_pressure_bar"].value < 8.0
        assert CODEC.enum_name("nps2_trip_cause", out["nps2_trip_cause"].value) == "suction_low"
        assert ls.read_coils()["nps2_run"] is False, "the PLC clears the run coil on a trip"
        # Latched: suction recovers, the supervisor asks for run again; the station stays tripped and stopped.
        ls.coils(nps2_run=True)
        for _ in range(10):
            out = decode(ls.step(nps1_speed_setpoint=0.83))
        di = ls.read_di()
        assert di["nps2_tripped"] and not di["nps2_running"]
        assert out["nps2_suction_pressure_bar"].value > 8.0 and out["nps2_speed"].value == 0.0
        assert ls.read_coils()["nps2_run"] is False
        # Reset: the latch clears, the reset coil reads back 0, the station waits for its run command.
        ls.coils(nps2_trip_reset=True)
        out = decode(ls.step(nps1_speed_setpoint=0.83))
        di = ls.read_di()
        assert not di["nps2_tripped"] and not di["nps2_running"]
        assert out["nps2_trip_cause"].value == 0 and ls.read_coils()["nps2_trip_reset"] is False
        ls.coils(nps2_run=True)
        ls.step(nps1_speed_setpoint=0.83, nps2_speed_setpoint=0.52)
        assert ls.read_di()["nps2_running"]
        ls.close()


def test_no_suction_trip_during_a_start_up_from_rest():
    with plant("--scenario", "paper", "--lockstep") as p:
        ls = Lockstep(p.port)
        ls.coils(nps1_run=True)  # NPS-2 stays stopped until its suction is built up
        low_seen = False
        for k in range(80):
            out = decode(ls.step(nps1_speed_setpoint=min(0.01 * (k + 1), 0.8), nps2_speed_setpoint=0.5))
            low_seen |= out["nps2_suction_pressure_bar"].value < 8.0
            assert not ls.read_di()["nps2_tripped"], f"NPS-2 tripped at step {k + 1} while stopped"
        assert low_seen, "the test never saw NPS-2 suction below its limit"
        assert out["nps2_suction_pressure_bar"].value > 8.0
        ls.coils(nps2_run=True)
        for _ in range(10):
            out = decode(ls.step(nps1_speed_setpoint=0.83, nps2_speed_setpoint=0.52))
        di = ls.read_di()
        assert di["nps2_running"] and not di["nps2_tripped"]
        ls.close()
