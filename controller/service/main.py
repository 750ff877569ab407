"""``oilpipe controller --config FILE``: the controller service, a soft PLC on a 2 s cycle.

:class:`ControllerService` assembles the parts and reads like the job:

1. load the configs (service, plant, controller, tag table; a scenario's
   operator side for HIL runs) and build the control core, its operator
   handle, the tag interface over Modbus TCP or OPC UA, the historian and
   the telemetry endpoint;
2. wait for the plant, then **take over**: read the actual speeds and
   station states and the heartbeat counter from the plant's tags, restore
   the saved estimator/identifier state when it is recent, and start in the
   mode the plant and the saved state call for, without a bump;
3. start the dispatch process (:mod:`controller.service.dispatch.supervisor`)
   at once: the telemetry HTTP server and, when ``[dispatch] enabled``, the
   operators' OPC UA server, in an OS process of their own joined to this
   one by a bounded channel; after the take-over it gets the operator desk
   (:mod:`controller.service.dispatch.desk`), which answers its commands;
4. run the cycle (:mod:`controller.service.cycle`) on the monotonic
   deadline tick, or in lockstep with the plant's step handshake; the
   dispatch process is watched and restarted, the cycle never waits for it;
5. on SIGTERM/SIGINT (or at the end of a scenario, or after
   ``cycle.max_cycles``) finish the cycle in flight, save the state, stop
   the dispatch process, close.

``python -m controller.service.main --config config/service.toml`` is the
same command. The first line on stdout is a JSON ``ready`` record with the
bound metrics port and the dispatch process's pid; logs of both processes
go to stderr (JSON lines by default).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any, cast

from controller.core import ControlCore
from controller.modes import Mode
from controller.script import OperatorScript
from controller.service.config import ServiceConfig, load_service_config
from controller.service.cycle import ControlCycle, DeadlineTicker, PlantView
from controller.service.dispatch.config import load_dispatch_config
from controller.service.dispatch.desk import OperatorDesk
from controller.service.dispatch.supervisor import DispatchSupervisor
from controller.service.handle import AuditRecord, ControllerHandle
from controller.service.historian import Event, Historian, HistorianFileError
from controller.service.persist import capture_state, load_state, restore_operating, save_state
from controller.service.tagio import TagInterface
from controller.service.telemetry import ServiceMetrics, configure_logging
from controller.settings import load_controller_settings
from oilline.config import ConfigError, load_plant_config
from oilline.scenarios import load_scenario
from oilline.tagcodec import TagCodec
from oilline.tags import load_tag_table

__all__ = ["ControllerService", "add_arguments", "run", "main"]

log = logging.getLogger("controller.service")


class ControllerService:
    """The controller service: core, handle, tags, cycle, historian, telemetry, dispatch."""

    def __init__(self, config: ServiceConfig):
        self.config = config
        ctl = config.control
        self.plant_config = load_plant_config(ctl.plant_config)
        self.settings = load_controller_settings(ctl.controller_config)
        self.table = load_tag_table(ctl.tags)
        self.table.require_stations([s.name for s in self.plant_config.pipeline.stations],
                                    str(ctl.plant_config or "config/pipeline.toml"))
        self.codec = TagCodec(self.table)
        self.scenario = load_scenario(ctl.scenario) if ctl.scenario else None
        cycle_s = config.cycle.cycle_s
        if self.scenario is not None and abs(self.scenario.cycle_s - cycle_s) > 1e-9:
            raise ConfigError(f"cycle.cycle_s = {cycle_s} differs from the scenario's cycle_s = {self.scenario.cycle_s}")
        setpoint = self.scenario.setpoint_at(0.0) if self.scenario else ctl.setpoint_m3_s
        startup_s = self.scenario.startup_s if self.scenario else ctl.startup_s
        names = [t.name for t in self.table.measurements]
        # The validator's range of a measurement is the band the transmitter can carry (range + NAMUR margins).
        ranges = {n: self.codec.bands[n] for n in names}
        try:
            self.core = ControlCore(self.plant_config, self.settings, cycle_s, setpoint, startup_s,
                                    operating=ctl.operating_controller, ranges=ranges)
        except KeyError as exc:
            raise ConfigError(f"tag table lacks a measurement the controller needs: {exc}") from None
        self.handle = ControllerHandle(self.core, ctl.setpoint_rate_m3_s_per_min)
        self.tagio = TagInterface(self._driver(), self.table, config.plant.stale_after_s,
                                  config.plant.reconnect_min_s, config.plant.reconnect_max_s)
        self.metrics = ServiceMetrics()
        hcfg = config.historian
        self.historian = Historian(hcfg.path, hcfg.synchronous, hcfg.on_bad_file, hcfg.backlog_rows,
                                   hcfg.quick_check_max_s, config.cycle.record_budget_s) if hcfg.enabled else None
        # The dispatch server's own config: the desk here judges its commands and alarms.
        self.dispatch_config = None
        if config.dispatch.enabled:
            self.dispatch_config = load_dispatch_config(config.dispatch.config)
            if config.dispatch.endpoint is not None:
                self.dispatch_config = self.dispatch_config.model_validate(
                    self.dispatch_config.model_dump() | {"endpoint": config.dispatch.endpoint})
        live_s = max(config.cycle.period_s * config.telemetry.live_after_cycles,
                     config.plant.step_timeout_s * 2 if config.cycle.lockstep else 0.0)
        self.supervisor = DispatchSupervisor(config, self.metrics, live_s, self.core.operating_name,
                                             self._event, self._on_audit, self._alarm)
        if self.dispatch_config is not None:
            from urllib.parse import urlparse

            self.supervisor.endpoint_port_zero = urlparse(self.dispatch_config.endpoint).port == 0
        self.cycle: ControlCycle | None = None
        # The operators' desk exists from the start, so the dispatch process builds its server while the
        # service waits for the plant; it takes commands only after the take-over (desk.ready).
        from controller.service.dispatch.config import DispatchConfig

        self.desk = OperatorDesk(self.core, self.handle, self.plant_config, self.dispatch_config or DispatchConfig(),
                                 lambda: self.cycle.model_time() if self.cycle is not None else 0.0, self._event)
        self.desk.ready = False
        self.supervisor.attach(self.desk)
        self.stop_requested = asyncio.Event()
        self._unsubscribe_audit = self.handle.add_audit_listener(self._on_audit)

    def _driver(self):
        cfg = self.config
        tls = cfg.plant.tls
        if cfg.io == "modbus":
            from controller.service.io_modbus import ModbusDriver, TlsFileError, client_ssl_context

            unit = cfg.plant.unit_id if cfg.plant.unit_id is not None else self.table.modbus.unit_id
            ssl_context = None
            if tls is not None:  # Modbus/TCP Security; a file that does not load is a config error
                try:
                    ssl_context = client_ssl_context(tls.cert, tls.key, tls.ca)
                except TlsFileError as exc:
                    raise ConfigError(f"Modbus/TCP Security: {exc}") from None
            return ModbusDriver(self.codec, cfg.plant.host, cfg.plant.port, unit, cfg.plant.timeout_s,
                                cfg.plant.retries, ssl_context, tls.server_name if tls is not None else None)
        if tls is not None:
            log.warning("plant.tls applies to Modbus only: the OPC UA link to the plant is not secured by it")
        from controller.service.io_opcua import OpcuaDriver

        return OpcuaDriver(self.codec, cfg.plant.opcua_endpoint or self.table.opcua.endpoint, cfg.plant.timeout_s)

    # ---------------------------------------------------------------- events of the dispatch side
    def _event(self, ev: Event) -> None:
        """An event raised between cycles: with the next cycle, or at once before the first one."""
        if self.cycle is not None:
            self.cycle.add_event(ev)
        elif self.historian is not None and self.historian.run_id is not None:
            self.historian.event_now(ev)

    def _alarm(self, key: str, active: bool, message: str) -> None:
        """The service alarm ``key`` (the dispatch process's health): logged and recorded."""
        if self.cycle is not None:
            self.cycle._alarm(key, active, message, self.cycle._t_last, self.cycle._pending_events)
            if active:
                self.cycle._alarms[key] = message
        else:
            (log.warning if active else log.info)("alarm%s: %s", "" if active else " cleared", message,
                                                  extra={"alarm": key})
            self._event(Event("alarm" if active else "alarm_cleared", message, None, data={"alarm": key}))

    # ---------------------------------------------------------------- operator audit -> event log
    def _on_audit(self, rec: AuditRecord) -> None:
        ev = Event("operator_write", f"{rec.action} = {rec.value} {'accepted' if rec.accepted else 'refused'}",
                   None, "dispatch", rec.user,
                   {"action": rec.action, "value": rec.value, "accepted": rec.accepted, "detail": rec.detail},
                   wall_time=rec.wall_time)
        if self.historian is not None and self.historian.run_id is not None:
            self.historian.event_now(ev)

    # ---------------------------------------------------------------- life cycle
    async def start(self) -> dict[str, Any]:
        cfg = self.config
        info: dict[str, Any] = {"event": "ready", "pid": os.getpid(), "io": cfg.io, "lockstep": cfg.cycle.lockstep,
                                "controller": self.core.operating_name}
        if self.historian is not None:
            info["run_id"] = await self.historian.open({
                "io": cfg.io, "lockstep": cfg.cycle.lockstep, "controller": self.core.operating_name,
                "config": cfg.model_dump(mode="json")})
            info["historian"] = str(cfg.historian.path)
        telemetry = await self.supervisor.start()  # OSError when its telemetry port cannot be bound
        if telemetry is not None:
            info["metrics"] = {"host": telemetry["host"], "port": telemetry["port"]}
        if self.supervisor.pid is not None:
            info["dispatch_pid"] = self.supervisor.pid
        return info

    async def wait_for_plant(self) -> bool:
        """Retry (with the tag interface's back-off) until the plant answers; False if stopped first."""
        while not self.stop_requested.is_set():
            if await self.tagio.refresh():
                return True
            self.metrics.last_cycle_end = time.monotonic()  # alive, only waiting
            self.supervisor.send_idle()
            delay = max(self.tagio.seconds_to_next_attempt(), 0.05)
            try:
                await asyncio.wait_for(self.stop_requested.wait(), timeout=delay)
            except TimeoutError:
                pass
        return False

    async def take_over(self) -> None:
        """Warm restart: start from what the plant does now, with the saved state when it is recent."""
        cfg, core = self.config, self.core
        view = PlantView.from_tags(self.tagio, [s.name for s in self.plant_config.pipeline.stations])
        commands = await self.tagio.read_commands() or {}
        heartbeat = int(cast(float, commands.get("heartbeat", 0)) or 0)
        t0 = view.plant_time_s if cfg.cycle.lockstep else 0.0
        # load_state validates the whole file (a bad one is logged, moved aside and ignored), so every value
        # used below is of the right type, finite and within the plant's limits.
        state, why = (load_state(cfg.state.path, cfg.state.max_age_s, core.operating_name, self.plant_config)
                      if cfg.state.enabled else (None, "state disabled"))
        events: list[Event] = []
        restored = False
        mode = Mode.STOPPED
        if any(view.running):
            saved_mode = state.mode if state is not None else None
            if saved_mode in (Mode.AUTO, Mode.MANUAL, Mode.FALLBACK):
                mode = saved_mode
            elif saved_mode in (Mode.STARTING, Mode.STOPPING):
                mode = Mode.FALLBACK
            else:
                mode = Mode.AUTO
            core.take_over(tuple(view.speeds), tuple(view.running), mode, t0)
            if mode == Mode.FALLBACK:
                core.modes.fallback_kind = (state.fallback_kind if state is not None else "") or "pid"
                core.modes.fallback_by_operator = state.fallback_by_operator if state is not None else False
        if state is not None:
            core.set_setpoint(state.setpoint_m3_s)
            if state.manual_speeds and mode == Mode.MANUAL:
                core.op.manual_speeds = tuple(state.manual_speeds)
            restored = restore_operating(core, state)
            if any(view.running) and state.mode == Mode.STOPPING:
                core.command("stop", t0, user="warm-restart")
        message = (f"take over at plant time {view.plant_time_s:.1f} s in {mode}: speeds "
                   f"{', '.join(f'{v:.4f}' for v in view.speeds)}, running {list(view.running)}; {why}"
                   f"{'; estimator/identifier state restored' if restored else ''}")
        log.info(message)
        events.append(Event("service", message, t0, data={
            "mode": str(mode), "speeds": list(view.speeds), "running": list(view.running), "state": why,
            "restored": restored, "heartbeat": heartbeat}))
        script = OperatorScript(self.scenario, view.plant_time_s if cfg.cycle.lockstep else 0.0,
                                [s.name for s in self.plant_config.pipeline.stations]) if self.scenario else None
        self.cycle = ControlCycle(core, self.handle, self.tagio, cfg, self.metrics, self.historian, script,
                                  self.supervisor, heartbeat=heartbeat)
        self.cycle._resync = False  # the take-over just set the core from the plant
        self.cycle._link_was_up = True
        for e in events:
            self.cycle.add_event(e)
        self.desk.ready = True  # operator commands are taken from now on

    def _finished(self) -> bool:
        cfg = self.config
        assert self.cycle is not None
        if cfg.cycle.max_cycles is not None and self.cycle.cycle >= cfg.cycle.max_cycles:
            return True
        script = self.cycle.script
        return script is not None and self._script_time() >= script.done_at_s - 1e-9

    def _script_time(self) -> float:
        assert self.cycle is not None
        if self.config.cycle.lockstep:
            v = self.tagio.value("sim_time_s")
            return float(v) if v is not None else -1.0
        return self.cycle._t_last or 0.0

    async def run_cycles(self) -> None:
        assert self.cycle is not None
        cfg = self.config
        if cfg.cycle.lockstep:
            while not self.stop_requested.is_set():
                outcome = await self.cycle.run_once(0.0)
                if self._finished():
                    break
                if not outcome.link_up:
                    delay = max(self.tagio.seconds_to_next_attempt(), 0.05)
                    try:
                        await asyncio.wait_for(self.stop_requested.wait(), timeout=delay)
                    except TimeoutError:
                        pass
            return
        ticker = DeadlineTicker(cfg.cycle.period_s)
        while not self.stop_requested.is_set():
            lag, overrun = await ticker.wait()
            if self.stop_requested.is_set():
                break
            outcome = await self.cycle.run_once(ticker.scheduled_s, lag, overrun)
            if self._finished():
                break

    async def close(self) -> None:
        cfg = self.config
        if self.cycle is not None and cfg.state.enabled and self.cycle.cycle > 0:
            try:
                save_state(cfg.state.path, capture_state(self.core, self.cycle._t_last or 0.0, self.cycle.heartbeat))
            except Exception as exc:  # disk full, directory gone: the restart is then cold or from an older state
                log.error("could not save the warm-restart state to %s at shutdown: %s", cfg.state.path,
                          exc.strerror if isinstance(exc, OSError) and exc.strerror else exc)
        try:
            await self.supervisor.stop()
        except Exception:
            log.exception("dispatch process stop failed")
        if self.cycle is not None:
            await self.cycle.close()
        await self.tagio.close()
        if self.historian is not None:
            await self.historian.close()
        self._unsubscribe_audit()

    async def serve(self) -> int:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, self.stop_requested.set)
        try:
            info = await self.start()
        except (OSError, HistorianFileError) as exc:  # one line, no traceback; nothing was controlled yet
            print(f"controller: cannot start: {exc}", file=sys.stderr, flush=True)
            await self.close()
            return 2
        print(json.dumps(info), flush=True)
        try:
            if await self.wait_for_plant():
                # The operators' server is built while the service waits for the plant; the first cycle waits
                # for it (bounded, at start only) so it is there from the first cycle, as it always was.
                await self.supervisor.wait_server(self.config.dispatch.start_timeout_s)
                await self.take_over()
                await self.run_cycles()
        finally:
            await self.close()
        cycles = self.cycle.cycle if self.cycle else 0
        print(json.dumps({"event": "stopped", "cycles": cycles, "overruns": self.metrics.overruns,
                          "mode": self.metrics.mode}), flush=True)
        return 0


# ---------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``oilpipe controller``; each overrides one key of the service config."""
    parser.add_argument("--config", default=None, help="service config TOML (default config/service.toml)")
    parser.add_argument("--io", choices=("modbus", "opcua"), default=None, help="protocol to the plant")
    parser.add_argument("--host", default=None, help="plant Modbus host (plant.host)")
    parser.add_argument("--port", type=int, default=None, help="plant Modbus port (plant.port)")
    parser.add_argument("--opcua-endpoint", default=None, help="plant OPC UA endpoint (plant.opcua_endpoint)")
    parser.add_argument("--plant-tls-cert", default=None, metavar="FILE",
                        help="Modbus/TCP Security: client certificate (plant.tls.cert)")
    parser.add_argument("--plant-tls-key", default=None, metavar="FILE", help="its private key (plant.tls.key)")
    parser.add_argument("--plant-tls-ca", default=None, metavar="FILE",
                        help="CA of the plant's certificate (plant.tls.ca)")
    parser.add_argument("--plant-tls-server-name", default=None, metavar="NAME",
                        help="name the plant's certificate must carry (plant.tls.server_name; default plant.host)")
    parser.add_argument("--lockstep", action="store_true", default=None,
                        help="drive the plant's lockstep step handshake (cycle.lockstep)")
    parser.add_argument("--time-scale", type=float, default=None, help="model seconds per wall second")
    parser.add_argument("--scenario", default=None, help="apply a scenario's operator side (control.scenario)")
    parser.add_argument("--controller", choices=("mpc", "pid"), default=None,
                        help="operating controller (control.operating_controller)")
    parser.add_argument("--plant-config", default=None, help="plant TOML (control.plant_config)")
    parser.add_argument("--controller-config", default=None, help="controller TOML (control.controller_config)")
    parser.add_argument("--historian", default=None, help="historian SQLite file (historian.path)")
    parser.add_argument("--state", default=None, help="warm-restart state file (state.path)")
    parser.add_argument("--metrics-port", type=int, default=None, help="metrics/health port, 0: any free")
    parser.add_argument("--max-cycles", type=int, default=None, help="stop after this many cycles")
    parser.add_argument("--log-format", choices=("json", "text"), default=None)
    parser.add_argument("--log-level", choices=("DEBUG", "INFO", "WARNING", "ERROR"), default=None)


def _config_from_args(args: argparse.Namespace) -> ServiceConfig:
    path = args.config
    if path is None:
        from oilline.config import default_config_dir

        candidate = default_config_dir() / "service.toml"
        path = candidate if candidate.exists() else None
    overrides = {
        "io": args.io,
        "plant.host": args.host,
        "plant.port": args.port,
        "plant.opcua_endpoint": args.opcua_endpoint,
        "plant.tls.cert": args.plant_tls_cert,
        "plant.tls.key": args.plant_tls_key,
        "plant.tls.ca": args.plant_tls_ca,
        "plant.tls.server_name": args.plant_tls_server_name,
        "cycle.lockstep": args.lockstep,
        "cycle.time_scale": args.time_scale,
        "cycle.max_cycles": args.max_cycles,
        "control.scenario": args.scenario,
        "control.operating_controller": args.controller,
        "control.plant_config": args.plant_config,
        "control.controller_config": args.controller_config,
        "historian.path": args.historian,
        "state.path": args.state,
        "telemetry.port": args.metrics_port,
        "telemetry.log_format": args.log_format,
        "telemetry.log_level": args.log_level,
    }
    return load_service_config(Path(path) if path else None, overrides)


def run(args: argparse.Namespace) -> int:
    config = _config_from_args(args)  # ConfigError goes to the caller, which prints it (exit 2)
    configure_logging(config.telemetry.log_format, config.telemetry.log_level)

    async def _main() -> int:
        service = ControllerService(config)
        return await service.serve()

    return asyncio.run(_main())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="oilpipe controller", description=__doc__.splitlines()[0])
    add_arguments(parser)
    try:
        return run(parser.parse_args(argv))
    except ConfigError as exc:
        print(f"controller: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
