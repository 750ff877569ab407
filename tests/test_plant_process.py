"""The plant process over loopback: real processes, real Modbus clients (pymodbus and pyModbusTCP).

Every test starts ``python -m plant_sim.process`` on free loopback ports
(``--port 0 --admin-port 0``; the process prints the bound ports), talks to
it, and terminates it. An in-process :class:`PlantCore` fed the same commands
is the twin the wire values are compared with, bit for bit.
"""

from __future__ import annotations

import json
import select
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from pymodbus.client import ModbusTcpClient
from pyModbusTCP.client import ModbusClient

from oilline.config import load_plant_config
from oilline.scenarios import load_scenario
from oilline.tagcodec import Reading, TagCodec, next_counter
from oilline.tags import Tag, load_tag_table
from plant_sim.admin import admin_request
from plant_sim.plc import load_plc_config
from plant_sim.process import PlantCore
from plant_sim.sensors import true_signals

ROOT = Path(__file__).resolve().parents[1]
TABLE = load_tag_table()
CODEC = TagCodec(TABLE)
UNIT = TABLE.modbus.unit_id
IR = CODEC.block("input_register")
HR = CODEC.block("holding_register")
DI = CODEC.block("discrete_input")
CO = CODEC.block("coil")

STEADY_QUIET = """
name = "steady-quiet"
duration_s = 86400.0
start_from_rest = false
[noise]
flow_sigma_m3_s = 0.0
pressure_sigma_bar = 0.0
seed = 3
"""


# ---------------------------------------------------------------- helpers (used by the other process tests too)


@dataclass
class PlantProc:
    proc: subprocess.Popen
    info: dict
    log: object = field(repr=False)

    @property
    def port(self) -> int:
        return self.info["modbus"]["port"]

    def admin(self, **payload) -> dict:
        return admin_request(payload, "127.0.0.1", self.info["admin"]["port"])

    def stderr(self) -> str:
        self.log.seek(0)  # type: ignore[attr-defined]
        return self.log.read().decode(errors="replace")  # type: ignore[attr-defined]


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


@contextmanager
def plant(*args: str, timeout_s: float = 20.0) -> Iterator[PlantProc]:
    """A plant process on free loopback ports; terminated (then killed) on exit."""
    log = tempfile.TemporaryFile()
    cmd = [sys.executable, "-m", "plant_sim.process", "--port", "0", "--admin-port", "0", *args]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=log)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
        line = proc.stdout.readline() if ready else b""  # type: ignore[union-attr]
        if not line:
            _stop(proc)
            log.seek(0)
            raise RuntimeError(f"plant did not start: {log.read().decode(errors='replace')[-3000:]}")
        p = PlantProc(proc, json.loads(line), log)
        yield p
    finally:
        _stop(proc)
        log.close()


def scenario_file(tmp_path: Path, text: str, name: str = "scenario.toml") -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def f32(x: float) -> float:
    return struct.unpack(">f", struct.pack(">f", x))[0]


class Lockstep:
    """A HIL client (pymodbus): commands + heartbeat + step request in one write, then one read per table.

    Like the controller it continues the plant's heartbeat counter (the PLC refuses a heartbeat that is
    not newer than the last accepted one); ``source`` binds the client to another loopback address.
    """

    def __init__(self, port: int, timeout_s: float = 5.0, source: str | None = None):
        self.client = ModbusTcpClient("127.0.0.1", port=port, timeout=timeout_s, retries=0,
                                      source_address=(source, 0) if source else None)
        assert self.client.connect()
        self.heartbeat = self.read_hr()["heartbeat"].value
        self.ack = self.read_ir()["step_ack"].value

    def close(self) -> None:
        self.client.close()

    def read_ir_raw(self) -> list[int]:
        r = self.client.read_input_registers(IR[0], count=IR[1], device_id=UNIT)
        assert not r.isError(), r
        return list(r.registers)

    def read_ir(self) -> dict[str, Reading]:
        return CODEC.decode_registers("input_register", IR[0], self.read_ir_raw())

    def read_di(self) -> dict[str, bool]:
        r = self.client.read_discrete_inputs(DI[0], count=DI[1], device_id=UNIT)
        assert not r.isError(), r
        return CODEC.decode_bits("discrete_input", DI[0], r.bits[: DI[1]])

    def read_hr(self) -> dict[str, Reading]:
        r = self.client.read_holding_registers(HR[0], count=HR[1], device_id=UNIT)
        assert not r.isError(), r
        return CODEC.decode_registers("holding_register", HR[0], r.registers)

    def read_coils(self) -> dict[str, bool]:
        r = self.client.read_coils(CO[0], count=CO[1], device_id=UNIT)
        assert not r.isError(), r
        return CODEC.decode_bits("coil", CO[0], r.bits[: CO[1]])

    def coils(self, **values: bool) -> None:
        for address, bits in CODEC.encode_coils(values):
            r = self.client.write_coils(address, bits, device_id=UNIT)
            assert not r.isError(), r

    def step(self, beat: bool = True, **commands) -> list[int]:
        """One lockstep cycle; returns the raw input-register block published for it.

        ``beat=False`` leaves the heartbeat out of the write (a supervisor whose heartbeat stalled).
        """
        values = dict(commands)
        if beat:
            self.heartbeat = next_counter(self.heartbeat)
            values["heartbeat"] = self.heartbeat
        self.ack = next_counter(self.ack)
        values["step_request"] = self.ack
        for address, regs in CODEC.encode_holding(values):
            r = self.client.write_registers(address, regs, device_id=UNIT)
            assert not r.isError(), r
        raw = self.read_ir_raw()
        assert CODEC.decode_registers("input_register", IR[0], raw)["step_ack"].value == self.ack
        return raw


def twin(scenario: str, seed: int | None = None) -> PlantCore:
    sc = load_scenario(scenario)
    if seed is not None:
        sc = sc.model_copy(update={"noise": sc.noise.model_copy(update={"seed": seed})})
    return PlantCore(load_plant_config(), sc, load_plc_config(), TABLE, lockstep=True)


def doc_decode(tag: Tag, regs: list[int]) -> float:
    """Decoding as docs/register-map.md states it, independent of oilline.tagcodec."""
    if tag.type == "float32":
        return struct.unpack(">f", struct.pack(">HH", regs[0], regs[1]))[0]
    if tag.type == "uint32":
        return ((regs[0] << 16) | regs[1]) * tag.scale
    return regs[0] * tag.scale


# ---------------------------------------------------------------- tests


def test_every_tag_reads_back_with_the_documented_scaling(tmp_path):
    sc = scenario_file(tmp_path, STEADY_QUIET)
    core = twin(sc)
    with plant("--scenario", sc, "--lockstep") as p:
        ls = Lockstep(p.port)
        cmd = dict(core.initial_commands)
        for _ in range(3):
            ls.step()
            cmd["heartbeat"] = ls.heartbeat
            cmd["step_request"] = ls.ack
            core.step(cmd)
        # pymodbus: whole input-register block in one request; every tag against its true value.
        raw = ls.read_ir_raw()
        truth = {k: f32(v) for k, v in true_signals(core.outputs, core.config.pipeline).items()}
        st = core.plcs.status()
        expected = {
            **truth,
            "quality_word": 0x3FF,  # ten measurements, every one good
            "step_ack": 3,
            "sim_time_s": 6.0,
            "overrun_count": 0,
            "nps1_status_word": 0b10001,  # running + run_command
            "nps2_status_word": 0b10001,
            "nps1_trip_cause": 0,
            "nps2_trip_cause": 0,
            "nps1_speed_target": f32(st[0].speed_target),
            "nps2_speed_target": f32(st[1].speed_target),
        }
        ir_tags = TABLE.in_table("input_register")
        assert {t.name for t in ir_tags} == set(expected)
        for t in ir_tags:
            value = doc_decode(t, raw[t.address - IR[0] : t.end - IR[0]])
            assert value == pytest.approx(expected[t.name], rel=0, abs=1e-9), t.name
        assert truth["flow_m3_s"] == pytest.approx(0.55, abs=1e-4)
        assert truth["head_flow_m3_s"] == truth["flow_m3_s"], "lumped model: one flow along the line"
        assert TABLE.tag("head_flow_m3_s").address == 31 and TABLE.tag("head_flow_m3_s").quality_bit == 9
        assert 8.0 < truth["nps2_suction_pressure_bar"] < 11.0

        di = ls.read_di()
        assert di == {"nps1_running": True, "nps1_tripped": False, "nps1_local_mode": False,
                      "nps1_cutback_active": False, "nps2_running": True, "nps2_tripped": False,
                      "nps2_local_mode": False, "nps2_cutback_active": False, "lockstep_mode": True,
                      "nps1_stopped_locally": False, "nps2_stopped_locally": False}
        assert [t.name for t in TABLE.in_table("discrete_input")][8:] == [
            "lockstep_mode", "nps1_stopped_locally", "nps2_stopped_locally"]
        assert ls.read_coils() == {"nps1_run": True, "nps1_trip_reset": False, "nps2_run": True,
                                   "nps2_trip_reset": False}
        hr = ls.read_hr()
        assert hr["nps1_speed_setpoint"].value == f32(core.initial_commands["nps1_speed_setpoint"])
        assert hr["heartbeat"].value == 3 and hr["step_request"].value == 3
        assert hr["nps1_mode_request"].value == 1 and hr["nps2_mode_request"].value == 1

        # pyModbusTCP, an independent client: the same registers, decoded by the documented rules.
        mb = ModbusClient(host="127.0.0.1", port=p.port, unit_id=UNIT, auto_open=True, timeout=3.0)
        regs = mb.read_input_registers(IR[0], IR[1])
        assert regs == raw
        assert mb.read_discrete_inputs(DI[0], DI[1]) == [di[t.name] for t in TABLE.in_table("discrete_input")]
        assert mb.read_coils(CO[0], CO[1]) == [True, False, True, False]
        assert mb.read_holding_registers(HR[0], HR[1])[4] == 3
        # An address outside the map is exception 2.
        assert mb.read_input_registers(IR[0] + IR[1], 1) is None and mb.last_except == 2
        mb.close()
        ls.close()


def test_writes_work_and_bad_writes_get_exception_3(tmp_path):
    sc = scenario_file(tmp_path, STEADY_QUIET)
    with plant("--scenario", sc, "--lockstep") as p:
        mb = ModbusClient(host="127.0.0.1", port=p.port, unit_id=UNIT, auto_open=True, timeout=3.0)
        good = CODEC.encode_holding({"nps1_speed_setpoint": 0.75, "nps2_speed_setpoint": 0.55})[0][1]
        assert mb.write_multiple_registers(0, good)
        assert mb.read_holding_registers(0, 4) == good
        assert mb.write_single_register(4, 1234) and mb.read_holding_registers(4, 1) == [1234]
        assert mb.write_single_coil(1, True) and mb.read_coils(1, 1) == [True]

        def refused(call, code=3):
            assert call() is False, "write accepted"
            assert mb.last_except == code, mb.last_except_as_txt

        refused(lambda: mb.write_multiple_registers(0, [*struct.unpack(">HH", struct.pack(">f", 1.2))]))  # > 1.1
        refused(lambda: mb.write_multiple_registers(2, [*struct.unpack(">HH", struct.pack(">f", -0.01))]))
        refused(lambda: mb.write_multiple_registers(0, [0x7FC0, 0x0000]))  # NaN
        refused(lambda: mb.write_single_register(1, 0))  # low word of a float alone
        refused(lambda: mb.write_multiple_registers(1, [0, 0x3F00]))  # straddles two floats
        refused(lambda: mb.write_single_register(5, 7))  # mode request: 0 or 1
        refused(lambda: mb.write_single_register(7, 5))  # step out of sequence
        refused(lambda: mb.write_single_register(8, 0), code=2)  # outside the map
        assert mb.read_holding_registers(0, 8)[:4] == good, "a refused write changed the registers"

        # pymodbus sees the same exception codes. Its connection is not the active controller (mb wrote
        # heartbeat 1234), so it carries the next heartbeat: the value check comes first.
        c = ModbusTcpClient("127.0.0.1", port=p.port, timeout=3, retries=0)
        assert c.connect()
        r = c.write_registers(2, [0x4000, 0x0000, 1235], device_id=UNIT)  # 2.0, heartbeat 1235
        assert r.isError() and r.exception_code == 3
        c.close()
        # Nothing refused reached the model: one step later the PLC targets the accepted setpoints (the
        # speed targets move toward them at the PLC's rate limit).
        ls = Lockstep(p.port)
        assert ls.heartbeat == 1234, "the client continues the plant's heartbeat"
        out = CODEC.decode_registers("input_register", IR[0], ls.step())
        assert ls.read_hr()["heartbeat"].value == 1235
        step = load_plc_config().speed_rate_max_per_s * 2.0
        core = twin(sc)
        st0 = core.plcs.status()
        assert out["nps1_speed_target"].value == f32(st0[0].speed_target - step)  # toward 0.75
        assert out["nps2_speed_target"].value == f32(st0[1].speed_target + step)  # toward 0.55
        # 7 value errors + 1 from pymodbus; the write outside the map is pymodbus's own exception 2.
        status = p.admin(cmd="status")
        assert status["refused_writes"] == 8 and status["illegal_address_requests"] == 1
        assert status["refused_by_reason"]["invalid_value"] == 7 and status["refused_by_reason"]["command_refused"] == 1
        ls.close()
        mb.close()
        log = p.stderr()
        assert "invalid_value: fc 16 at holding_register 0: nps1_speed_setpoint = " in log
        assert "refused Modbus request fc 6: address outside the map (exception 2)" in log


def test_lockstep_runs_are_identical_for_the_same_seed_and_match_the_twin():
    def run(seed: int, n: int = 60) -> tuple[list[list[int]], list[dict]]:
        series, di = [], []
        with plant("--scenario", "paper", "--lockstep", "--seed", str(seed)) as p:
            ls = Lockstep(p.port)
            ls.coils(nps1_run=True)
            for k in range(n):
                sp = min(0.02 * (k + 1), 0.9)
                series.append(ls.step(nps1_speed_setpoint=sp, nps2_speed_setpoint=0.0))
                di.append(ls.read_di())
            ls.close()
        return series, di

    a, di_a = run(11)
    b, di_b = run(11)
    assert a == b and di_a == di_b, "same seed, different series"
    c, _ = run(12)
    assert a != c, "a different seed gave the same series"
    # The in-process twin, fed the same commands, publishes the same registers bit for bit.
    core = twin("paper", seed=11)
    cmd = dict(core.initial_commands) | {"nps1_run": True}
    for k, regs in enumerate(a):
        cmd |= {"heartbeat": k + 1, "step_request": k + 1, "nps1_speed_setpoint": f32(min(0.02 * (k + 1), 0.9)),
                "nps2_speed_setpoint": 0.0}
        assert core.step(cmd).input_image == regs, f"step {k + 1}"
    last = CODEC.decode_registers("input_register", IR[0], a[-1])
    assert last["sim_time_s"].value == pytest.approx(120.0) and last["nps1_speed"].value > 0.5
    assert last["flow_m3_s"].value > 0.1 and di_a[-1]["nps1_running"] and not di_a[-1]["nps2_running"]


def test_real_time_clock_follows_the_time_scale_and_refuses_step_requests():
    with plant("--scenario", "paper", "--time-scale", "20") as p:  # 2 s cycles every 0.1 s
        c = ModbusTcpClient("127.0.0.1", port=p.port, timeout=3, retries=0)
        assert c.connect()

        def sim_time():
            r = c.read_input_registers(IR[0], count=IR[1], device_id=UNIT)
            return CODEC.decode_registers("input_register", IR[0], r.registers)

        t0, s0 = time.monotonic(), sim_time()["sim_time_s"].value
        time.sleep(1.5)
        t1, now = time.monotonic(), sim_time()
        rate = (now["sim_time_s"].value - s0) / (t1 - t0)
        assert 15.0 < rate < 25.0, rate
        assert now["step_ack"].value == round(now["sim_time_s"].value / 2.0) % 65536
        r = c.write_register(HR[0] + 7, next_counter(now["step_ack"].value), device_id=UNIT)
        assert r.isError() and r.exception_code == 3
        di = c.read_discrete_inputs(DI[0], count=DI[1], device_id=UNIT)
        assert not CODEC.decode_bits("discrete_input", DI[0], di.bits[: DI[1]])["lockstep_mode"]
        status = p.admin(cmd="status")
        assert status["lockstep"] is False and status["overruns"] <= 2
        c.close()


def test_a_slow_model_step_does_not_stall_modbus_answers():
    with plant("--scenario", "paper", "--lockstep", "--step-delay-s", "1.5") as p:
        stepper = ModbusClient(host="127.0.0.1", port=p.port, unit_id=UNIT, auto_open=True, timeout=5.0)
        reader = ModbusTcpClient("127.0.0.1", port=p.port, timeout=3, retries=0)
        assert reader.connect()
        import threading

        done = {}

        def step():
            t = time.monotonic()
            done["ok"] = stepper.write_multiple_registers(HR[0] + 4, [1, 1, 1, 1])  # heartbeat, modes, step 1
            done["s"] = time.monotonic() - t

        th = threading.Thread(target=step)
        th.start()
        time.sleep(0.1)
        latencies = []
        while th.is_alive():
            t = time.monotonic()
            r = reader.read_input_registers(IR[0], count=IR[1], device_id=UNIT)
            latencies.append(time.monotonic() - t)
            assert not r.isError()
            time.sleep(0.02)
        th.join()
        assert done["ok"] and done["s"] >= 1.5, done  # the step write answers after the step
        # Answered while the step ran: had a read waited for the step, at most one would have completed
        # before it ended (no wall-time bound on each answer: a loaded machine only makes them fewer).
        assert len(latencies) >= 3, latencies
        r = reader.read_input_registers(IR[0], count=IR[1], device_id=UNIT)
        assert CODEC.decode_registers("input_register", IR[0], r.registers)["step_ack"].value == 1
        reader.close()
        stepper.close()


def test_plant_fault_command_line_reaches_the_admin_channel():
    with plant("--lockstep") as p:
        cmd = [sys.executable, "-m", "plant_sim.admin", "--admin", f"127.0.0.1:{p.info['admin']['port']}"]
        out = subprocess.run([*cmd, "status"], capture_output=True, text=True, timeout=20, cwd=ROOT)
        assert out.returncode == 0, out.stderr
        assert json.loads(out.stdout)["ok"] is True and json.loads(out.stdout)["lockstep"] is True
        bad = subprocess.run([*cmd, "sensor", "no_such_tag", "freeze"], capture_output=True, text=True,
                             timeout=20, cwd=ROOT)
        assert bad.returncode == 1 and "unknown measurement" in bad.stdout
    # Bad configuration: a clear message and exit code 2, no traceback.
    out = subprocess.run([sys.executable, "-m", "plant_sim.process", "--scenario", "no-such-scenario"],
                         capture_output=True, text=True, timeout=20, cwd=ROOT)
    assert out.returncode == 2 and "unknown scenario 'no-such-scenario'" in out.stderr
    assert "Traceback" not in out.stderr


def test_the_moc_model_runs_behind_the_same_plc(tmp_path):
    sc = scenario_file(tmp_path, STEADY_QUIET)
    with plant("--scenario", sc, "--lockstep", "--plant-model", "moc") as p:
        assert p.info["plant_model"] == "moc"
        ls = Lockstep(p.port)
        for _ in range(5):
            out = CODEC.decode_registers("input_register", IR[0], ls.step())
        assert out["sim_time_s"].value == pytest.approx(10.0)
        assert out["flow_m3_s"].value == pytest.approx(0.55, abs=0.01)
        assert 8.0 < out["nps2_suction_pressure_bar"].value < 11.0
        assert out["quality_word"].value == 0x3FF
        # The head-station meter is the flow at the first grid node downstream of NPS-1: at a steady
        # state the same flow as at the tank farm.
        assert out["head_flow_m3_s"].value == pytest.approx(out["flow_m3_s"].value, abs=0.005)
        ls.close()
