"""The ``oilpipe`` command: one entry point, one subcommand per job.

Every bad input and every problem of the environment (a port in use, an output directory that
cannot be written, a missing or invalid config file) is one line on stderr and exit code 2,
found before any long work; SIGTERM is handled as SIGINT (``finally`` blocks run, child
processes are stopped) and ends the command with 143 (SIGINT: 130).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
from pathlib import Path
from typing import NoReturn

import tomli_w

from oilline.config import ConfigError
from oilpipe.cliutil import (
    OneLineParser,
    check_out_dir,
    interruptible,
    one_line,
    signalled,
    terminate_like_interrupt,
    terminated_by,
)

__all__ = ["main", "run", "build_parser", "version"]


def version() -> str:
    try:
        from importlib.metadata import PackageNotFoundError
        from importlib.metadata import version as dist_version

        return dist_version("oilpipe")
    except PackageNotFoundError:  # a source tree that is not installed
        from oilpipe import __version__

        return __version__


def _cmd_study(args: argparse.Namespace) -> int:
    from controller.registry import CONTROLLER_NAMES
    from controller.settings import load_controller_settings
    from oilline.config import default_config_dir
    from oilline.scenarios import load_scenario, scenario_plant_config
    from oilpipe.study import run_scenario, terminal_progress, write_outputs

    scenario = load_scenario(args.scenario)
    plant = scenario_plant_config(scenario, args.config)
    ctl_path = args.controller_config
    if ctl_path is None and scenario.controller_config is not None:
        ctl_path = default_config_dir() / scenario.controller_config
    settings = load_controller_settings(ctl_path)
    if args.split_rule is not None:
        settings = settings.model_copy(update={"split": settings.split.model_copy(update={"rule": args.split_rule})})
    names = [c.strip() for c in args.controllers.split(",") if c.strip()]
    unknown = [c for c in names if c not in CONTROLLER_NAMES]
    if unknown or not names:
        raise ConfigError(f"--controllers: unknown {unknown}; choose from {', '.join(CONTROLLER_NAMES)}")
    out = check_out_dir(args.out)  # before the run, not after it
    records = [
        run_scenario(scenario, plant, settings, name, progress=interruptible(terminal_progress(name)))
        for name in names
    ]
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
    from oilline.scenarios import builtin_scenarios, load_scenario, scenarios_dir

    names = builtin_scenarios()
    if not names:
        raise ConfigError(f"no built-in scenarios in {scenarios_dir()} (OILPIPE_CONFIG_DIR or the package's defaults)")
    for name in names:
        sc = load_scenario(name)
        line = Path(sc.plant_config).stem if sc.plant_config else "study"
        print(f"{name:24s} {sc.duration_s / 60:6.0f} min  {sc.plant_model:6s} {line:10s} {sc.description}")
    return 0


# ---------------------------------------------------------------- the controller on an accelerated clock

_REAL_TIME_FIGURES = ("read_budget_s", "compute_budget_s", "write_budget_s", "publish_budget_s", "record_budget_s")


def _scaled_service_config(args: argparse.Namespace) -> tuple[Path, str] | None:
    """For ``--time-scale N``: the service config with its real-time budgets and plant timeout divided by N.

    Only when the config as given does not fit the accelerated wall period, and only for a file
    written for real time (no ``cycle.time_scale`` of its own other than 1: ``config/service.toml``
    ships real-time figures); a config written for a faster clock is taken as it is, and its own
    error stands. Returns (path of the derived file, note) or None when nothing needs scaling.
    """
    from controller.service.config import CycleConfig, PlantLinkConfig, load_service_config
    from oilline.config import default_config_dir, read_toml

    default = default_config_dir() / "service.toml"
    path: Path | None = Path(args.config) if args.config else default if default.exists() else None
    overrides = {"cycle.time_scale": args.time_scale, "cycle.lockstep": args.lockstep}
    try:
        load_service_config(path, overrides)
        return None  # fits as it is
    except ConfigError as exc:
        first_error = exc
    data = read_toml(path) if path is not None else {}
    cycle = dict(data.get("cycle") or {})
    scale = float(args.time_scale) if args.time_scale is not None else 1.0
    # Only a file written for real time (no time_scale of its own) has real-time figures to scale.
    if args.lockstep or cycle.get("lockstep") or float(cycle.get("time_scale", 1.0)) != 1.0 or not scale > 1.0:
        raise first_error
    plant = dict(data.get("plant") or {})
    for key in _REAL_TIME_FIGURES:
        cycle[key] = float(cycle.get(key, CycleConfig.model_fields[key].default)) / scale
    plant["timeout_s"] = float(plant.get("timeout_s", PlantLinkConfig.model_fields["timeout_s"].default)) / scale
    derived = dict(data, cycle=cycle, plant=plant)
    tmp = Path(tempfile.mkdtemp(prefix="oilpipe-controller-"))
    out = tmp / "service.toml"
    out.write_text(tomli_w.dumps(derived))
    try:
        load_service_config(out, overrides)
    except ConfigError:
        raise first_error from None  # scaling does not make it fit: the config's own error
    source = path if path is not None else "the defaults"
    note = (f"oilpipe controller: time scale {scale:g}: the stage budgets and plant.timeout_s of {source} are "
            f"real-time figures, used divided by {scale:g} (read {cycle['read_budget_s']:.3g} s, compute "
            f"{cycle['compute_budget_s']:.3g} s, write {cycle['write_budget_s']:.3g} s, plant timeout "
            f"{plant['timeout_s']:.3g} s of a {2.0 / scale:.3g} s wall period); set them in the config to choose")
    return out, note


def _cmd_controller(args: argparse.Namespace) -> int:
    from controller.service import main as service

    scaled = _scaled_service_config(args) if args.time_scale is not None else None
    if scaled is None:
        return service.run(args)
    path, note = scaled
    print(note, file=sys.stderr, flush=True)
    args.config = str(path)
    try:
        return service.run(args)
    finally:
        path.unlink(missing_ok=True)
        path.parent.rmdir()


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="oilpipe", description="Adaptive-predictive control of a main oil pipeline")
    parser.add_argument("--version", action="version", version=f"oilpipe {version()}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)

    p = sub.add_parser("study", help="run a scenario offline, in one process, and write metrics and a report")
    p.add_argument("--scenario", default="paper", help="built-in scenario name or a TOML file (default: paper)")
    p.add_argument("--controllers", default="pid,mpc", help="comma-separated: pid, mpc (default: pid,mpc)")
    p.add_argument("--out", default="out/study", help="output directory (default: out/study)")
    p.add_argument("--config", default=None,
                   help="plant config TOML (default: the scenario's line, else config/pipeline.toml)")
    p.add_argument("--controller-config", default=None, help="controller TOML (default: config/controller.toml)")
    p.add_argument("--split-rule", default=None, choices=("centre", "upstream", "downstream", "energy"),
                   help="how the stations share the rise (default: the controller config's [split] rule)")
    p.add_argument("--no-report", action="store_true", help="skip report.html and the figures")
    p.set_defaults(func=_cmd_study)

    p = sub.add_parser("scenarios", help="list the built-in scenarios")
    p.set_defaults(func=_cmd_scenarios)

    _add_optional_commands(sub)
    return parser


def _add_optional_commands(sub) -> None:
    """Subcommands of the services, registered by their own modules."""
    from importlib import import_module

    wrappers = {"controller": _cmd_controller}
    for module_name, command, help_text in (
        ("plant_sim.process", "plant", "run the plant simulator as a PLC on Modbus TCP / OPC UA"),
        ("plant_sim.admin", "plant-fault", "inject a fault into a running plant simulator"),
        ("controller.service.main", "controller", "run the controller service (2 s soft-PLC cycle)"),
        ("controller.service.dispatch.users", "dispatch-user", "manage the dispatch OPC UA users (hashed passwords)"),
        ("oilpipe.hil", "hil", "run plant and controller as separate processes on a scenario"),
        ("oilpipe.historian_cli", "historian", "the controller historian: export cycles and events, summarise runs"),
        ("oilpipe.campaign", "campaign", "a randomized scenario campaign: both controllers, judged against the criteria"),
        ("oilpipe.steady_cli", "steady", "a line's steady operating points and the energy-optimal load split's saving"),
    ):
        try:
            module = import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name and module_name.startswith(exc.name):
                continue  # that service is not part of this build
            raise
        p = sub.add_parser(command, help=help_text)
        module.add_arguments(p)
        p.set_defaults(func=wrappers.get(command, module.run))
    try:
        from controller.service.dispatch import nodeset as dispatch_nodeset
    except ModuleNotFoundError as exc:
        if not (exc.name and "controller.service.dispatch.nodeset".startswith(exc.name)):
            raise
        return
    p = sub.add_parser("dispatch", help="the dispatch OPC UA server's information model")
    what = p.add_subparsers(dest="dispatch_command", required=True, parser_class=OneLineParser)
    q = what.add_parser("nodeset", help="export the information model as a NodeSet2 XML file (UANodeSet schema)")
    dispatch_nodeset.add_arguments(q)
    q.set_defaults(func=dispatch_nodeset.run)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    terminate_like_interrupt()
    logging.getLogger("oilpipe").debug("oilpipe %s: started", args.command)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"oilpipe {args.command}: {one_line(str(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return _interrupted(args.command)
    except Exception:
        if not signalled():
            raise
        # The signal's KeyboardInterrupt surfaced as another error (a library's cleanup raising while it
        # unwound, or a child stopped on the way out): the command was interrupted, and says so.
        logging.getLogger("oilpipe").debug("error while interrupted", exc_info=True)
        return _interrupted(args.command)
    except BrokenPipeError:  # output piped into head and the like: not an error of ours
        sys.stderr.close()
        return 0


def _interrupted(command: str) -> int:
    """Say how the command ended; its exit status, 128 + the signal."""
    sig = terminated_by()
    print(f"oilpipe {command}: {'terminated (SIGTERM)' if sig else 'interrupted'}", file=sys.stderr)
    return 128 + sig if sig else 130


def run(argv: list[str] | None = None) -> NoReturn:
    """The console script: exits with main's status, after a signal too."""
    code = main(argv)
    if signalled():
        # Seen on a loaded machine: a SIGTERM landing while the command imports its modules ended the
        # process with SIGINT's status after main had printed "terminated" and returned 143 (CPython's
        # exit for a KeyboardInterrupt it counted as unhandled). After a signal the status is main's.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    run()
