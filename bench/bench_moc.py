"""Speed of the MOC plant against real time on the default grid.

Usage::

    .venv/bin/python bench/bench_moc.py [--cycles 3000] [--json]

Three workloads, each timed on the 2 s control cycle: steady operation at
0.55 m3/s (turbulent friction on every node), the start-up ramp from rest
(laminar and transition flows, draining and refilling of the slack line) and
a trip of both stations (column separation on a large part of the line).
The figure reported is simulated time / wall time; the issue asks for at
least 1000.
"""

from __future__ import annotations

import argparse
import json
import time

from oilline.config import PlantConfig
from oilline.hydraulics.line import Line
from oilline.hydraulics.steady import steady_flow, steady_point_for_flow
from plant_sim.moc_plant import MocPlant
from plant_sim.model import LumpedPlant

CYCLE_S = 2.0


def _time(plant, speeds_at, cycles: int) -> float:
    t0 = time.perf_counter()
    for k in range(cycles):
        plant.step(speeds_at(k), CYCLE_S)
    return time.perf_counter() - t0


def run(cycles: int) -> dict:
    cfg = PlantConfig()
    line = Line.from_config(cfg)
    nu = cfg.pipeline.viscosity_m2_s
    speeds = steady_point_for_flow(line, 0.55, nu).speeds
    q0 = steady_flow(line, speeds, nu)
    results: dict[str, dict] = {}

    def record(name: str, plant, speeds_at) -> None:
        wall = _time(plant, speeds_at, cycles)
        results[name] = {
            "simulated_s": cycles * CYCLE_S,
            "wall_s": wall,
            "speed_up": cycles * CYCLE_S / wall,
            "ms_per_cycle": 1e3 * wall / cycles,
        }

    moc = MocPlant(cfg, q0, speeds)
    record("moc steady 0.55 m3/s", moc, lambda k: speeds)

    ramp = cycles // 2
    record("moc start-up from rest", MocPlant(cfg), lambda k: tuple(n * min(1.0, (k + 1) / ramp) for n in speeds))

    tripped = MocPlant(cfg, q0, speeds)
    tripped.set_running(0, False)
    tripped.set_running(1, False)
    record("moc trip of both stations", tripped, lambda k: speeds)

    record("lumped steady (reference)", LumpedPlant(cfg, q0, speeds), lambda k: speeds)
    g = moc.grid
    return {
        "grid": {
            "nodes": g.n_nodes,
            "reaches_per_section": list(g.reaches),
            "dt_s": g.dt_s,
            "moc_steps_per_cycle": round(CYCLE_S / g.dt_s),
            "wave_speed_m_s": list(g.wave_speed_m_s),
        },
        "cycles": cycles,
        "results": results,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=3000, help="2 s cycles per workload (default 3000 = 100 min)")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = ap.parse_args()
    res = run(args.cycles)
    if args.json:
        print(json.dumps(res, indent=2))
        return
    g = res["grid"]
    print(
        f"grid: {g['nodes']} nodes, {g['reaches_per_section']} reaches, dt = {g['dt_s']} s "
        f"({g['moc_steps_per_cycle']} MOC steps per 2 s cycle), c = {g['wave_speed_m_s'][0]:.1f} m/s"
    )
    for name, r in res["results"].items():
        print(
            f"{name:30s} {r['simulated_s']:8.0f} s simulated in {r['wall_s']:6.2f} s: "
            f"{r['speed_up']:8.0f} x real time ({r['ms_per_cycle']:.3f} ms per cycle)"
        )


if __name__ == "__main__":
    main()
