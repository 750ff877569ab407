"""``oilpipe hil``: plant and controller as separate OS processes, one scenario, the study's outputs.

The plant simulator (``oilpipe plant``) and the controller service
(``oilpipe controller``) run as two processes connected over Modbus TCP on
loopback (or OPC UA with ``--io opcua``). The scenario's plant side
(viscosity, noise, sensor faults, trips) runs in the plant process; its
operator side (start, setpoints, modes, manual speeds, stop) is applied as a
dispatch operator would: through the controller's OPC UA server, by an
authenticated client on a secured endpoint (``--operator opcua``, the
default with a clock), or by the controller's own scenario script
(``--operator script``, the default in lockstep, where OPC UA writes could
not be placed on an exact cycle).

The metrics need the true plant state, which the controller never sees: the
plant writes it to a truth log (``--truth-log``), and the record is joined
from that log and the controller's historian on plant time. The outputs are
the same ``metrics.json``, ``timeseries.csv`` and ``report.html`` as
``oilpipe study`` (with the profiles, the mode transitions from the historian,
the run's timeline and a ``run`` record: protocol, clock, operator path, the
stations' watchdog events); the processes' logs, the plant's event log
(``plant-events.jsonl``) and the historian stay in ``OUT/hil/``.

On a clock the controller starts first and the plant's station watchdog arms
at the controller's first heartbeat (``watchdog_armed_at_start = false`` in
the run's ``plc.toml``, the shipped settings otherwise): the start of a run is
no watchdog event. SIGTERM and SIGINT stop both processes (their process
groups), whatever happens. Plant and controller run with the real-time policy
SCHED_RR where the user may (``--priority``; else nice -10, else as started), as
a soft PLC would: at 60x a cycle is 33 ms of wall time, its Modbus timeout
7 ms and its compute budget 17 ms.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import tomli_w

from oilline.config import ConfigError, default_config_dir
from oilline.scenarios import (
    CommandEvent,
    LineupEvent,
    ManualSpeedEvent,
    ModeEvent,
    Scenario,
    load_scenario,
    scenario_plant_config,
    scenarios_dir,
)
from oilline.tags import load_tag_table
from oilpipe.cliutil import signalled

__all__ = ["add_arguments", "run", "HilRun"]

OPERATOR_USER = "hil-operator"
CLIENT_URI = "urn:oilpipe:hil:operator"
READY_TIMEOUT_S = 60.0
DEFAULT_TIME_SCALE = 60.0
# Shares of the wall period for the stage budgets on an accelerated clock (at 60x: 33 ms). A read or write
# that times out takes the plant link down (Fallback for at least 30 cycles); a compute over its budget
# costs heartbeats (the next cycles wait behind it), and a run of them trips the stations' watchdog
# (max(3 cycles, [plc] watchdog_min_s)). Measured at 60x on a loaded 2-core machine with the processes at
# SCHED_RR: Modbus read/write p99.9 4.3 ms, compute p99 9-17 ms: compute gets half the period.
BUDGET_SHARES = {"read": 0.22, "compute": 0.5, "write": 0.22, "publish": 0.1, "record": 0.1}
PLANT_TIMEOUT_SHARE = 0.22
OPERATOR_POLL_MAX_S = 0.5
"""Longest wait between two reads of the controller's cycle count while no operator event is near."""
RECONNECT_S = 0.05
"""On a clock, the controller's (re)connect attempts to the plant on loopback: every 50 ms."""


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(v) and v > 0.0):
        raise argparse.ArgumentTypeError(f"{text}: must be a positive number (1 = real time)")
    return v


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="paper", help="built-in scenario name or a TOML file (default: paper)")
    clock = parser.add_mutually_exclusive_group()
    clock.add_argument("--time-scale", type=_positive_float, default=None,
                       help=f"model seconds per wall second (default {DEFAULT_TIME_SCALE:g}; 1 = real time)")
    clock.add_argument("--lockstep", action="store_true", help="deterministic: the controller steps the plant")
    parser.add_argument("--out", default="out/hil", help="output directory (default: out/hil)")
    parser.add_argument("--io", choices=("modbus", "opcua"), default="modbus", help="controller <-> plant protocol")
    parser.add_argument("--controller", choices=("mpc", "pid"), default=None,
                        help="operating controller (default: the controller config's)")
    parser.add_argument("--operator", choices=("opcua", "script"), default=None,
                        help="how operator events reach the controller (default: opcua, script in lockstep)")
    parser.add_argument("--no-report", action="store_true", help="skip report.html and the figures")
    parser.add_argument("--priority", choices=("realtime", "high", "normal"), default="realtime",
                        help="plant and controller above the machine's other work, as a soft PLC runs, where permitted "
                             "(root, CAP_SYS_NICE): realtime (default): SCHED_RR 10 (processes they start: not), "
                             "else nice -10; high: nice -10; normal: as started")


@dataclass
class _Proc:
    name: str
    popen: subprocess.Popen
    ready: dict

    def alive(self) -> bool:
        return self.popen.poll() is None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _scenario_path(arg: str) -> Path:
    p = Path(arg)
    return p if p.suffix == ".toml" else scenarios_dir() / f"{arg}.toml"


HIGH_PRIORITY_NICE = -10
REALTIME_PRIORITY = 10
"""SCHED_RR priority of plant and controller with ``--priority realtime`` (the kernel's RT throttling,
``sched_rt_runtime_us``, still leaves the machine 5 % of each second)."""


def _raise_priority() -> None:  # in the child, before exec: every thread it starts inherits it
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, HIGH_PRIORITY_NICE)


def _realtime_priority() -> None:  # in the child, before exec; its threads inherit it, its children do not
    try:
        os.sched_setscheduler(0, os.SCHED_RR | os.SCHED_RESET_ON_FORK, os.sched_param(REALTIME_PRIORITY))
    except (OSError, AttributeError):
        _raise_priority()


def may_run_realtime() -> bool:
    """Whether this process may take a real-time scheduling policy (tried on itself, then given back)."""
    try:
        before = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(REALTIME_PRIORITY))
        os.sched_setscheduler(0, before[0], before[1])
        return True
    except (OSError, AttributeError):
        return False


def may_raise_priority() -> bool:
    """Whether this user may lower a nice value (root, CAP_SYS_NICE, or an RLIMIT_NICE that allows it)."""
    if os.geteuid() == 0:
        return True
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_NICE)
        return soft == resource.RLIM_INFINITY or 20 - soft <= HIGH_PRIORITY_NICE
    except (ImportError, OSError, AttributeError):
        return False


def _start(name: str, argv: list[str], log_path: Path, env: dict[str, str], procs: list[_Proc],
           priority: str = "normal") -> _Proc:
    """Start a service in its own process group and wait for its JSON ``ready`` line.

    The process joins ``procs`` at once, so that an interrupt while it starts stops it too.
    """
    log = open(log_path, "w")  # noqa: SIM115 - the child writes to it for its whole life
    popen = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=log, text=True, start_new_session=True, env=env,
                             preexec_fn={"high": _raise_priority, "realtime": _realtime_priority}.get(
                                 priority))
    proc = _Proc(name, popen, {})
    procs.append(proc)
    deadline = time.monotonic() + READY_TIMEOUT_S
    assert popen.stdout is not None
    while time.monotonic() < deadline:
        line = popen.stdout.readline()
        if not line:
            break
        with contextlib.suppress(json.JSONDecodeError):
            info = json.loads(line)
            if isinstance(info, dict) and info.get("event") == "ready":
                proc.ready = info
                return proc
    _stop(proc, timeout_s=2.0)
    tail = log_path.read_text()[-2000:]
    raise RuntimeError(f"{name} did not become ready (exit {popen.returncode}); log tail:\n{tail}")


def _stop(proc: _Proc, timeout_s: float = 10.0) -> int | None:
    """SIGTERM, then SIGKILL, to the whole process group: nothing is left behind."""
    p = proc.popen
    if p.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGTERM)
        try:
            p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(5.0)
    return p.returncode


def _cycles_done(metrics_port: int) -> int | None:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=1.0) as r:
            for line in r.read().decode().splitlines():
                if line.startswith("oilpipe_controller_cycles_total "):
                    return int(float(line.split()[1]))
    except OSError:
        return None
    return None


class HilRun:
    """One HIL run: its working directory, processes and the operator client."""

    def __init__(self, scenario: Scenario, scenario_path: Path, args: argparse.Namespace):
        self.scenario = scenario
        self.scenario_path = scenario_path
        self.args = args
        self.out = Path(args.out)
        self.work = self.out / "hil"
        self.lockstep = bool(args.lockstep)
        self.time_scale = 1.0 if self.lockstep else float(
            DEFAULT_TIME_SCALE if args.time_scale is None else args.time_scale)
        if not (math.isfinite(self.time_scale) and self.time_scale > 0):
            raise ConfigError(f"--time-scale {args.time_scale}: must be a positive number")
        self.operator = args.operator or ("script" if self.lockstep else "opcua")
        if self.operator == "opcua" and self.lockstep:
            raise ConfigError("--operator opcua needs a clock: use --time-scale, or --operator script with --lockstep")
        self.env = dict(os.environ, OILPIPE_CONFIG_DIR=str(default_config_dir()), PYTHONUNBUFFERED="1")
        self.procs: list[_Proc] = []
        wanted = getattr(args, "priority", "normal")
        if wanted == "realtime" and not may_run_realtime():
            wanted = "high"
        if wanted == "high" and not may_raise_priority():
            wanted = "normal"
        self.priority = wanted
        self.password = secrets.token_urlsafe(18)

    # Files ---------------------------------------------------------------
    def _prepare(self) -> Path:
        for sub in ("pki/trusted", "data"):
            (self.work / sub).mkdir(parents=True, exist_ok=True)
        for f in ("truth.jsonl", "plant-events.jsonl", "plc.toml", "historian.sqlite", "historian.sqlite-wal", "historian.sqlite-shm", "state.json"):
            (self.work / f).unlink(missing_ok=True)
        service = self.work / "service.toml"
        lines = ["[cycle]", f"lockstep = {str(self.lockstep).lower()}", f"time_scale = {self.time_scale}"]
        if not self.lockstep:
            # The stage budgets shrink with the wall period of an accelerated clock.
            period = self.scenario.cycle_s / self.time_scale
            for stage, share in BUDGET_SHARES.items():
                lines.append(f"{stage}_budget_s = {period * share:.6g}")
            lines += ["[plant]", f"timeout_s = {period * PLANT_TIMEOUT_SHARE:.6g}", "retries = 0",
                      f"reconnect_min_s = {RECONNECT_S}", f"reconnect_max_s = {RECONNECT_S}"]
        lines += ["[control]", f"setpoint_m3_s = {self.scenario.setpoint_at(0.0)}", f"startup_s = {self.scenario.startup_s}"]
        lines += ["[state]", "max_age_s = 1.0"]
        if self.operator == "opcua":
            self.dispatch_port = _free_port()
            self._write_dispatch_files()
            lines += ["[dispatch]", "enabled = true", f'config = "{self.work / "dispatch.toml"}"']
        service.write_text("\n".join(lines) + "\n")
        self._write_plc_file()
        return service

    def _write_plc_file(self) -> None:
        """The shipped station PLC settings, the watchdog armed at the controller's first heartbeat.

        On its clock the plant runs for a moment before the controller's first heartbeat (the
        controller starts its dispatch server before its first cycle): a watchdog armed from the
        start would take the stations to local then, an event that says nothing about the run.
        Armed at the first heartbeat, as a station's communication watchdog is once the control
        centre has taken it over, it then works as shipped (max(watchdog_cycles, watchdog_min_s)).
        """
        from plant_sim.plc import load_plc_config

        plc = load_plc_config().model_dump(mode="json") | {"watchdog_armed_at_start": False}
        self.plc_file = self.work / "plc.toml"
        self.plc_file.write_text(tomli_w.dumps({"plc": plc}))

    def _write_dispatch_files(self) -> None:
        from asyncua.crypto import cert_gen
        from cryptography import x509
        from cryptography.hazmat.primitives.serialization import Encoding
        from cryptography.x509.oid import ExtendedKeyUsageOID

        from controller.service.dispatch.users import UserRecord, hash_password, write_users

        pki = self.work / "pki"
        key = cert_gen.generate_private_key()
        cert = cert_gen.generate_self_signed_app_certificate(
            key, "oilpipe-hil-operator", {},
            [x509.UniformResourceIdentifier(CLIENT_URI), x509.DNSName(socket.gethostname()), x509.DNSName("localhost")],
            extended=[ExtendedKeyUsageOID.CLIENT_AUTH], days=2)
        self.client_cert, self.client_key = pki / "hil-operator.der", pki / "hil-operator.pem"
        self.client_cert.write_bytes(cert.public_bytes(Encoding.DER))
        self.client_key.write_bytes(cert_gen.dump_private_key_as_pem(key))
        (pki / "trusted" / "hil-operator.der").write_bytes(self.client_cert.read_bytes())
        write_users(pki / "users.toml", {OPERATOR_USER: UserRecord(OPERATOR_USER, "operator", hash_password(self.password))})
        self.dispatch_url = f"opc.tcp://127.0.0.1:{self.dispatch_port}/oilpipe/controller"
        (self.work / "dispatch.toml").write_text(
            f'endpoint = "{self.dispatch_url}"\n'
            "[security]\n"
            f'certificate = "{pki / "server_cert.der"}"\nprivate_key = "{pki / "server_key.pem"}"\n'
            f'trusted_dir = "{pki / "trusted"}"\ncrl_dir = "{pki / "crl"}"\nrejected_dir = "{pki / "rejected"}"\n'
            f'users_file = "{pki / "users.toml"}"\n'
            "[commands]\nsetpoint_min_interval_s = 0.0\n"
            "[history]\n"
            f'database = "{self.work / "data" / "dispatch_history.sqlite"}"\n'
        )

    # Processes -----------------------------------------------------------
    def start(self) -> None:
        """Start plant and controller.

        On a clock the controller starts first and waits for the plant (retrying every
        ``RECONNECT_S``), so that its first heartbeat reaches the plant within a fraction of a second
        of the plant's start, well inside the stations' watchdog (``[plc] watchdog_min_s``): the run
        begins with the stations in remote, as they would be under a running control centre. In
        lockstep nothing moves before the controller's first step: the plant starts first.
        """
        service = self._prepare()
        py = sys.executable
        modbus_port = 0 if self.lockstep else _free_port()
        plant_argv = [py, "-m", "plant_sim.process", "--scenario", str(self.scenario_path),
                      "--port", str(modbus_port), "--admin-port", "0", "--truth-log", str(self.work / "truth.jsonl"),
                      "--event-log", str(self.work / "plant-events.jsonl"), "--plc", str(self.plc_file)]
        plant_argv += ["--lockstep"] if self.lockstep else ["--time-scale", str(self.time_scale)]
        opcua_endpoint = f"opc.tcp://127.0.0.1:{_free_port()}/oilpipe/plant"
        if self.args.io == "opcua":
            plant_argv += ["--opcua", "--opcua-endpoint", opcua_endpoint]

        def controller_argv(port: int) -> list[str]:
            argv = [py, "-m", "controller.service.main", "--config", str(service), "--io", self.args.io,
                    "--host", "127.0.0.1", "--port", str(port),
                    "--historian", str(self.work / "historian.sqlite"), "--state", str(self.work / "state.json"),
                    "--metrics-port", "0", "--max-cycles", str(self.scenario.cycles), "--log-format", "json"]
            if self.args.io == "opcua":
                argv += ["--opcua-endpoint", opcua_endpoint]
            if self.args.controller:
                argv += ["--controller", self.args.controller]
            if self.scenario.controller_config:
                argv += ["--controller-config", str(default_config_dir() / self.scenario.controller_config)]
            if self.operator == "script":
                argv += ["--scenario", str(self.scenario_path)]
            return argv

        if self.lockstep:
            self.plant_proc = _start("plant", plant_argv, self.work / "plant.log", self.env, self.procs,
                                     self.priority)
            port = int(self.plant_proc.ready["modbus"]["port"])
            self.ctl_proc = _start("controller", controller_argv(port), self.work / "controller.log", self.env,
                                   self.procs, self.priority)
        else:
            self.ctl_proc = _start("controller", controller_argv(modbus_port), self.work / "controller.log",
                                   self.env, self.procs, self.priority)
            self.plant_proc = _start("plant", plant_argv, self.work / "plant.log", self.env, self.procs,
                                     self.priority)
        self.metrics_port = int(self.ctl_proc.ready["metrics"]["port"])

    def stop(self) -> None:
        """SIGTERM to the controller, then the plant (each its whole process group); SIGKILL if they hang.

        Runs to the end whatever signal comes meanwhile: no process of the run is left behind.
        """
        old = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            for proc in sorted(self.procs, key=lambda p: p.name != "controller"):  # the controller first
                _stop(proc)
        finally:
            for sig, handler in old.items():
                signal.signal(sig, handler)

    # The run ---------------------------------------------------------------
    def wait(self, progress) -> None:
        ctl = self.ctl_proc
        total = self.scenario.cycles
        if self.operator == "opcua":
            asyncio.run(self._operate(progress))
        while ctl.alive():
            if signalled():  # a KeyboardInterrupt that something swallowed (a __del__, a cleanup): stop all the same
                raise KeyboardInterrupt
            done = _cycles_done(self.metrics_port)
            if done is not None and progress:
                progress(min(done, total), total)
            time.sleep(0.2)
        if ctl.popen.returncode not in (0, None):
            raise RuntimeError(f"controller exited with {ctl.popen.returncode}; see {self.work / 'controller.log'}")
        if progress:
            progress(total, total)

    async def _operate(self, progress) -> None:
        """Apply the scenario's operator side through the dispatch server, on model time."""
        from asyncua import Client, ua
        from asyncua.crypto import security_policies

        ctl = self.ctl_proc
        server_cert = self.work / "pki" / "server_cert.der"
        deadline = time.monotonic() + READY_TIMEOUT_S
        while True:  # the dispatch server comes up after the service's ready line
            client = Client(self.dispatch_url, timeout=10.0)
            client.application_uri = CLIENT_URI
            client.session_timeout = 600_000  # the server's ceiling; asyncua asks for an hour by default
            try:
                if not server_cert.exists():
                    raise ConnectionError("no server certificate yet")
                await client.set_security(
                    security_policies.SecurityPolicyBasic256Sha256, str(self.client_cert), str(self.client_key),
                    server_certificate=str(server_cert), mode=ua.MessageSecurityMode.SignAndEncrypt)
                client.set_user(OPERATOR_USER)
                client.set_password(self.password)
                await client.connect()
                break
            except (TimeoutError, OSError, ConnectionError, ua.UaError) as exc:
                if time.monotonic() > deadline or not ctl.alive():
                    raise RuntimeError(f"cannot reach the dispatch server at {self.dispatch_url}: {exc}") from exc
                await asyncio.sleep(0.2)
        events = self._operator_events()
        total = self.scenario.cycles
        period = self.scenario.cycle_s / self.time_scale
        try:
            ns = await client.get_namespace_index("urn:oilpipe:controller")
            pipeline = await client.nodes.objects.get_child([f"{ns}:Pipeline"])
            cycles = await pipeline.get_child([f"{ns}:CycleCount"])
            while events and ctl.alive():
                dv = await cycles.read_data_value(raise_on_bad_status=False)
                if dv.StatusCode is None or not dv.StatusCode.is_good() or dv.Value is None or dv.Value.Value is None:
                    # Not published yet (UncertainInitialValue before the controller's first cycle): not yet.
                    await asyncio.sleep(period)
                    continue
                done = int(dv.Value.Value)
                if progress:
                    progress(min(done, total), total)
                t_model = done * self.scenario.cycle_s
                while events and events[0][0] <= t_model + 1e-9:
                    _, action, value = events.pop(0)
                    try:
                        await self._apply(client, pipeline, ns, action, value)
                    except ua.UaStatusCodeError as exc:  # refused, as an operator's would be: logged, run goes on
                        logging.getLogger("oilpipe.hil").warning("operator %s %s refused: %s", action, value, exc)
                if not events:
                    break
                # Read often only when the next event is near: every read is work for the controller's process.
                wall_to_next = (events[0][0] - t_model) / self.time_scale
                await asyncio.sleep(min(max(0.25 * period, 0.5 * wall_to_next), OPERATOR_POLL_MAX_S))
        finally:
            await client.disconnect()

    async def _apply(self, client, pipeline, ns: int, action: str, value) -> None:
        from asyncua import ua

        if action == "setpoint":
            node = await pipeline.get_child([f"{ns}:FlowSetpoint"])
            await node.write_value(ua.DataValue(ua.Variant(float(value), ua.VariantType.Double)))
        elif action == "method":
            name, arg = value
            method = await pipeline.get_child([f"{ns}:{name}"])
            args = [] if arg is None else [ua.Variant(arg, ua.VariantType.String)]
            await pipeline.call_method(method, *args)
        elif action == "manual_speed":
            station, speed = value
            node = await pipeline.get_child([f"{ns}:Stations", f"{ns}:{station}", f"{ns}:ManualSpeed"])
            await node.write_value(ua.DataValue(ua.Variant(float(speed), ua.VariantType.Double)))

    def _operator_events(self) -> list[tuple[float, str, object]]:
        sc = self.scenario
        ev: list[tuple[float, str, object]] = []
        if sc.start_from_rest:
            ev.append((0.0, "method", ("Start", None)))
        for step in sc.setpoint[1:]:
            ev.append((step.t_s, "setpoint", step.flow_m3_s))
        for e in sc.events:
            if isinstance(e, ModeEvent):
                ev.append((e.t_s, "method", ("SetMode", e.mode.capitalize())))
            elif isinstance(e, ManualSpeedEvent):
                ev.append((e.t_s, "manual_speed", (e.station.upper(), e.speed)))
            elif isinstance(e, CommandEvent):
                ev.append((e.t_s, "method", ("Start" if e.command == "start" else "Stop", None)))
            elif isinstance(e, LineupEvent):
                ev.append((e.t_s, "method", ("ApplyLineup", "+".join(e.stations))))
        return sorted(ev, key=lambda x: x[0])

    # The record --------------------------------------------------------------
    def record(self, plant_config, controller_name: str):
        """The study's RunRecord: controller cycles from the historian, truth from the plant's log.

        Also filled as the study fills them: the pressure profiles at the study's moments, the mode
        transitions (the historian's ``mode_change`` events, on plant time); and for the report the
        run's description (``run_info``) and its timeline (``timeline``: mode changes, operator
        actions, alarms, the plant's events, the scenario's faults).
        """
        from controller.service.historian import (
            read_cycles,
            read_events,
            read_measurements,
            verdicts,
        )
        from oilline.hydraulics.line import Line, pressure_profile
        from oilline.signals import measurement_names
        from oilpipe.study import (
            PROFILE_MOMENTS_FRACTIONS,
            RunRecord,
            _profile_with_suctions,
            record_row,
        )
        from plant_sim.model import PlantOutputs

        truth: dict[float, dict] = {}
        with open(self.work / "truth.jsonl") as fh:
            for text in fh:
                row = json.loads(text)
                truth[round(row["t_s"], 3)] = row
        line = Line.from_config(plant_config)
        cycles = read_cycles(self.work / "historian.sqlite")
        meas = read_measurements(self.work / "historian.sqlite")
        rec = RunRecord(controller=controller_name, scenario=self.scenario, plant=plant_config)
        tags = measurement_names(plant_config.pipeline)  # a verdict column each, as in the study
        missing = 0
        matched = [row for row in cycles if round(row["plant_time_s"], 3) in truth]
        n = len(matched)
        moments = {min(n - 1, int(round(f * (n - 1)))) for f in PROFILE_MOMENTS_FRACTIONS} if n else set()
        k = -1
        for row in cycles:
            tr = truth.get(round(row["plant_time_s"], 3))
            if tr is None:
                missing += 1
                continue
            k += 1
            prof = pressure_profile(line, tr["flow_m3_s"], 0.0, tr["speeds"], tr["viscosity_m2_s"])
            out = PlantOutputs(
                time_s=tr["t_s"], flow_m3_s=tr["flow_m3_s"], speeds=tuple(tr["speeds"]), running=tuple(tr["running"]),
                suction_bar=tuple(tr["suction_bar"]), discharge_bar=tuple(tr["discharge_bar"]),
                route_pressure_bar=(), tank_pressure_bar=plant_config.pipeline.tank_pressure_bar,
                min_line_bar=tr["min_line_bar"], min_line_x_km=math.nan, max_pressure_bar=tr["max_pressure_bar"],
                viscosity_m2_s=tr["viscosity_m2_s"], slack_line=False, profile=prof,
            )
            flow_meas = meas.get(row["id"], {}).get("flow_m3_s", {}).get("value")
            rec.rows.append(record_row(
                tr["t_s"], out, flow_meas, row["setpoint_m3_s"], (row["speed_cmd_1"], row["speed_cmd_2"]),
                row["diagnostics"] | {k: row[k] for k in ("flow_estimate_m3_s", "disturbance_estimate_m3_s", "a_hat",
                                                            "fallback_rung", "qp_status")},
                # A cycle without a computation (plant link down) took none: 0, not NaN (the percentiles).
                row["mode"], row["status"] or "", row["core_ms"] if math.isfinite(row["core_ms"]) else 0.0,
                verdicts(meas.get(row["id"], {})), tags, stations=[st.name for st in plant_config.pipeline.stations],
            ))
            if k in moments:
                rec.profiles.append(_profile_with_suctions(out, line))
        if not rec.rows:
            raise RuntimeError(f"no controller cycle matched the plant's truth log ({len(cycles)} cycles)")
        self.unmatched_cycles = missing
        events = read_events(self.work / "historian.sqlite")
        plant_time = _plant_clock(cycles)
        for e in events:
            e["plant_t_s"] = plant_time(e)
        rec.transitions = [
            {"t_s": e["plant_t_s"], "from": e["data"].get("from"), "to": e["data"].get("to"),
             "reason": e["data"].get("reason"), "by": e["source"]}
            for e in events if e["kind"] == "mode_change"
        ]
        plant_events = _read_jsonl(self.work / "plant-events.jsonl")
        # The run ends with the controller's last cycle; the plant, stopped after it, is unsupervised then.
        t_end = max((r["t_s"] for r in rec.rows), default=math.inf)
        plant_events = [e for e in plant_events if e.get("t_s", 0.0) <= t_end + 1e-9]
        self.watchdog_events = sum(1 for e in plant_events if e.get("kind") == "local_mode"
                                   and (e.get("detail") or {}).get("reason") == "watchdog")
        rec.timeline = hil_timeline(self.scenario, events, plant_events)
        rec.run_info = {
            "kind": "hil", "io": self.args.io, "lockstep": self.lockstep, "time_scale": self.time_scale,
            "operator": self.operator, "watchdog_events": self.watchdog_events,
            "unmatched_cycles": missing, "cycles": len(cycles),
        }
        return rec


def _read_jsonl(path: Path) -> list[dict]:
    if not path.exists():
        return []
    out = []
    with open(path) as fh:
        for line in fh:
            with contextlib.suppress(json.JSONDecodeError):
                out.append(json.loads(line))
    return out


def _plant_clock(cycles: list[dict]):
    """Plant time of a historian event: its cycle's, or (an event between cycles) the next cycle's by wall time."""
    import bisect

    # A cycle with the link down has no plant time: the controller's clock plus the run's offset.
    offsets = sorted(r["plant_time_s"] - r["t_s"] for r in cycles
                     if math.isfinite(r["plant_time_s"]) and math.isfinite(r["t_s"]))
    offset = offsets[len(offsets) // 2] if offsets else 0.0

    def plant_t(r: dict) -> float:
        return r["plant_time_s"] if math.isfinite(r["plant_time_s"]) else r["t_s"] + offset

    by_id = {r["id"]: plant_t(r) for r in cycles}
    walls = [r["wall_time"] for r in cycles]
    times = [plant_t(r) for r in cycles]

    def plant_time(e: dict) -> float | None:
        if e.get("cycle_id") in by_id:
            return by_id[e["cycle_id"]]
        w = e.get("wall_time")
        if w is None or not walls:
            return None
        i = min(bisect.bisect_left(walls, w), len(walls) - 1)
        return times[i]

    return plant_time


def hil_timeline(scenario: Scenario, events: list[dict], plant_events: list[dict]) -> list[dict]:
    """The run's story on plant time: the historian's events, the plant's event log, the scenario's faults."""
    from oilpipe.report import scenario_timeline

    kinds = {"mode_change": "mode", "operator_write": "operator", "alarm": "alarm", "alarm_cleared": "alarm",
             "service": "service", "gap": "service", "dispatch": "service"}
    out = [e for e in scenario_timeline(scenario) if e["kind"] == "fault"]
    for e in events:
        t = e.get("plant_t_s")
        if t is None or e["kind"] not in kinds:
            continue
        text = e["message"] if e["kind"] != "alarm_cleared" else f"cleared: {e['message']}"
        who = e.get("user") or e.get("source") or ""
        source = "controller" if who in ("", "controller") else f"controller ({who})"
        out.append({"t_s": float(t), "kind": kinds[e["kind"]], "source": source, "text": text})
    for e in plant_events:
        if e.get("kind") == "write_refused" and (e.get("detail") or {}).get("reason") == "stale_heartbeat":
            continue  # a retried write: the event log has it, the story does not need it
        detail = e.get("detail") or {}
        bits = ", ".join(f"{k} {v}" for k, v in detail.items() if k not in ("heartbeat",))
        out.append({"t_s": float(e.get("t_s", math.nan)), "kind": "plant",
                    "source": f"plant {e['station']}" if e.get("station") else "plant",
                    "text": e.get("kind", "") + (f" ({bits})" if bits else "")})
    return sorted(out, key=lambda x: (x["t_s"], x["kind"]))


def run(args: argparse.Namespace) -> int:
    import logging

    from controller.settings import load_controller_settings
    from oilpipe.cliutil import check_out_dir

    logging.getLogger("asyncua").setLevel(logging.WARNING)
    from oilpipe.study import terminal_progress, write_outputs

    # Everything that can be wrong with the input is found before any process starts.
    scenario = load_scenario(args.scenario)
    path = _scenario_path(args.scenario)
    plant_config = scenario_plant_config(scenario).model_copy(update={"plant_model": scenario.plant_model})
    load_tag_table().require_stations([s.name for s in plant_config.pipeline.stations],
                                      scenario.plant_config or "config/pipeline.toml")
    ctl_path = default_config_dir() / scenario.controller_config if scenario.controller_config else None
    controller_name = args.controller or load_controller_settings(ctl_path).operating_controller
    out = check_out_dir(args.out)
    hil = HilRun(scenario, path, args)
    t0 = time.perf_counter()
    try:
        hil.start()
        mode = "lockstep" if hil.lockstep else f"time scale {hil.time_scale:g}"
        mode += {"high": f", nice {HIGH_PRIORITY_NICE}", "realtime": f", SCHED_RR {REALTIME_PRIORITY}"}.get(
            hil.priority, "")
        print(f"hil: plant pid {hil.plant_proc.popen.pid}, controller pid {hil.ctl_proc.popen.pid} "
              f"({args.io}, {mode}, operator via {hil.operator}); logs in {hil.work}", flush=True)
        hil.wait(terminal_progress("hil " + scenario.name))
    finally:
        hil.stop()
    wall = time.perf_counter() - t0
    rec = hil.record(plant_config, controller_name)
    rec.wall_s = wall
    doc = write_outputs([rec], out, report=not args.no_report)
    # The run's own facts beside the study's keys: how it ran, and what the stations' watchdog did.
    doc["run"] = rec.run_info
    (out / "metrics.json").write_text(json.dumps(doc, indent=2, allow_nan=False, default=str))
    met = doc["controllers"][controller_name]
    print(f"{controller_name}: IAE {met['iae_m3']:.2f} m3, outside band {met['time_outside_band_s']:.0f} s, "
          f"max |e| {met['max_abs_error_l_s']:.1f} l/s, limit violations {met['limit_violation_cycles']}, "
          f"fallback cycles {met['fallback_cycles']}, watchdog events {hil.watchdog_events}, "
          f"compute p99 {met['cycle_compute_ms']['p99']:.2f} ms")
    print(f"hil: {len(rec.rows)} cycles in {wall:.1f} s; wrote {out / 'metrics.json'}, {out / 'timeseries.csv'}"
          + ("" if args.no_report else f", {out / 'report.html'}"))
    return 0
