"""The offline study's record of a lockstep HIL run, recovered from its historian by replaying the plant.

An application on top of the controller service (its historian files) and the plant process (its core):
the control path itself never imports the plant.
"""

from __future__ import annotations

from pathlib import Path

from controller.service.historian import read_cycles, read_measurements, verdicts
from oilline.signals import station_tag
from oilline.tagcodec import float32_to_registers, registers_to_float32
from oilline.tags import load_tag_table
from oilpipe.study import RunRecord, record_row
from plant_sim.plc import load_plc_config
from plant_sim.process import PlantCore


def replay_study_record(
    path: Path | str,
    scenario,
    plant_config,
    controller: str,
    run_id: int | None = None,
    tags_path: Path | str | None = None,
    plc_path: Path | str | None = None,
):
    """The offline study's :class:`~oilpipe.study.RunRecord` of a lockstep HIL run, from its historian.

    The plant process exposes only measured tags, so the true values the
    study's metrics need are recovered by replay: a lockstep plant is
    deterministic, and the historian holds every command the service wrote
    (speeds as the plant decoded them: float32). The recorded commands are
    fed, cycle by cycle, to the plant process's own core
    (:class:`plant_sim.process.PlantCore`, built from the same scenario and
    configs); the replay is checked against the historian, every measured
    value bit for bit. Returns ``(record, check)`` with ``check`` counting
    the cycles and the measurement mismatches (0 when the replay is exact).

    Analysis only (tests, benchmarks, the HIL run's report): the control path never imports the plant.
    """
    def f32(x: float) -> float:
        return registers_to_float32(float32_to_registers(x))

    cycles = read_cycles(path, run_id)
    meas = read_measurements(path)
    table = load_tag_table(tags_path)
    plant = PlantCore(plant_config, scenario, load_plc_config(plc_path), table, lockstep=True)
    names = [s.name for s in plant_config.pipeline.stations]
    commands = dict(plant.initial_commands)
    image = plant.initial.input_image
    rec = RunRecord(controller=controller, scenario=scenario, plant=plant_config)
    mismatches = 0
    time_mismatches = 0
    ir0, _ = plant.codec.block("input_register")
    for row in cycles:
        out = plant.outputs
        if abs(out.time_s - row["plant_time_s"]) > 1e-6:
            time_mismatches += 1
        published = plant.codec.decode_registers("input_register", ir0, image)
        for tag, m in meas.get(row["id"], {}).items():
            r = published[tag]
            same = (r.good == (m["quality"] in ("good", "stale"))) and (
                not r.good or float(r.value) == float(m["value"]))
            mismatches += int(not same)
        d = dict(row["diagnostics"])
        for key in ("flow_estimate_m3_s", "disturbance_estimate_m3_s", "a_hat", "fallback_rung"):
            d[key] = row[key]
        rec.rows.append(record_row(
            row["t_s"], out, meas.get(row["id"], {}).get("flow_m3_s", {}).get("value"), row["setpoint_m3_s"],
            (row["speed_cmd_1"], row["speed_cmd_2"]), d, row["mode"], row["status"], row["core_ms"],
            verdicts(meas.get(row["id"], {})), stations=names,
        ))
        if row["wrote"]:
            for k, n in enumerate(names):
                commands[station_tag(n, "speed_setpoint")] = f32(row[f"speed_cmd_{k + 1}"])
                commands[station_tag(n, "mode_request")] = 1
                if row["wrote_coils"]:
                    commands[station_tag(n, "run")] = bool(row[f"run_{k + 1}"])
            commands["heartbeat"] = int(row["heartbeat"])
        result = plant.step(commands)
        commands.update(result.write_backs)
        image = result.input_image
    check = {"cycles": len(cycles), "measurement_mismatches": mismatches, "time_mismatches": time_mismatches}
    return rec, check
