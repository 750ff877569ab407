"""Configuration of the controller service (``config/service.toml``), validated at load time.

Frozen pydantic models with ``extra="forbid"``: a misspelt key is an error
that names the field, the value and the allowed range
(:class:`oilline.config.ConfigError`). Paths are taken relative to the
working directory. Command-line options override single keys before
validation (:func:`load_service_config`), so an override is checked exactly
like the file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationInfo, field_validator, model_validator

from oilline.config import ConfigError, Frozen, read_toml, validate_model

__all__ = [
    "PlantTlsConfig",
    "PlantLinkConfig",
    "CycleConfig",
    "ControlConfig",
    "HistorianConfig",
    "StateConfig",
    "TelemetryConfig",
    "DispatchConfig",
    "ServiceConfig",
    "load_service_config",
]


class PlantTlsConfig(Frozen):
    """Modbus/TCP Security to the plant: TLS >= 1.2, the plant's certificate verified, a client certificate shown.

    The three files are PEM; they must exist when the config is loaded (paths
    relative to the working directory). The key must not be encrypted.
    """

    cert: Path = Field(description="this controller's client certificate, presented to the plant")
    key: Path = Field(description="its private key (unencrypted PEM; readable by the service only)")
    ca: Path = Field(description="CA certificate(s) the plant's certificate must be signed by")
    server_name: str | None = Field(
        None, min_length=1,
        description="the name the plant's certificate must carry (DNS name or IP address SAN); None: plant.host",
    )

    @field_validator("cert", "key", "ca")
    @classmethod
    def _exists(cls, path: Path, info: ValidationInfo) -> Path:
        if not path.is_file():
            raise ValueError(f"{info.field_name} file {str(path)!r} does not exist (or is not a file)")
        return path


class PlantLinkConfig(Frozen):
    """How the service reaches the station PLCs."""

    host: str = Field("127.0.0.1", min_length=1, description="Modbus TCP host of the plant")
    port: int = Field(5020, ge=1, le=65535, description="Modbus TCP port of the plant")
    unit_id: int | None = Field(None, ge=0, le=255, description="Modbus unit id; None: the tag table's")
    opcua_endpoint: str | None = Field(
        None, pattern=r"^opc\.tcp://", description="OPC UA endpoint of the plant; None: the tag table's"
    )
    timeout_s: float = Field(
        0.25, gt=0.0, le=5.0, description="per request; pymodbus' default (3 s x 4 tries) outlasts a cycle [s]"
    )
    retries: int = Field(1, ge=0, le=3, description="retries per request after a timeout")
    reconnect_min_s: float = Field(0.5, gt=0.0, le=60.0, description="first reconnect delay [s]")
    reconnect_max_s: float = Field(8.0, gt=0.0, le=600.0, description="cap of the doubling reconnect delay [s]")
    step_timeout_s: float = Field(5.0, gt=0.0, le=120.0, description="lockstep: longest wait for a plant step [s]")
    stale_after_s: float = Field(
        5.0, gt=0.0, le=600.0, description="a cached value older than this is stale, never used [s]"
    )
    reclaim_remote: bool = Field(
        True, description="request remote mode again after the stations' watchdog took them to local"
    )
    tls: PlantTlsConfig | None = Field(
        None, description="Modbus/TCP Security (TLS with client certificates; Modbus only); None: plain Modbus TCP"
    )

    @model_validator(mode="after")
    def _backoff(self) -> PlantLinkConfig:
        if self.reconnect_min_s > self.reconnect_max_s:
            raise ValueError(
                f"reconnect_min_s ({self.reconnect_min_s}) must not exceed reconnect_max_s ({self.reconnect_max_s})"
            )
        return self


class CycleConfig(Frozen):
    """The soft-PLC cycle: period, lockstep, and the time budget of each stage."""

    cycle_s: float = Field(2.0, gt=0.0, le=60.0, description="control period (model time) [s]")
    time_scale: float = Field(
        1.0, gt=0.0, le=1000.0, description="real time: model seconds per wall second (the plant's --time-scale)"
    )
    lockstep: bool = Field(False, description="drive the plant's step handshake instead of a wall-clock tick")
    read_budget_s: float = Field(0.3, gt=0.0, le=60.0, description="read stage budget [s]")
    compute_budget_s: float = Field(
        0.8, gt=0.0, le=60.0, description="hard limit of validate..clamp; over it the cycle is unhealthy [s]"
    )
    write_budget_s: float = Field(0.3, gt=0.0, le=60.0, description="write stage budget [s]")
    publish_budget_s: float = Field(0.1, gt=0.0, le=60.0, description="publish stage budget [s]")
    record_budget_s: float = Field(0.2, gt=0.0, le=60.0, description="record stage budget [s]")
    max_cycles: int | None = Field(None, ge=1, description="stop after this many cycles (tests, benchmarks)")

    @property
    def period_s(self) -> float:
        """Wall-clock period of the real-time tick. [s]"""
        return self.cycle_s / self.time_scale

    @model_validator(mode="after")
    def _budget(self) -> CycleConfig:
        total = self.read_budget_s + self.compute_budget_s + self.write_budget_s
        if not self.lockstep and total >= self.period_s:
            raise ValueError(
                f"read + compute + write budgets ({total:g} s) must be shorter than the wall period "
                f"cycle_s / time_scale = {self.period_s:g} s"
            )
        return self


class ControlConfig(Frozen):
    """What the service controls with: configs of plant, controller and tags, and the operator side."""

    plant_config: Path | None = Field(None, description="plant TOML; None: config/pipeline.toml")
    controller_config: Path | None = Field(None, description="controller TOML; None: config/controller.toml")
    tags: Path | None = Field(None, description="tag table; None: config/tags.toml")
    operating_controller: Literal["mpc", "pid"] | None = Field(
        None, description="what runs in Auto; None: the controller config's choice"
    )
    setpoint_m3_s: float = Field(0.55, gt=0.0, le=10.0, description="initial flow setpoint [m3/s]")
    startup_s: float = Field(1800.0, gt=0.0, le=86400.0, description="pressurisation ramp duration [s]")
    scenario: str | None = Field(
        None, description="apply a scenario's operator side (start, setpoints, mode events); name or file"
    )
    setpoint_rate_m3_s_per_min: float = Field(
        0.05, gt=0.0, le=10.0, description="operator setpoint changes are approached at this rate"
    )


class HistorianConfig(Frozen):
    enabled: bool = True
    path: Path = Field(Path("var/historian.sqlite"), description="SQLite file (WAL mode)")
    synchronous: Literal["normal", "full"] = Field(
        "normal", description="normal: survives a killed process; full: also a power loss (slower)"
    )
    on_bad_file: Literal["fail", "move_aside"] = Field(
        "fail",
        description="a file at start that is not a usable historian (not SQLite, corrupt, a directory): "
        "fail: one error line and exit code 2; move_aside: rename it (and its -wal/-shm) to .bad, start a new one",
    )
    backlog_rows: int = Field(
        1800, ge=1, le=86400,
        description="cycle rows kept in memory while the file cannot be written (1800 = 1 h at 2 s); "
        "beyond it the oldest are dropped and recorded as a gap",
    )
    quick_check_max_s: float = Field(
        5.0, ge=0.0, le=3600.0,
        description="longest PRAGMA quick_check at start (0: none); past it only SQLite's own open checks "
        "(a truncated file) and the schema check are made [s]",
    )


class StateConfig(Frozen):
    """Warm-restart state."""

    enabled: bool = True
    path: Path = Field(Path("var/controller-state.json"), description="JSON file, replaced atomically")
    max_age_s: float = Field(120.0, gt=0.0, le=86400.0, description="older state is not restored [wall s]")
    every_cycles: int = Field(1, ge=1, le=100000, description="save every this many cycles")


class TelemetryConfig(Frozen):
    host: str = Field("127.0.0.1", min_length=1, description="address of the metrics/health endpoint")
    port: int | None = Field(9108, ge=0, le=65535, description="0: any free port; None: no endpoint")
    log_format: Literal["json", "text"] = "json"
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    live_after_cycles: float = Field(
        5.0, gt=1.0, le=1000.0, description="/healthz fails when no cycle ended for this many periods"
    )
    max_connections: int = Field(32, ge=1, le=10000, description="HTTP connections at once; one more gets 503")
    max_request_bytes: int = Field(
        8192, ge=512, le=1 << 20, description="request line and headers together; more gets 431 [bytes]"
    )
    request_timeout_s: float = Field(5.0, gt=0.0, le=300.0, description="the whole request must arrive within [s]")


class DispatchConfig(Frozen):
    """The operators' OPC UA server (``controller.service.dispatch.server``) and the telemetry HTTP server.

    Both run in the dispatch process, which the service starts, watches and
    restarts; the cycle runs in the service's own process and never waits for it.
    """

    enabled: bool = False
    config: Path | None = Field(None, description="the dispatch server's TOML; None: config/dispatch.toml")
    endpoint: str | None = Field(
        None, pattern=r"^opc\.tcp://", description="override of the dispatch config's endpoint"
    )
    start_timeout_s: float = Field(
        30.0, gt=0.0, le=600.0, description="longest wait at start for the dispatch process's telemetry port [s]"
    )
    hang_timeout_s: float = Field(
        10.0, gt=1.0, le=600.0, description="a dispatch process silent this long is killed and restarted [s]"
    )
    build_timeout_s: float = Field(
        120.0, gt=1.0, le=3600.0,
        description="before its OPC UA server is up (the address space is being built), a dispatch process "
                    "silent this long is killed and restarted [s]",
    )
    restart_min_s: float = Field(0.5, gt=0.0, le=60.0, description="first restart delay; doubles each time [s]")
    restart_max_s: float = Field(30.0, gt=0.0, le=3600.0, description="cap of the restart delay [s]")
    stable_after_s: float = Field(
        60.0, gt=0.0, le=86400.0, description="a dispatch process up this long resets the restart delay [s]"
    )
    nice: int = Field(5, ge=0, le=19, description="the dispatch process's CPU priority below the cycle's (nice)")

    @model_validator(mode="after")
    def _restart(self) -> DispatchConfig:
        if self.restart_min_s > self.restart_max_s:
            raise ValueError(f"restart_min_s ({self.restart_min_s}) must not exceed restart_max_s ({self.restart_max_s})")
        return self


class ServiceConfig(Frozen):
    io: Literal["modbus", "opcua"] = Field("modbus", description="protocol to the station PLCs")
    plant: PlantLinkConfig = PlantLinkConfig()
    cycle: CycleConfig = CycleConfig()
    control: ControlConfig = ControlConfig()
    historian: HistorianConfig = HistorianConfig()
    state: StateConfig = StateConfig()
    telemetry: TelemetryConfig = TelemetryConfig()
    dispatch: DispatchConfig = DispatchConfig()

    @model_validator(mode="after")
    def _link_fits_the_cycle(self) -> ServiceConfig:
        worst = 2 * self.plant.timeout_s * (self.plant.retries + 1) + self.cycle.compute_budget_s
        if not self.cycle.lockstep and worst >= self.cycle.period_s:
            raise ValueError(
                f"a read and a write that time out (2 x plant.timeout_s x (plant.retries + 1)) plus "
                f"cycle.compute_budget_s = {worst:g} s must fit in the wall period {self.cycle.period_s:g} s"
            )
        return self


def _set_dotted(data: dict[str, Any], key: str, value: Any) -> None:
    *path, leaf = key.split(".")
    node = data
    for p in path:
        child = node.setdefault(p, {})
        if not isinstance(child, dict):
            raise ConfigError(f"override {key}: {p} is not a table")
        node = child
    node[leaf] = value


def load_service_config(path: Path | str | None = None, overrides: dict[str, Any] | None = None) -> ServiceConfig:
    """The service config from a TOML file (None: defaults), with dotted-key overrides.

    ``overrides={"cycle.lockstep": True, "plant.port": 5021}``; ``None``
    values are ignored. Raises :class:`ConfigError` naming the field.
    """
    data: dict[str, Any] = read_toml(Path(path)) if path is not None else {}
    for key, value in (overrides or {}).items():
        if value is not None:
            _set_dotted(data, key, value)
    return validate_model(ServiceConfig, data, str(path) if path is not None else "service config")
