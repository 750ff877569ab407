"""Cost of the transmitter cross-check and of the safety layer per control cycle.

Runs the study's ``paper`` scenario (start-up, operation, viscosity jump) with
the MPC and times, every cycle, the validator (its own checks plus the
reconciliation of every transmitter) and the safety layer (line state,
prediction, and the QP when a proposal breaks a limit), on the wall clock.
Prints the medians, p99 and maxima, and how often the layer had to move a
command.

    python bench/bench_safety.py [--scenario paper] [--controller mpc|pid] [--repeat 3]
"""

from __future__ import annotations

import argparse
import platform
import sys
import time

import numpy as np


def run(scenario: str, controller: str) -> dict[str, np.ndarray]:
    from controller.settings import load_controller_settings
    from oilline.config import load_plant_config
    from oilline.scenarios import load_scenario
    from oilpipe.study import run_scenario

    times: dict[str, list[float]] = {"validate": [], "observe": [], "enforce": []}
    interventions = []
    originals = {}

    def timed(obj, name: str, key: str):
        fn = getattr(obj, name)
        originals[(obj, name)] = fn

        def wrapper(self, *args, **kwargs):
            t0 = time.perf_counter()
            out = fn(self, *args, **kwargs)
            times[key].append((time.perf_counter() - t0) * 1e3)
            if key == "enforce":
                interventions.append(out.intervened)
            return out

        setattr(obj, name, wrapper)

    from controller.safety_layer import SafetyLayer
    from controller.validation import Validator

    timed(Validator, "validate", "validate")
    timed(SafetyLayer, "observe", "observe")
    timed(SafetyLayer, "enforce", "enforce")
    try:
        sc = load_scenario(scenario)
        run_scenario(sc, load_plant_config(), load_controller_settings(), controller)
    finally:
        for (obj, name), fn in originals.items():
            setattr(obj, name, fn)
    out = {k: np.asarray(v) for k, v in times.items()}
    out["interventions"] = np.asarray(interventions, dtype=float)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--controller", choices=("mpc", "pid"), default="mpc")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    print(f"# {platform.node()} {platform.machine()}, Python {platform.python_version()}, "
          f"scenario {args.scenario}, controller {args.controller}, {args.repeat} runs")
    for i in range(args.repeat):
        r = run(args.scenario, args.controller)
        n = len(r["enforce"])
        parts = []
        for key in ("validate", "observe", "enforce"):
            a = r[key]
            parts.append(f"{key} p50 {np.percentile(a, 50):.3f} ms, p99 {np.percentile(a, 99):.3f} ms, "
                         f"max {a.max():.2f} ms")
        print(f"run {i + 1}: {n} cycles; " + "; ".join(parts)
              + f"; commands moved by the layer: {int(r['interventions'].sum())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
