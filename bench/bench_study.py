"""Benchmark: wall time of the offline study and per-cycle compute, per controller.

Usage: python bench/bench_study.py [--scenario paper] [--controllers pid,mpc] [--repeat 3]
Prints one line per controller; measures, asserts nothing.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

from controller.settings import load_controller_settings
from oilline.config import load_plant_config
from oilline.scenarios import load_scenario
from oilpipe.study import evaluate, run_scenario


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--controllers", default="pid,mpc")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    scenario = load_scenario(args.scenario)
    plant, settings = load_plant_config(), load_controller_settings()
    print(f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}")
    for name in [c for c in args.controllers.split(",") if c]:
        try:
            walls = []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                rec = run_scenario(scenario, plant, settings, name)
                walls.append(time.perf_counter() - t0)
            cyc = evaluate(rec)["cycle_compute_ms"]
        except ModuleNotFoundError as exc:
            print(f"{name}: not available ({exc})")
            continue
        print(
            f"study {scenario.name} {name}: {scenario.cycles} cycles, wall median {statistics.median(walls):.3f} s "
            f"(min {min(walls):.3f}, max {max(walls):.3f}, n={len(walls)}); cycle compute p50 {cyc['p50']:.3f} ms, "
            f"p99 {cyc['p99']:.3f} ms, max {cyc['max']:.3f} ms"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
