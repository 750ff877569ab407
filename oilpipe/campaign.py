"""``oilpipe campaign``: a randomized scenario campaign, judged run by run against the plant's truth.

Each run's scenario is drawn from declared distributions (``SPACE``, below)
with ``numpy.random.default_rng([seed, run])``, so a campaign is reproducible
from its seed and any single run from its number:

* the oil: a viscosity in 3e-6 .. 8e-6 m^2/s, with a jump or a ramp to
  another one in that range;
* the instruments: flow-meter noise 0.002 .. 0.012 m^3/s, pressure noise
  0.005 .. 0.05 bar, and in some runs a transmitter fault of any kind;
* the demand: a setpoint in 0.40 .. 0.70 m^3/s, with moves;
* the stations and the operators: a station trip, a controlled stop, a
  start-up from rest.

For each run the model says whether its demands are physically feasible
(every setpoint inside the feasible range of the running line-up at the
viscosity of the moment, ``controller.lineup``); the offline study runs it
with each controller, in parallel worker processes; and the run is judged:

1. no true limit broken (the study's limit check on the plant's outputs);
2. in a feasible run, the MPC inside +-2 % of the setpoint, except within
   5 min of a setpoint step, a viscosity change, a fault or a trip, and
   except where the line is not in operation;
3. the MPC's IAE at or below the PID's (judged over the campaign: at least
   90 % of the runs). The IAE is taken against the feasible target
   (:func:`feasible_target`): the setpoint where a line-up can hold it, else
   the nearest flow one can. Where every run's setpoint is feasible this is
   the plain IAE; where it is not, a controller that eats into the limits'
   margins to come closer to an infeasible setpoint is not the better one.
   The plain IAE to the setpoint is reported beside it;
4. no more than 2 handovers (Auto <-> Fallback) that no fault caused (a
   line-up change or a start onto part of the line is planned, not
   unexplained).

Writes ``campaign.csv`` (a row per run and controller), ``summary.json``
(pass rates, the worst cases), ``index.html`` (the table and the worst
cases' figures), every run's scenario file with the controller settings it
ran with (``runs/run-NNN.toml``, ``runs/controller.toml``), and a copy of
each failing run's in ``failures/``. A run replays with ``oilpipe study
--scenario runs/run-NNN.toml --controller-config runs/controller.toml``.
"""

from __future__ import annotations

import argparse
import csv
import html
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from oilline.scenarios import (
    CommandEvent,
    NoiseConfig,
    Scenario,
    SensorFaultEvent,
    SetpointStep,
    StationTripEvent,
    ViscosityStep,
)

__all__ = ["SPACE", "Criteria", "sample_scenario", "feasibility", "judge", "run_campaign", "add_arguments", "run"]

SPACE: dict[str, Any] = {
    "viscosity_m2_s": (3e-6, 8e-6),
    "viscosity_change": {"none": 0.5, "jump": 0.3, "ramp": 0.2},
    "flow_sigma_m3_s": (0.002, 0.012),
    "pressure_sigma_bar": (0.005, 0.05),
    "setpoint_m3_s": (0.40, 0.70),
    "setpoint_moves": {0: 0.5, 1: 0.3, 2: 0.2},
    "sensor_fault": 0.35,
    "station_trip": 0.15,
    "stop": 0.1,
    "start_from_rest": 0.15,
    "duration_s": 1800.0,
    "duration_from_rest_s": 2400.0,
    "startup_s": 900.0,
}
"""The declared distributions: uniform ranges (log-uniform for the viscosity), and the probability of each
choice or event."""

FAULT_TAGS = ("flow_m3_s", "head_flow_m3_s", "nps1_discharge_pressure_bar", "nps2_suction_pressure_bar",
              "nps2_discharge_pressure_bar", "route_76km_pressure_bar", "tank_pressure_bar")
FAULT_MAGNITUDES = {
    "flow": {"bias": (0.01, 0.15), "drift": (2e-5, 3e-4), "spike": (0.1, 0.4)},
    "pressure": {"bias": (0.1, 3.0), "drift": (5e-4, 1e-2), "spike": (3.0, 8.0)},
}


@dataclass(frozen=True)
class Criteria:
    band_fraction: float = 0.02
    settle_after_event_s: float = 300.0
    iae_share: float = 0.9
    max_unexplained_handovers: int = 2


def _pick(rng: np.random.Generator, choices: dict) -> Any:
    keys = list(choices)
    return keys[int(rng.choice(len(keys), p=np.asarray(list(choices.values()), dtype=float)))]


def sample_scenario(seed: int, run: int) -> Scenario:
    """Run ``run`` of the campaign with ``seed``: the same pair, the same scenario."""
    rng = np.random.default_rng([seed, run])
    lo, hi = SPACE["viscosity_m2_s"]
    log_u = lambda: float(math.exp(rng.uniform(math.log(lo), math.log(hi))))  # noqa: E731
    from_rest = bool(rng.random() < SPACE["start_from_rest"])
    duration = SPACE["duration_from_rest_s"] if from_rest else SPACE["duration_s"]
    t0 = SPACE["startup_s"] if from_rest else 0.0
    events: list = []
    # The oil.
    nu0 = log_u()
    visc = [ViscosityStep(t_s=0.0, m2_s=nu0)]
    change = _pick(rng, SPACE["viscosity_change"])
    if change == "jump":
        visc.append(ViscosityStep(t_s=round(float(rng.uniform(t0 + 200.0, duration - 500.0)), 0), m2_s=log_u()))
    elif change == "ramp":
        start, nu1 = float(rng.uniform(t0 + 200.0, duration - 900.0)), log_u()
        for j in range(1, 11):
            visc.append(ViscosityStep(t_s=round(start + 60.0 * j, 0), m2_s=nu0 * (nu1 / nu0) ** (j / 10)))
    # The demand.
    sp = [SetpointStep(t_s=0.0, flow_m3_s=round(float(rng.uniform(*SPACE["setpoint_m3_s"])), 3))]
    for _ in range(int(_pick(rng, SPACE["setpoint_moves"]))):
        t = round(float(rng.uniform(t0 + 200.0, duration - 400.0)), 0)
        sp.append(SetpointStep(t_s=t, flow_m3_s=round(float(rng.uniform(*SPACE["setpoint_m3_s"])), 3)))
    sp = [sp[0], *sorted(sp[1:], key=lambda s: s.t_s)]
    # The instruments.
    noise = NoiseConfig(flow_sigma_m3_s=round(float(rng.uniform(*SPACE["flow_sigma_m3_s"])), 4),
                        pressure_sigma_bar=round(float(rng.uniform(*SPACE["pressure_sigma_bar"])), 4),
                        seed=int(rng.integers(0, 2**31)))
    if rng.random() < SPACE["sensor_fault"]:
        tag = FAULT_TAGS[int(rng.integers(len(FAULT_TAGS)))]
        kind = ("bias", "drift", "freeze", "spike", "nan", "dropout", "out_of_range")[int(rng.integers(7))]
        table = FAULT_MAGNITUDES["flow" if tag.endswith("_m3_s") else "pressure"]
        mag = float(rng.uniform(*table[kind])) * (1.0 if rng.random() < 0.5 else -1.0) if kind in table else 0.0
        t = round(float(rng.uniform(t0 + 100.0, duration - 600.0)), 0)
        end = None if rng.random() < 0.5 else round(t + float(rng.uniform(60.0, 400.0)), 0)
        events.append(SensorFaultEvent(t_s=t, end_s=end, tag=tag, fault=kind, magnitude=round(mag, 6)))
    # The stations and the operators.
    if rng.random() < SPACE["station_trip"]:
        events.append(StationTripEvent(t_s=round(float(rng.uniform(t0 + 200.0, duration - 500.0)), 0),
                                       station="NPS2" if rng.random() < 0.8 else "NPS1"))
    if rng.random() < SPACE["stop"]:
        events.append(CommandEvent(t_s=round(float(rng.uniform(duration - 700.0, duration - 300.0)), 0),
                                   command="stop"))
    return Scenario(
        name=f"campaign-{seed}-{run:03d}", description=f"oilpipe campaign --seed {seed}: run {run}",
        duration_s=duration, startup_s=SPACE["startup_s"] if from_rest else 0.0, start_from_rest=from_rest,
        setpoint=tuple(sp), viscosity=tuple(visc), noise=noise, events=tuple(sorted(events, key=lambda e: e.t_s)),
    )


def feasibility(sc: Scenario, analysis) -> tuple[bool, str]:
    """Whether every demand of the run is physically feasible, and why not."""
    times = sorted({0.0, *(s.t_s for s in sc.setpoint), *(v.t_s for v in sc.viscosity),
                    *(e.t_s for e in sc.events if isinstance(e, StationTripEvent))})
    tripped = set()
    for t in times:
        tripped |= {e.station for e in sc.events if isinstance(e, StationTripEvent) and e.t_s <= t}
        available = {k for k, n in enumerate(analysis.names) if n not in tripped}
        q, nu = sc.setpoint_at(t), sc.viscosity_at(t)
        ranges = [r for lu, r in analysis.ranges(nu).items() if r is not None and set(lu) <= available]
        if not any(r.contains(q, tol=1e-3) for r in ranges):
            held = ", ".join(f"{r.name} {r.flow_min_m3_s:.3f}-{r.flow_max_m3_s:.3f}" for r in ranges) or "none"
            return False, f"t={t:.0f} s: {q:.3f} m3/s held by no line-up ({held})"
    return True, ""


def feasible_target(sc: Scenario, analysis, t_s: np.ndarray) -> np.ndarray:
    """At each time, the setpoint if a line-up of the stations not tripped holds it at the oil's viscosity
    of the moment, else the nearest flow one of them holds: what the best controller could deliver. [m^3/s]"""
    trips = sorted((e.t_s, e.station) for e in sc.events if isinstance(e, StationTripEvent))
    changes = sorted({0.0, *(s.t_s for s in sc.setpoint), *(v.t_s for v in sc.viscosity), *(t for t, _ in trips)})
    out = np.empty_like(t_s, dtype=float)
    for i, t0 in enumerate(changes):
        t1 = changes[i + 1] if i + 1 < len(changes) else math.inf
        sel = (t_s >= t0 - 1e-9) & (t_s < t1 - 1e-9)
        if not sel.any():
            continue
        tripped = {n for t, n in trips if t <= t0 + 1e-9}
        available = {k for k, n in enumerate(analysis.names) if n not in tripped}
        q = sc.setpoint_at(t0)
        ranges = [r for lu, r in analysis.ranges(sc.viscosity_at(t0)).items() if r is not None and set(lu) <= available]
        out[sel] = min((r.clip(q) for r in ranges), key=lambda v: abs(v - q)) if ranges else 0.0
    return out


def _event_times(sc: Scenario) -> list[float]:
    out = [s.t_s for s in sc.setpoint[1:]] + [v.t_s for v in sc.viscosity[1:]]
    if sc.start_from_rest:
        out.append(sc.operation_start_s)  # the start-up's end is the setpoint step of a line from rest
    for e in sc.events:
        out.append(e.t_s)
        if isinstance(e, SensorFaultEvent) and e.end_s is not None:
            out.append(e.end_s)
    return sorted(out)


def _fault_times(sc: Scenario) -> list[float]:
    out = []
    for e in sc.events:
        if isinstance(e, SensorFaultEvent | StationTripEvent):
            out.append(e.t_s)
            if isinstance(e, SensorFaultEvent) and e.end_s is not None:
                out.append(e.end_s)
    return out


def _planned(reason: str) -> bool:
    """A handover the line-up decided (a change of line-up, a start onto part of the line, the return to
    Auto after either): planned, not caused by a fault, and not unexplained."""
    return "line-up" in reason or "running on" in reason


def judge(sc: Scenario, rec, metrics: dict, feasible: bool, crit: Criteria = Criteria(),
          target: np.ndarray | None = None) -> dict[str, Any]:
    """The per-run checks of one controller's record (see the module docstring); ``target`` is
    :func:`feasible_target` at the record's times (the setpoint if not given)."""
    from oilpipe.study import operating_mask

    t = rec.column("t_s")
    target = rec.column("setpoint_m3_s") if target is None else target
    iae_target = float(np.sum(np.abs(rec.column("flow_true_m3_s") - target) * operating_mask(rec)) * sc.cycle_s)
    e = rec.column("flow_true_m3_s") - rec.column("setpoint_m3_s")
    band = crit.band_fraction * rec.column("setpoint_m3_s")
    quiet = operating_mask(rec).copy()
    for te in _event_times(sc):
        quiet &= ~((t >= te - 1e-9) & (t < te + crit.settle_after_event_s))
    outside = quiet & (np.abs(e) > band + 1e-12)
    faults = _fault_times(sc)
    handovers = [tr for tr in rec.transitions if {tr["from"], tr["to"]} == {"Auto", "Fallback"}]
    unexplained = [tr for tr in handovers
                   if not any(tf - 1e-9 <= tr["t_s"] < tf + crit.settle_after_event_s for tf in faults)
                   and not _planned(tr["reason"])]
    out: dict[str, Any] = {
        "limit_violation_cycles": int(metrics["limit_violation_cycles"]),
        "outside_band_quiet_s": float(np.count_nonzero(outside) * sc.cycle_s),
        "handovers": len(handovers),
        "unexplained_handovers": len(unexplained),
        "iae_m3": float(metrics["iae_m3"]),
        "iae_target_m3": iae_target,
        "max_abs_error_l_s": metrics.get("max_abs_error_l_s"),
        "sensor_faults_flagged": ",".join(metrics.get("sensor_faults_flagged", [])),
    }
    out["pass_limits"] = out["limit_violation_cycles"] == 0
    out["pass_band"] = (not feasible) or out["outside_band_quiet_s"] == 0.0
    out["pass_handovers"] = out["unexplained_handovers"] <= crit.max_unexplained_handovers
    return out


def _run_one(job: tuple[int, int, tuple[str, ...], str]) -> dict[str, Any]:
    seed, run, controllers, lineup_mode = job
    from controller.lineup import LineupAnalysis
    from controller.settings import load_controller_settings
    from oilline.config import load_plant_config
    from oilpipe.study import evaluate, run_scenario

    plant = load_plant_config()
    settings = load_controller_settings()
    settings = settings.model_copy(update={"lineup": settings.lineup.model_copy(update={"mode": lineup_mode})})
    sc = sample_scenario(seed, run)
    analysis = LineupAnalysis(plant, settings.split.suction_margin_bar, settings.lineup.pressure_margin_bar)
    feasible, why = feasibility(sc, analysis)
    result: dict[str, Any] = {"run": run, "seed": seed, "scenario": sc.model_dump(mode="json"), "feasible": feasible,
                              "infeasible_because": why, "controllers": {}}
    for name in controllers:
        t0 = time.perf_counter()
        try:
            rec = run_scenario(sc, plant, settings, name)
            m = evaluate(rec)
            verdict = judge(sc, rec, m, feasible, target=feasible_target(sc, analysis, rec.column("t_s")))
        except Exception as exc:  # a run that breaks is a failing run, never a broken campaign
            result["controllers"][name] = _broken(exc, time.perf_counter() - t0)
            continue
        verdict["wall_s"] = time.perf_counter() - t0
        verdict["trace"] = {k: rec.column(k)[::5].tolist() for k in ("t_s", "flow_true_m3_s", "setpoint_m3_s",
                                                                      "nps1_speed", "nps2_speed")}
        result["controllers"][name] = verdict
    return result


def _broken(exc: Exception, wall_s: float) -> dict[str, Any]:
    return {"error": f"{type(exc).__name__}: {exc}", "limit_violation_cycles": -1, "outside_band_quiet_s": math.inf,
            "handovers": 0, "unexplained_handovers": 0, "iae_m3": math.inf, "iae_target_m3": math.inf,
            "max_abs_error_l_s": None, "sensor_faults_flagged": "", "pass_limits": False, "pass_band": False,
            "pass_handovers": False, "wall_s": wall_s,
            "trace": {k: [] for k in ("t_s", "flow_true_m3_s", "setpoint_m3_s", "nps1_speed", "nps2_speed")}}


def _without_none(obj: Any) -> Any:
    """TOML has no null: leave out what is None (the scenario's defaults)."""
    if isinstance(obj, dict):
        return {k: _without_none(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, list):
        return [_without_none(v) for v in obj]
    return obj


def _describe(sc: Scenario) -> str:
    parts = [f"nu {sc.viscosity[0].m2_s:.2e}" + (f"->{sc.viscosity[-1].m2_s:.2e}" if len(sc.viscosity) > 1 else ""),
             f"sp {'/'.join(f'{s.flow_m3_s:.3f}' for s in sc.setpoint)}",
             f"noise {sc.noise.flow_sigma_m3_s:.4f} m3/s {sc.noise.pressure_sigma_bar:.3f} bar"]
    if sc.start_from_rest:
        parts.append("from rest")
    for ev in sc.events:
        if isinstance(ev, SensorFaultEvent):
            parts.append(f"{ev.fault} {ev.tag} {ev.magnitude:+g} @{ev.t_s:.0f}")
        elif isinstance(ev, StationTripEvent):
            parts.append(f"trip {ev.station} @{ev.t_s:.0f}")
        elif isinstance(ev, CommandEvent):
            parts.append(f"{ev.command} @{ev.t_s:.0f}")
    return "; ".join(parts)


@dataclass
class CampaignResult:
    runs: list[dict[str, Any]] = field(default_factory=list)
    wall_s: float = 0.0
    lineup_mode: str = "auto"

    def summary(self, crit: Criteria = Criteria()) -> dict[str, Any]:
        n = len(self.runs)
        ctls = sorted({c for r in self.runs for c in r["controllers"]})
        out: dict[str, Any] = {"runs": n, "wall_s": self.wall_s, "feasible_runs": sum(r["feasible"] for r in self.runs)}
        for c in ctls:
            rows = [r["controllers"][c] for r in self.runs]
            out[c] = {k: sum(bool(v[k]) for v in rows) for k in ("pass_limits", "pass_band", "pass_handovers")}
        if {"pid", "mpc"} <= set(ctls):
            for key, name in (("iae_target_m3", "mpc_iae_at_or_below_pid"),
                              ("iae_m3", "mpc_iae_to_setpoint_at_or_below_pid")):
                better = [r["controllers"]["mpc"][key] <= r["controllers"]["pid"][key] + 1e-9 for r in self.runs]
                out[name] = sum(better)
                out[name + "_share"] = sum(better) / n if n else math.nan
            out["pass_iae_share"] = out["mpc_iae_at_or_below_pid_share"] >= crit.iae_share
        out["failing_runs"] = [r["run"] for r in self.runs if not self.passed(r)]
        out["pass"] = not out["failing_runs"] and out.get("pass_iae_share", True)
        return out

    @staticmethod
    def passed(r: dict[str, Any]) -> bool:
        return all(v["pass_limits"] and v["pass_handovers"] and (v["pass_band"] or name != "mpc")
                   for name, v in r["controllers"].items())


def run_campaign(runs: int, seed: int, workers: int = 2, controllers: tuple[str, ...] = ("pid", "mpc"),
                 first: int = 0, lineup_mode: str = "auto") -> CampaignResult:
    jobs = [(seed, i, controllers, lineup_mode) for i in range(first, first + runs)]
    t0 = time.perf_counter()
    if workers <= 1:
        results = [_run_one(j) for j in jobs]
    else:
        with ProcessPoolExecutor(workers) as ex:
            results = list(ex.map(_run_one, jobs))
    return CampaignResult(results, time.perf_counter() - t0, lineup_mode)


def write_outputs(res: CampaignResult, out_dir: Path) -> dict[str, Any]:
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = res.summary()
    with open(out_dir / "campaign.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["run", "controller", "feasible", "pass", "pass_limits", "pass_band", "pass_handovers",
                    "limit_violation_cycles", "outside_band_quiet_s", "iae_m3", "iae_target_m3", "max_abs_error_l_s",
                    "handovers",
                    "unexplained_handovers", "sensor_faults_flagged", "wall_s", "scenario", "infeasible_because",
                    "error"])
        for r in res.runs:
            sc = Scenario.model_validate(r["scenario"])
            for name, v in r["controllers"].items():
                ok = v["pass_limits"] and v["pass_handovers"] and (v["pass_band"] or name != "mpc")
                w.writerow([r["run"], name, int(r["feasible"]), int(ok), int(v["pass_limits"]), int(v["pass_band"]),
                            int(v["pass_handovers"]), v["limit_violation_cycles"], v["outside_band_quiet_s"],
                            f"{v['iae_m3']:.4f}", f"{v['iae_target_m3']:.4f}", "" if v["max_abs_error_l_s"] is None else f"{v['max_abs_error_l_s']:.2f}",
                            v["handovers"], v["unexplained_handovers"], v["sensor_faults_flagged"],
                            f"{v['wall_s']:.2f}", _describe(sc), r["infeasible_because"], v.get("error", "")])
    # Every run replays: its scenario file, and the controller settings the campaign ran it with.
    runs_dir, fail_dir = out_dir / "runs", out_dir / "failures"
    runs_dir.mkdir(exist_ok=True)
    (runs_dir / "controller.toml").write_text(controller_toml(res.lineup_mode))
    for r in res.runs:
        text = tomli_w.dumps(_without_none(r["scenario"]))
        (runs_dir / f"run-{r['run']:03d}.toml").write_text(text)
        if not res.passed(r):
            fail_dir.mkdir(exist_ok=True)
            (fail_dir / f"run-{r['run']:03d}.toml").write_text(text)
    worst = sorted(res.runs, key=lambda r: (res.passed(r), -max(v["outside_band_quiet_s"] + 1000 *
                                                               v["limit_violation_cycles"]
                                                               for v in r["controllers"].values())))[:6]
    summary["worst_runs"] = [r["run"] for r in worst]
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    _write_html(res, summary, worst, out_dir)
    return summary


def controller_toml(lineup_mode: str) -> str:
    """The controller settings of a campaign as a file for ``oilpipe study --controller-config``: the
    project's controller.toml with the campaign's line-up mode."""
    from oilline.config import default_config_dir

    path = default_config_dir() / "controller.toml"
    base = path.read_text() if path.exists() else ""
    if "[lineup]" in base:
        raise RuntimeError(f"{path} has a [lineup] table: the campaign's line-up mode cannot be added to it")
    return f"{base.rstrip()}\n\n# oilpipe campaign --lineup {lineup_mode}\n[lineup]\nmode = \"{lineup_mode}\"\n"


def _write_html(res: CampaignResult, summary: dict, worst: list[dict], out_dir: Path) -> None:
    import base64
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = []
    for r in worst:
        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 4.5), sharex=True)
        for name, v in r["controllers"].items():
            tr = v["trace"]
            ax1.plot(tr["t_s"], tr["flow_true_m3_s"], label=f"{name} flow")
            ax2.plot(tr["t_s"], tr["nps1_speed"], label=f"{name} NPS1")
            ax2.plot(tr["t_s"], tr["nps2_speed"], "--", label=f"{name} NPS2")
        any_v = next(iter(r["controllers"].values()))["trace"]
        ax1.plot(any_v["t_s"], any_v["setpoint_m3_s"], "k:", label="setpoint")
        ax1.set_ylabel("flow [m3/s]")
        ax2.set_ylabel("speed [-]")
        ax2.set_xlabel("t [s]")
        ax1.legend(fontsize=7)
        ax2.legend(fontsize=7)
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=80)
        plt.close(fig)
        sc = Scenario.model_validate(r["scenario"])
        figs.append((r["run"], _describe(sc), base64.b64encode(buf.getvalue()).decode()))
    rows = []
    with open(out_dir / "campaign.csv") as fh:
        for i, row in enumerate(csv.reader(fh)):
            cells = "".join(f"<{'th' if i == 0 else 'td'}>{html.escape(c)}</{'th' if i == 0 else 'td'}>" for c in row)
            rows.append(f"<tr>{cells}</tr>")
    body = [
        "<!doctype html><html><head><meta charset='utf-8'><title>oilpipe campaign</title>",
        "<style>body{font-family:sans-serif}td,th{font-size:11px;padding:2px 4px;border-bottom:1px solid #ddd}"
        "</style></head><body>",
        f"<h1>oilpipe campaign: {summary['runs']} runs</h1><pre>{html.escape(json.dumps(summary, indent=1))}</pre>",
        "<h2>Worst cases</h2>",
    ]
    for run, desc, png in figs:
        body.append(f"<h3>run {run}</h3><p>{html.escape(desc)}</p><img alt='run {run}' src='data:image/png;base64,{png}'>")
    body.append("<h2>Every run</h2><table>" + "".join(rows) + "</table></body></html>")
    (out_dir / "index.html").write_text("\n".join(body))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs", type=int, default=200, help="number of runs (default %(default)s)")
    parser.add_argument("--seed", type=int, default=1, help="the campaign's seed (default %(default)s)")
    parser.add_argument("--first", type=int, default=0, help="number of the first run (replay a slice)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="worker processes")
    parser.add_argument("--controllers", default="pid,mpc", help="comma-separated (default %(default)s)")
    parser.add_argument("--out", default="out/campaign", help="output directory (default %(default)s)")
    parser.add_argument("--lineup", choices=("auto", "advise"), default="auto",
                        help="the controllers change line-up when a setpoint needs it (auto) or only advise")


def run(args: argparse.Namespace) -> int:
    if args.runs < 1:
        print(f"oilpipe campaign: --runs {args.runs}: must be at least 1", file=sys.stderr)
        return 2
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"oilpipe campaign: cannot create {out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    controllers = tuple(c.strip() for c in args.controllers.split(",") if c.strip())
    res = run_campaign(args.runs, args.seed, max(args.workers, 1), controllers, args.first, args.lineup)
    summary = write_outputs(res, out)
    for c in controllers:
        s = summary[c]
        print(f"{c}: limits held in {s['pass_limits']}/{summary['runs']}, band held in {s['pass_band']}/"
              f"{summary['runs']}, handovers within bounds in {s['pass_handovers']}/{summary['runs']}")
    if "mpc_iae_at_or_below_pid" in summary:
        print(f"MPC IAE at or below the PID's in {summary['mpc_iae_at_or_below_pid']}/{summary['runs']} runs")
    print(f"{len(summary['failing_runs'])} failing runs {summary['failing_runs'][:20]}; "
          f"{res.wall_s:.0f} s on {max(args.workers, 1)} workers; wrote {out}/index.html")
    return 0 if summary["pass"] else 1
