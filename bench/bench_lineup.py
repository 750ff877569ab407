"""Cost of the line-up decisions the cycle takes: every line-up's feasible range at a new viscosity, and a
line-up map (41 max-margin splits), each computed by the interval method the controller uses for one and
two running stations and, for comparison, by the linear program (HiGHS) used for three or more.

At 60x real time a cycle has 33 ms of wall time and the controller computes a viscosity bucket's ranges
inside it the first time the estimate enters the bucket, so these figures are what a cycle pays then.

    python bench/bench_lineup.py [--viscosities 12] [--repeat 3]
"""

from __future__ import annotations

import argparse
import platform
import sys
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--viscosities", type=int, default=12, help="viscosities from 3e-6 to 8e-5 m2/s")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)

    from controller import lineup as lu
    from oilline.config import PlantConfig

    plant = PlantConfig()
    nus = np.geomspace(3e-6, 8e-5, args.viscosities)
    both = (0, 1)
    ranges = {"intervals": [], "linear program": []}
    maps = {"intervals": [], "linear program": []}
    for _ in range(args.repeat):
        for nu in nus:
            lu._SHARED.clear()  # noqa: SLF001 (a cold cache: what a new bucket costs)
            a = lu.LineupAnalysis(plant)
            t0 = time.perf_counter()
            a.ranges(float(nu))
            ranges["intervals"].append((time.perf_counter() - t0) * 1e3)
            # The same ranges with the two stations by the linear program (the path of 3+ stations, and of two
            # before: a coarse scan of the flow grid, then bisection of the ends).
            b = lu.LineupAnalysis(plant)
            t0 = time.perf_counter()
            for lineup in b.lineups():
                b._range(lineup, float(nu), solver=True)  # noqa: SLF001
            ranges["linear program"].append((time.perf_counter() - t0) * 1e3)
            rng = a.feasible_range(both, float(nu))
            if rng is None:
                continue
            q = np.linspace(rng.flow_min_m3_s, rng.flow_max_m3_s, 41)
            t0 = time.perf_counter()
            for x in q:
                a._solve_pair(both, float(x), float(nu))  # noqa: SLF001
            maps["intervals"].append((time.perf_counter() - t0) * 1e3)
            t0 = time.perf_counter()
            for x in q:
                a._solve(both, float(x), float(nu))  # noqa: SLF001
            maps["linear program"].append((time.perf_counter() - t0) * 1e3)

    print(f"machine: {platform.processor() or platform.machine()}, Python {sys.version.split()[0]}, "
          f"{args.viscosities} viscosities x {args.repeat}")
    for title, table in (("every line-up's range at one viscosity", ranges),
                         ("a line-up map, 41 splits of NPS1+NPS2", maps)):
        print(title)
        for method, vals in table.items():
            v = np.array(vals)
            print(f"  {method:15s} p50 {np.median(v):7.2f} ms  p99 {np.percentile(v, 99):7.2f} ms  "
                  f"max {v.max():7.2f} ms  (n={len(v)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
