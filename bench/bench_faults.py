"""Detection of transmitter faults: threshold and time for each kind, in the closed loop.

Runs the offline study (the station PLCs, the study's noise: 0.005 m3/s on the
flow meters, 0.02 bar on the pressure transmitters) from steady operation at
0.55 m3/s with one fault from t = 200 s, for every flow and pressure
transmitter, several bias sizes and drift rates, and reports when the
validator first named the fault (simulation seconds after its start), the
error at that moment, the verdict, and what the plant's truth saw (limit
violations, the largest flow error).

    python bench/bench_faults.py [--controller mpc|pid] [--workers 2] [--json out.json]

The figures go to docs/safety.md ("Detection thresholds and times").
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor

FLOW_TAGS = ("flow_m3_s", "head_flow_m3_s")
PRESSURE_TAGS = ("nps1_suction_pressure_bar", "nps1_discharge_pressure_bar", "nps2_suction_pressure_bar",
                 "nps2_discharge_pressure_bar", "route_76km_pressure_bar", "tank_pressure_bar")
BIAS = {"flow": (0.005, 0.01, 0.02, 0.05, 0.15), "pressure": (0.05, 0.1, 0.3, 1.0, 3.0)}
DRIFT = {"flow": (2e-5, 5e-5, 1e-4, 5e-4), "pressure": (2e-4, 1e-3, 5e-3, 2e-2)}
FAULT_AT_S = 200.0
DURATION_S = 1400.0


def run_case(case: tuple[str, str, float, str]) -> dict:
    tag, fault, magnitude, controller = case
    from controller.settings import load_controller_settings
    from oilline.config import load_plant_config
    from oilline.scenarios import (
        NoiseConfig,
        Scenario,
        SensorFaultEvent,
        SetpointStep,
        ViscosityStep,
    )
    from oilpipe.study import evaluate, run_scenario

    sc = Scenario(
        name="fault", description="steady operation, one transmitter fault", duration_s=DURATION_S, cycle_s=2.0,
        startup_s=0.0, start_from_rest=False, setpoint=(SetpointStep(t_s=0.0, flow_m3_s=0.55),),
        viscosity=(ViscosityStep(t_s=0.0, m2_s=4e-6),),
        noise=NoiseConfig(flow_sigma_m3_s=0.005, pressure_sigma_bar=0.02, seed=11),
        events=(SensorFaultEvent(t_s=FAULT_AT_S, tag=tag, fault=fault, magnitude=magnitude),),
    )
    rec = run_scenario(sc, load_plant_config(), load_controller_settings(), controller)
    m = evaluate(rec)
    first = verdict = None
    for r in rec.rows:
        if r["t_s"] < FAULT_AT_S:
            continue
        for v in str(r["verdicts"]).split(","):
            if v.startswith(tag + ":"):
                first, verdict = r["t_s"], v.split(":")[1]
                break
        if first is not None:
            break
    final = {v.split(":")[0]: v.split(":")[1] for v in str(rec.rows[-1]["verdicts"]).split(",") if v}
    dt = None if first is None else first - FAULT_AT_S
    error = None if dt is None else (magnitude if fault == "bias" else magnitude * dt)
    return {"tag": tag, "fault": fault, "magnitude": magnitude, "controller": controller,
            "detected_after_s": dt, "error_at_detection": error, "first_verdict": verdict,
            "final_verdict": final.get(tag), "limit_violation_cycles": m["limit_violation_cycles"],
            "max_abs_error_l_s": m["max_abs_error_l_s"], "time_outside_band_s": m["time_outside_band_s"]}


def cases(controller: str) -> list[tuple[str, str, float, str]]:
    out = []
    for kind, tags in (("flow", FLOW_TAGS), ("pressure", PRESSURE_TAGS)):
        for tag in tags:
            out += [(tag, "bias", s * b, controller) for b in BIAS[kind] for s in (1.0, -1.0)]
            out += [(tag, "drift", d, controller) for d in DRIFT[kind]]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", choices=("mpc", "pid"), default="mpc")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", default=None, help="write every case as JSON here")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as ex:
        results = list(ex.map(run_case, cases(args.controller)))
    wall = time.perf_counter() - t0
    print(f"# {platform.node()} {platform.machine()}, Python {platform.python_version()}, "
          f"{len(results)} cases in {wall:.0f} s, controller {args.controller}")
    print("| transmitter | fault | size | named after [s] | error then | verdict (first/last) | "
          "violations | max |e| [l/s] |")
    print("|---|---|---|---|---|---|---|---|")
    for r in results:
        unit = "m3/s" if r["tag"].endswith("_m3_s") else "bar"
        size = f"{r['magnitude']:+g} {unit}" + ("/s" if r["fault"] == "drift" else "")
        det = "-" if r["detected_after_s"] is None else f"{r['detected_after_s']:.0f}"
        err = "-" if r["error_at_detection"] is None else f"{r['error_at_detection']:+.3g}"
        print(f"| {r['tag']} | {r['fault']} | {size} | {det} | {err} | {r['first_verdict']}/{r['final_verdict']} "
              f"| {r['limit_violation_cycles']} | {r['max_abs_error_l_s']:.1f} |")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
