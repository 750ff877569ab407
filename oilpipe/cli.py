"""The ``oilpipe`` command: one entry point, one subcommand per job."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from oilpipe.config import ConfigError

__all__ = ["main", "build_parser"]


def _cmd_study(args: argparse.Namespace) -> int:
    from controller.registry import CONTROLLER_NAMES
    from controller.settings import load_controller_settings
    from oilpipe.config import default_config_dir, load_plant_config
    from oilpipe.scenarios import load_scenario
    from oilpipe.study import run_scenario, terminal_progress, write_outputs

    scenario = load_scenario(args.scenario)
    plant = load_plant_config(args.config)
    ctl_path = args.controller_config
    if ctl_path is None and scenario.controller_config is not None:
        ctl_path = default_config_dir() / scenario.controller_config
    settings = load_controller_settings(ctl_path)
    names = [c.strip() for c in args.controllers.split(",") if c.strip()]
    unknown = [c for c in names if c not in CONTROLLER_NAMES]
    if unknown or not names:
        raise ConfigError(f"--controllers: unknown {unknown}; choose from {', '.join(CONTROLLER_NAMES)}")
    records = [
        run_scenario(scenario, plant, settings, name, progress=terminal_progress(name)) for name in names
    ]
    out = Path(args.out)
    doc = write_outputs(records, out, report=not args.no_report)
    for name, met in doc["controllers"].items():
        print(
            f"{name}: IAE {met['iae_m3']:.2f} m3, outside band {met['time_outside_band_s']:.0f} s, "
            f"max |e| {met['max_abs_error_l_s']:.1f} l/s, limit violations {met['limit_violation_cycles']}, "
            f"compute p99 {met['cycle_compute_ms']['p99']:.2f} ms"
        )
    print(f"wrote {out / 'metrics.json'}, {out / 'timeseries.csv'}" + ("" if args.no_report else f", {out / 'report.html'}"))
    print(f"wall time {doc['wall_s']:.2f} s for {len(records)} x {scenario.cycles} cycles")
    return 0


def _cmd_scenarios(args: argparse.Namespace) -> int:
    from oilpipe.scenarios import builtin_scenarios, load_scenario

    for name in builtin_scenarios():
        sc = load_scenario(name)
        print(f"{name:24s} {sc.duration_s / 60:6.0f} min  {sc.plant_model:6s}  {sc.description}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="oilpipe", description="Adaptive-predictive control of a main oil pipeline")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("study", help="run a scenario offline, in one process, and write metrics and a report")
    p.add_argument("--scenario", default="paper", help="built-in scenario name or a TOML file (default: paper)")
    p.add_argument("--controllers", default="pid,mpc", help="comma-separated: pid, mpc (default: pid,mpc)")
    p.add_argument("--out", default="out/study", help="output directory (default: out/study)")
    p.add_argument("--config", default=None, help="plant config TOML (default: config/pipeline.toml)")
    p.add_argument("--controller-config", default=None, help="controller TOML (default: config/controller.toml)")
    p.add_argument("--no-report", action="store_true", help="skip report.html and the figures")
    p.set_defaults(func=_cmd_study)

    p = sub.add_parser("scenarios", help="list the built-in scenarios")
    p.set_defaults(func=_cmd_scenarios)

    _add_optional_commands(sub)
    return parser


def _add_optional_commands(sub) -> None:
    """Subcommands of the services, registered by their own modules."""
    from importlib import import_module

    for module_name, command, help_text in (
        ("plant_sim.process", "plant", "run the plant simulator as a PLC on Modbus TCP / OPC UA"),
        ("plant_sim.admin", "plant-fault", "inject a fault into a running plant simulator"),
        ("controller.service.main", "controller", "run the controller service (2 s soft-PLC cycle)"),
        ("controller.service.dispatch_users", "dispatch-user", "manage the dispatch OPC UA users (hashed passwords)"),
        ("oilpipe.hil", "hil", "run plant and controller as separate processes on a scenario"),
        ("oilpipe.bench", "bench", "run the benchmarks and print their figures"),
    ):
        try:
            module = import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name and module_name.startswith(exc.name):
                continue  # that service is not part of this build
            raise
        p = sub.add_parser(command, help=help_text)
        module.add_arguments(p)
        p.set_defaults(func=module.run)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"oilpipe: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("oilpipe: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into head and the like: not an error of ours
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
