"""Benchmarks of the controller service against the real plant process (loopback only).

Three measurements, each starting its own plant and controller processes::

    .venv/bin/python bench/bench_service.py jitter --cycles 300            # real time, 2 s cycle: 10 min
    .venv/bin/python bench/bench_service.py jitter --cycles 600 --time-scale 10   # 0.2 s wall cycle
    .venv/bin/python bench/bench_service.py rss --cycles 30000             # lockstep, RSS over a long run
    .venv/bin/python bench/bench_service.py paper                          # paper via service vs offline

Each prints a JSON document and writes it to ``out/bench-service/<name>.json``.
Figures: cycle start jitter (start after the deadline), compute stage and
core step times (p50/p99/max), resident memory sampled from the service's
``/metrics`` endpoint, and the study's metrics from both runs.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout without installing

from controller.service.historian import read_cycles  # noqa: E402
from controller.settings import ControllerSettings  # noqa: E402
from oilline.config import PlantConfig  # noqa: E402
from oilline.scenarios import load_scenario  # noqa: E402
from oilpipe.replay import replay_study_record  # noqa: E402
from oilpipe.study import evaluate, run_scenario  # noqa: E402

STEADY = """name = "steady"
duration_s = 2592000.0
start_from_rest = false
setpoint = [{ t_s = 0.0, flow_m3_s = 0.55 }]
viscosity = [{ t_s = 0.0, m2_s = 4.0e-6 }, { t_s = 3600.0, m2_s = 5.5e-6 }]
"""


def _start(args: list[str], err: Path) -> tuple[subprocess.Popen, dict]:
    p = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=open(err, "wb"),
                         env=dict(os.environ, PYTHONUNBUFFERED="1"))
    assert p.stdout is not None
    line = p.stdout.readline()
    if not line:
        raise RuntimeError(f"{args[2]} did not start: {err.read_text()[-2000:]}")
    return p, json.loads(line)


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


def _stats(values) -> dict:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if v.size == 0:
        return {}
    return {"n": int(v.size), "p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
            "max": float(v.max()), "mean": float(v.mean())}


def _run(tmp: Path, scenario: Path | str, lockstep: bool, cycles: int | None, time_scale: float = 1.0,
         controller: str = "mpc", scenario_operator: bool = False, sample_rss_s: float | None = None) -> dict:
    plant_args = [sys.executable, "-m", "plant_sim.process", "--scenario", str(scenario), "--port", "0",
                  "--admin-port", "0", "--log-level", "WARNING"]
    plant_args += ["--lockstep"] if lockstep else ["--time-scale", str(time_scale)]
    plant, pinfo = _start(plant_args, tmp / "plant.err")
    f = 1.0 / time_scale  # budgets and timeouts shrink with the wall period
    (tmp / "service.toml").write_text(
        f"[plant]\ntimeout_s = {0.25 * f:g}\nretries = {1 if time_scale <= 2 else 0}\n"
        f"[cycle]\nread_budget_s = {0.3 * f:g}\ncompute_budget_s = {0.4 * f:g}\nwrite_budget_s = {0.3 * f:g}\n"
        f"publish_budget_s = {0.1 * f:g}\nrecord_budget_s = {0.2 * f:g}\n")
    ctl_args = [sys.executable, "-m", "controller.service.main", "--config", str(tmp / "service.toml"),
                "--port", str(pinfo["modbus"]["port"]),
                "--controller", controller, "--historian", str(tmp / "h.sqlite"), "--state", str(tmp / "s.json"),
                "--metrics-port", "0", "--log-level", "WARNING", "--time-scale", str(time_scale)]
    if lockstep:
        ctl_args.append("--lockstep")
    if cycles:
        ctl_args += ["--max-cycles", str(cycles)]
    if scenario_operator:
        ctl_args += ["--scenario", str(scenario)]
    t0 = time.monotonic()
    ctl, cinfo = _start(ctl_args, tmp / "controller.err")
    rss: list[tuple[float, float]] = []
    try:
        while ctl.poll() is None:
            if sample_rss_s:
                try:
                    with urllib.request.urlopen(f"http://127.0.0.1:{cinfo['metrics']['port']}/metrics",
                                                timeout=2) as resp:
                        text = resp.read().decode()
                    cyc = next(float(x.split()[1]) for x in text.splitlines()
                               if x.startswith("oilpipe_controller_cycles_total "))
                    mem = next(float(x.split()[1]) for x in text.splitlines()
                               if x.startswith("process_resident_memory_bytes "))
                    rss.append((cyc, mem / 2**20))
                except (OSError, StopIteration):
                    pass
                time.sleep(sample_rss_s)
            else:
                time.sleep(0.5)
    finally:
        _stop(ctl)
        _stop(plant)
    return {"wall_s": time.monotonic() - t0, "db": tmp / "h.sqlite", "rss": rss}


def bench_jitter(cycles: int, time_scale: float) -> dict:
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        (tmp / "steady.toml").write_text(STEADY)
        run = _run(tmp, tmp / "steady.toml", lockstep=False, cycles=cycles, time_scale=time_scale)
        rows = read_cycles(run["db"])
    body = rows[1:]  # the first cycle starts the grid
    return {
        "benchmark": "jitter", "mode": "real time", "time_scale": time_scale,
        "wall_period_s": 2.0 / time_scale, "cycles": len(rows), "wall_s": run["wall_s"],
        "start_jitter_ms": _stats(r["start_lag_ms"] for r in body),
        "compute_stage_ms": _stats(r["compute_ms"] for r in body),
        "core_step_ms": _stats(r["core_ms"] for r in body),
        "read_ms": _stats(r["read_ms"] for r in body),
        "write_ms": _stats(r["write_ms"] for r in body),
        "record_ms": _stats(r["record_ms"] for r in body),
        "overruns": int(sum(r["overrun"] for r in rows)),
        "unhealthy_cycles": int(sum(1 - r["healthy"] for r in rows)),
        "modes": sorted({r["mode"] for r in rows}),
    }


def bench_rss(cycles: int) -> dict:
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        (tmp / "steady.toml").write_text(STEADY)
        run = _run(tmp, tmp / "steady.toml", lockstep=True, cycles=cycles, sample_rss_s=2.0)
        rows = read_cycles(run["db"])
        db_mb = run["db"].stat().st_size / 2**20
    rss = run["rss"]
    warm = [m for c, m in rss if c >= 0.1 * cycles]
    slope = None
    if len(rss) > 3:
        c, m = np.array([x[0] for x in rss if x[0] >= 0.1 * cycles]), np.array(warm)
        if c.size > 2:
            slope = float(np.polyfit(c, m, 1)[0] * 10000)  # MiB per 10 000 cycles
    return {
        "benchmark": "rss", "mode": "lockstep", "cycles": len(rows), "model_hours": len(rows) * 2.0 / 3600.0,
        "wall_s": run["wall_s"], "cycles_per_s": len(rows) / run["wall_s"],
        "rss_mib_first_sample": rss[0][1] if rss else None,
        "rss_mib_after_warmup": warm[0] if warm else None,
        "rss_mib_last": rss[-1][1] if rss else None,
        "rss_mib_max": max(m for _, m in rss) if rss else None,
        "rss_slope_mib_per_10k_cycles_after_warmup": slope,
        "rss_samples": [(int(c), round(m, 2)) for c, m in rss[:: max(1, len(rss) // 20)]],
        "historian_mib": db_mb,
        "core_step_ms": _stats(r["core_ms"] for r in rows),
        "compute_stage_ms": _stats(r["compute_ms"] for r in rows),
    }


def bench_paper(controller: str) -> dict:
    scenario = load_scenario("paper")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        run = _run(tmp, "paper", lockstep=True, cycles=None, controller=controller, scenario_operator=True)
        rec, check = replay_study_record(run["db"], scenario, PlantConfig(), controller)
        rows = read_cycles(run["db"])
    t0 = time.monotonic()
    offline = run_scenario(scenario, PlantConfig(), ControllerSettings(), controller)
    offline_s = time.monotonic() - t0
    hil, ref = evaluate(rec), evaluate(offline)
    table = {}
    for k, v in ref.items():
        if isinstance(v, int | float) and isinstance(hil.get(k), int | float):
            rel = abs(hil[k] - v) / abs(v) if v else abs(hil[k])
            table[k] = {"service": hil[k], "offline": v, "rel_diff": rel}
    cmd_diff = max(max(abs(a - b) for a, b in zip(rec.column(f"nps{i}_speed_cmd"),
                                                  offline.column(f"nps{i}_speed_cmd"), strict=True)) for i in (1, 2))
    return {
        "benchmark": "paper", "controller": controller, "cycles": len(rows), "service_wall_s": run["wall_s"],
        "offline_wall_s": offline_s, "replay_check": check, "max_speed_command_diff": cmd_diff,
        "max_rel_diff": max(t["rel_diff"] for t in table.values()), "metrics": table,
        "service_core_step_ms": _stats(r["core_ms"] for r in rows),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("jitter", help="real-time cycle start jitter and compute time")
    p.add_argument("--cycles", type=int, default=300)
    p.add_argument("--time-scale", type=float, default=1.0)
    p = sub.add_parser("rss", help="resident memory over a long lockstep run")
    p.add_argument("--cycles", type=int, default=30000)
    p = sub.add_parser("paper", help="the paper scenario through the service vs the offline study")
    p.add_argument("--controller", default="mpc", choices=("mpc", "pid"))
    args = parser.parse_args(argv)
    if args.what == "jitter":
        doc = bench_jitter(args.cycles, args.time_scale)
        name = f"jitter-x{args.time_scale:g}"
    elif args.what == "rss":
        doc = bench_rss(args.cycles)
        name = "rss"
    else:
        doc = bench_paper(args.controller)
        name = f"paper-{args.controller}"
    out = ROOT / "out" / "bench-service"
    out.mkdir(parents=True, exist_ok=True)
    text = json.dumps(doc, indent=2, default=str)
    (out / f"{name}.json").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
