"""Per-cycle compute of the adaptive MPC: the whole step (KF + RLS + target + QP) and the QP solve alone.

Runs the controller in closed loop with the lumped plant from the steady
point at 0.55 m^3/s (the study's line; on ``--line trunk-520``, the five-station
520 km line, at 1.40 m^3/s), flow noise sigma 0.005 m^3/s, viscosity jump
4e-6 -> 5.5e-6 m^2/s at a third of the run, and prints percentiles.

    .venv/bin/python bench/bench_mpc.py [--cycles 3600] [--solver daqp|clarabel|osqp] [--line study|trunk-520]

``step_ms`` is the wall time of ``AdaptiveMpc.step`` (the plant is outside
the timing), ``step_cpu_ms`` its thread CPU time (robust against a loaded
machine: time spent descheduled is not counted); ``qp_ms`` the backend call of the MPC's QP (DAQP: the
update of its kept workspace and the warm-started solve; Clarabel and OSQP: through qpsolvers, conversion
included); ``target_ms`` that of the steady-target QP on
the cycles that need the solver (the closed form serves the others).
"""

from __future__ import annotations

import argparse
import gc
import json
import time

import numpy as np

from controller.base import ProcessValues
from controller.mpc.adaptive import AdaptiveMpc
from controller.mpc.settings import AdaptiveMpcSettings, MpcSettings
from oilline.config import line_config_path, load_plant_config
from oilline.hydraulics.line import Line
from oilline.hydraulics.steady import steady_point_for_flow
from plant_sim.model import LumpedPlant

FLOWS_M3_S = {"study": 0.55, "trunk-520": 1.40}
"""The operating point of each line: inside the range every station holds at both viscosities."""


def run(cycles: int, solver: str = "daqp", seed: int = 1, line_name: str = "study") -> dict:
    cfg = load_plant_config(line_config_path(line_name))
    line = Line.from_config(cfg)
    flow = FLOWS_M3_S[line_name]
    st = steady_point_for_flow(line, flow, 4e-6)
    plant = LumpedPlant(cfg, flow_m3_s=flow, speeds=st.speeds)
    ctl = AdaptiveMpc(cfg, AdaptiveMpcSettings(mpc=MpcSettings(solver=solver)), 2.0)
    rng = np.random.default_rng(seed)
    applied, out = st.speeds, plant.outputs
    step_ms, cpu_ms, qp_ms, target_ms, iters = [], [], [], [], []
    gc.collect()
    for k in range(cycles):
        if k == cycles // 3:
            plant.set_viscosity(5.5e-6)
        pv = ProcessValues(t_s=2.0 * k, flow_m3_s=out.flow_m3_s + 0.005 * rng.standard_normal(),
                           speeds=out.speeds, suction_bar=out.suction_bar, discharge_bar=out.discharge_bar,
                           route_pressure_bar=out.route_pressure_bar)
        t0, c0 = time.perf_counter(), time.thread_time()
        o = ctl.step(pv, flow, applied)
        step_ms.append((time.perf_counter() - t0) * 1e3)
        cpu_ms.append((time.thread_time() - c0) * 1e3)
        d = o.diagnostics
        qp_ms.append(float(d["qp_solve_ms"]))
        iters.append(float(d["qp_iterations"]))
        if d.get("target_status") == "solved":
            target_ms.append(float(d["target_solve_ms"]))
        applied = o.speeds
        out = plant.step(applied, 2.0)

    pct = percentiles
    return {"line": line_name, "stations": len(cfg.pipeline.stations), "solver": solver, "cycles": cycles,
            "step_ms": pct(step_ms), "step_cpu_ms": pct(cpu_ms),
            "qp_ms": pct(qp_ms),
            "target_qp_ms": pct(target_ms), "target_qp_cycles": len(target_ms),
            "qp_iterations_p50": float(np.percentile(iters, 50))}


def percentiles(v) -> dict | None:
    """p50, p99 and max of a sample (None for an empty one)."""
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)), "max": float(np.max(v))} if v else None


def cli(run_fn, default_cycles: int, doc: str, lines: bool = False) -> None:
    """The MPC benchmarks' command line: --cycles, --solver (and --line where ``lines``); prints the result as JSON."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=default_cycles)
    ap.add_argument("--solver", default="daqp", choices=["daqp", "clarabel", "osqp"])
    if lines:
        ap.add_argument("--line", default="study", choices=sorted(FLOWS_M3_S))
    args = ap.parse_args()
    result = run_fn(args.cycles, args.solver, line_name=args.line) if lines else run_fn(args.cycles, args.solver)
    print(json.dumps(result, indent=2))


def main() -> None:
    cli(run, 3600, __doc__, lines=True)


if __name__ == "__main__":
    main()
