"""``oilpipe steady``: a line's steady operating points, and what the energy-optimal load split saves.

For any line (one station or many) and a viscosity, the feasible flow range with every station running,
and at flows across it each split rule's speeds, rises, electric power and specific energy. The last
lines state the energy-optimal split's saving against the fixed rule (``centre``: the largest margin to
every limit), in kW and in %, at each flow and as the mean over the range. ``--json`` writes the same as
a machine-readable file.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from oilline.config import ConfigError, line_config_path, load_plant_config
from oilline.hydraulics.line import Line
from oilline.hydraulics.steady import (
    SplitRule,
    SteadyPoint,
    feasible_flow_range,
    steady_point_for_flow,
)

__all__ = ["add_arguments", "run", "steady_table"]

RULES: tuple[SplitRule, ...] = ("centre", "upstream", "downstream", "energy")
FIXED_RULE: SplitRule = "centre"


def steady_table(line: Line, viscosity_m2_s: float, flows: int, suction_margin_bar: float) -> dict[str, Any]:
    """The operating points of every rule at ``flows`` flows evenly across the feasible range, and the savings."""
    try:
        lo, hi = feasible_flow_range(line, viscosity_m2_s, suction_margin_bar)
    except ValueError as exc:
        raise ConfigError(f"this line has no steady operating point at viscosity {viscosity_m2_s} m2/s: {exc}") from None
    # Cell centres: the range's ends are where the set closes to a point (margin 0).
    grid = [lo + (hi - lo) * (k + 0.5) / flows for k in range(flows)]
    points: list[dict[str, Any]] = []
    for q in grid:
        by_rule = {rule: steady_point_for_flow(line, q, viscosity_m2_s, rule, suction_margin_bar) for rule in RULES}
        fixed, best = by_rule[FIXED_RULE], by_rule["energy"]
        saving_kw = sum(fixed.power_kw) - sum(best.power_kw)
        points.append({
            "flow_m3_s": q,
            "rules": {rule: _point(sp) for rule, sp in by_rule.items()},
            "energy_saving_kw": saving_kw,
            "energy_saving_pct": 100.0 * saving_kw / sum(fixed.power_kw),
        })
    p = line.pipeline
    return {
        "stations": [{"name": s.name, "position_km": s.position_km} for s in p.stations],
        "length_km": p.length_km,
        "viscosity_m2_s": viscosity_m2_s,
        "suction_margin_bar": suction_margin_bar,
        "flow_range_m3_s": [lo, hi],
        "fixed_rule": FIXED_RULE,
        "points": points,
        "mean_energy_saving_kw": sum(pt["energy_saving_kw"] for pt in points) / len(points),
        "mean_energy_saving_pct": sum(pt["energy_saving_pct"] for pt in points) / len(points),
    }


def _point(sp: SteadyPoint) -> dict[str, Any]:
    return {
        "feasible": sp.feasible,
        "speeds": list(sp.speeds),
        "rises_bar": list(sp.rises_bar),
        "power_kw": list(sp.power_kw),
        "total_power_kw": sum(sp.power_kw),
        "specific_energy_kwh_m3": sp.specific_energy_kwh_m3,
        "margin_bar": sp.margin_bar,
        "binding": sp.binding,
    }


def format_table(table: dict[str, Any]) -> str:
    names = ", ".join(f"{s['name']} at {s['position_km']:g} km" for s in table["stations"])
    lo, hi = table["flow_range_m3_s"]
    out = [
        f"line: {len(table['stations'])} stations ({names}), {table['length_km']:g} km, "
        f"viscosity {table['viscosity_m2_s']:g} m2/s",
        f"feasible flow range with every station running: {lo:.4f} - {hi:.4f} m3/s "
        f"(suction margin {table['suction_margin_bar']:g} bar)",
        "",
        f"{'flow m3/s':>9}  {'rule':<10}  {'speeds':<{8 * len(table['stations'])}}  {'power kW':>9}  "
        f"{'kWh/m3':>7}  {'margin bar':>10}",
    ]
    for pt in table["points"]:
        for rule, r in pt["rules"].items():
            speeds = " ".join(f"{n:7.4f}" for n in r["speeds"])
            flag = "" if r["feasible"] else "  (infeasible)"
            margin = r["margin_bar"] if math.isfinite(r["margin_bar"]) else float("-inf")
            out.append(
                f"{pt['flow_m3_s']:9.4f}  {rule:<10}  {speeds:<{8 * len(table['stations'])}}  "
                f"{r['total_power_kw']:9.0f}  {r['specific_energy_kwh_m3']:7.4f}  {margin:10.2f}{flag}"
            )
    out.append("")
    for pt in table["points"]:
        out.append(
            f"energy-optimal split at {pt['flow_m3_s']:.4f} m3/s: saves {pt['energy_saving_kw']:.0f} kW "
            f"({pt['energy_saving_pct']:.2f} %) against the {table['fixed_rule']} rule"
        )
    out.append(
        f"mean over the range: {table['mean_energy_saving_kw']:.0f} kW ({table['mean_energy_saving_pct']:.2f} %)"
    )
    return "\n".join(out)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--config", default=None, help="plant config TOML (default: config/pipeline.toml)")
    which.add_argument("--line", default=None, help="a built-in line by name: study, trunk-520 (default: study)")
    parser.add_argument("--viscosity", type=float, default=None,
                        help="kinematic viscosity [m2/s] (default: the config's)")
    parser.add_argument("--flows", type=int, default=5, help="operating points across the feasible range (default: 5)")
    parser.add_argument("--suction-margin", type=float, default=0.5,
                        help="margin kept above each suction minimum [bar] (default: 0.5)")
    parser.add_argument("--json", default=None, help="also write the table as JSON to this file")


def run(args: argparse.Namespace) -> int:
    config = load_plant_config(line_config_path(args.line) if args.line else args.config)
    viscosity = config.pipeline.viscosity_m2_s if args.viscosity is None else args.viscosity
    if not 1e-7 < viscosity <= 1e-2:
        raise ConfigError(f"--viscosity = {viscosity}: outside the allowed range (1e-07, 0.01] m2/s")
    if not 1 <= args.flows <= 200:
        raise ConfigError(f"--flows = {args.flows}: outside the allowed range [1, 200]")
    if not 0.0 <= args.suction_margin <= 50.0:
        raise ConfigError(f"--suction-margin = {args.suction_margin}: outside the allowed range [0, 50] bar")
    table = steady_table(Line.from_config(config), viscosity, args.flows, args.suction_margin)
    print(format_table(table))
    if args.json:
        Path(args.json).write_text(json.dumps(table, indent=1) + "\n")
    return 0
