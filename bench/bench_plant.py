"""Benchmark of the plant process: Modbus round trip of one control cycle, and lockstep throughput.

Starts ``python -m plant_sim.process`` on free loopback ports and measures

1. the round trip of one control cycle's I/O, as the controller will do it:
   read the input-register block, read the discrete-input block, write the
   holding-register block (speed setpoints, heartbeat, mode requests); the
   plant runs in real time (``--time-scale 1``); p50 / p99 / max over N cycles;
2. lockstep throughput over the 150-minute study (4500 cycles of 2 s):
   per cycle one write (commands + step request, answered once the step is
   published) and one read of the input-register block (plus, in the second
   variant, the discrete inputs);
3. the bare model step (``PlantCore.step``, in process) for reference.

Usage::

    .venv/bin/python bench/bench_plant.py            # full run
    .venv/bin/python bench/bench_plant.py --cycles 500 --rtt-cycles 500
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

from pymodbus.client import AsyncModbusTcpClient

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from oilline.config import load_plant_config  # noqa: E402
from oilline.scenarios import load_scenario  # noqa: E402
from oilline.tagcodec import TagCodec, next_counter  # noqa: E402
from oilline.tags import load_tag_table  # noqa: E402
from plant_sim.plc import load_plc_config  # noqa: E402
from plant_sim.process import PlantCore  # noqa: E402

CODEC = TagCodec(load_tag_table())
UNIT = CODEC.table.modbus.unit_id
IR = CODEC.block("input_register")
DI = CODEC.block("discrete_input")


def start(*args: str) -> tuple[subprocess.Popen, dict]:
    cmd = [sys.executable, "-m", "plant_sim.process", "--port", "0", "--admin-port", "0",
           "--log-level", "WARNING", *args]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = proc.stdout.readline()  # type: ignore[union-attr]
    if not line:
        proc.kill()
        raise RuntimeError("plant did not start")
    return proc, json.loads(line)


def stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q * (len(s) - 1))))]


async def control_cycle_rtt(port: int, cycles: int) -> dict:
    c = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=3, retries=0)
    await c.connect()
    hb = 0
    times = []
    for k in range(cycles + 50):
        hb = next_counter(hb)
        writes = CODEC.encode_holding({"nps1_speed_setpoint": 0.8, "nps2_speed_setpoint": 0.52, "heartbeat": hb,
                                       "nps1_mode_request": 1, "nps2_mode_request": 1})
        t = time.perf_counter()
        ir = await c.read_input_registers(IR[0], count=IR[1], device_id=UNIT)
        di = await c.read_discrete_inputs(DI[0], count=DI[1], device_id=UNIT)
        for address, regs in writes:
            w = await c.write_registers(address, regs, device_id=UNIT)
            assert not w.isError()
        CODEC.decode_registers("input_register", IR[0], ir.registers)
        CODEC.decode_bits("discrete_input", DI[0], di.bits[: DI[1]])
        dt = time.perf_counter() - t
        if k >= 50:  # warm-up
            times.append(dt)
    c.close()
    ms = [t * 1e3 for t in times]
    return {"cycles": len(ms), "p50_ms": round(pct(ms, 0.5), 3), "p99_ms": round(pct(ms, 0.99), 3),
            "max_ms": round(max(ms), 3), "mean_ms": round(statistics.fmean(ms), 3)}


async def lockstep_throughput(port: int, cycles: int, read_di: bool) -> dict:
    c = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=5, retries=0)
    await c.connect()
    await c.write_coils(0, [True, False, True, False], device_id=UNIT)
    r = await c.read_input_registers(IR[0], count=IR[1], device_id=UNIT)
    ack = CODEC.decode_registers("input_register", IR[0], r.registers)["step_ack"].value
    hb = 0
    t0 = time.perf_counter()
    for _ in range(cycles):
        hb, ack = next_counter(hb), next_counter(ack)
        for address, regs in CODEC.encode_holding({"nps1_speed_setpoint": 0.83, "nps2_speed_setpoint": 0.52,
                                                   "heartbeat": hb, "nps1_mode_request": 1,
                                                   "nps2_mode_request": 1, "step_request": ack}):
            w = await c.write_registers(address, regs, device_id=UNIT)
            assert not w.isError(), w
        r = await c.read_input_registers(IR[0], count=IR[1], device_id=UNIT)
        if read_di:
            await c.read_discrete_inputs(DI[0], count=DI[1], device_id=UNIT)
    elapsed = time.perf_counter() - t0
    out = CODEC.decode_registers("input_register", IR[0], r.registers)
    assert out["step_ack"].value == ack
    c.close()
    return {"cycles": cycles, "requests_per_cycle": 3 if read_di else 2, "wall_s": round(elapsed, 3),
            "cycles_per_s": round(cycles / elapsed, 1), "sim_time_s": out["sim_time_s"].value}


def core_step_rate(cycles: int) -> dict:
    core = PlantCore(load_plant_config(), load_scenario("paper"), load_plc_config(), CODEC.table, lockstep=True)
    cmd = dict(core.initial_commands) | {"nps1_run": True, "nps2_run": True, "nps1_speed_setpoint": 0.83,
                                         "nps2_speed_setpoint": 0.52}
    t0 = time.perf_counter()
    for k in range(cycles):
        cmd["heartbeat"] = k & 0xFFFF
        core.step(cmd)
    elapsed = time.perf_counter() - t0
    return {"cycles": cycles, "wall_s": round(elapsed, 3), "cycles_per_s": round(cycles / elapsed, 1)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=4500, help="lockstep cycles (default: the 150-min study)")
    parser.add_argument("--rtt-cycles", type=int, default=2000, help="control cycles for the round trip")
    args = parser.parse_args()
    results: dict = {}
    proc, info = start("--scenario", "paper", "--time-scale", "1")
    try:
        results["control_cycle_rtt"] = asyncio.run(control_cycle_rtt(info["modbus"]["port"], args.rtt_cycles))
    finally:
        stop(proc)
    for read_di in (False, True):
        proc, info = start("--scenario", "paper", "--lockstep")
        try:
            key = "lockstep_write_read_ir_di" if read_di else "lockstep_write_read_ir"
            results[key] = asyncio.run(lockstep_throughput(info["modbus"]["port"], args.cycles, read_di))
        finally:
            stop(proc)
    results["model_core_in_process"] = core_step_rate(args.cycles)
    print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
