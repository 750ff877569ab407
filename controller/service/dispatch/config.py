"""Configuration of the dispatch OPC UA server (``config/dispatch.toml``).

Every key is optional and validated at load time (frozen pydantic models,
``extra="forbid"``): a misspelt key is an error, not a silent default.
Relative paths are taken from the working directory of the service (the
container's ``/var/lib/oilpipe``), so ``pki/...`` and ``data/...`` land in
the volumes the deployment mounts there.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from oilline.config import Frozen, default_config_dir, load_toml_model

__all__ = [
    "SecurityConfig",
    "CommandConfig",
    "HistoryConfig",
    "AlarmConfig",
    "LimitsConfig",
    "DispatchConfig",
    "load_dispatch_config",
    "NAMESPACE_URI",
]

NAMESPACE_URI = "urn:oilpipe:controller"

PolicyName = Literal["Basic256Sha256", "Aes128Sha256RsaOaep", "Aes256Sha256RsaPss"]
ModeName = Literal["Sign", "SignAndEncrypt"]


class SecurityConfig(Frozen):
    """Endpoints, certificates, users. Nothing here opens the server by default."""

    policies: tuple[PolicyName, ...] = ("Basic256Sha256", "Aes128Sha256RsaOaep", "Aes256Sha256RsaPss")
    modes: tuple[ModeName, ...] = ("SignAndEncrypt", "Sign")
    allow_none_endpoint: bool = Field(
        False, description="offer an unsecured endpoint (local work only); sessions on None are refused otherwise"
    )
    anonymous_viewer: bool = Field(False, description="let anonymous sessions in with the viewer role (read only)")
    certificate: Path = Field(Path("pki/server_cert.der"), description="server certificate (DER); created if missing")
    private_key: Path = Field(Path("pki/server_key.pem"), description="server private key (PEM); created if missing")
    certificate_days: int = Field(730, ge=1, le=3650, description="validity of a created server certificate [d]")
    hostnames: tuple[str, ...] = Field((), description="extra DNS names / IPs for a created server certificate")
    trusted_dir: Path = Field(Path("pki/trusted"), description="trusted client certificates and CAs (DER or PEM)")
    crl_dir: Path = Field(Path("pki/crl"), description="certificate revocation lists")
    rejected_dir: Path | None = Field(
        Path("pki/rejected"), description="refused client certificates are copied here for review; None: not kept"
    )
    users_file: Path = Field(Path("pki/users.toml"), description="user names, roles and password hashes")
    max_failed_logins: int = Field(
        5, ge=1, le=1000, description="failed logins of one user name (known or not) before it is locked out"
    )
    lockout_s: float = Field(60.0, ge=0.0, le=86400.0, description="lockout after max_failed_logins failures [s]")
    max_failed_logins_per_address: int = Field(
        10, ge=1, le=100000, description="failed logins from one client address (any user names) before a lockout"
    )
    address_window_s: float = Field(60.0, gt=0.0, le=86400.0, description="window of those failures [s]")
    address_lockout_s: float = Field(60.0, ge=0.0, le=86400.0, description="lockout of such an address [s]")
    hash_workers: int = Field(2, ge=1, le=16, description="threads that check passwords (scrypt), off the loop")
    max_pending_logins: int = Field(
        8, ge=1, le=1000, description="sign-ins waiting for a password check; one more is refused at once"
    )

    @model_validator(mode="after")
    def _something_offered(self) -> SecurityConfig:
        if not (self.policies and self.modes) and not self.allow_none_endpoint:
            raise ValueError("no endpoint: give security policies and modes, or allow the None endpoint")
        return self


class CommandConfig(Frozen):
    """Limits on operator commands. The setpoint ramp itself is the handle's (the service's
    ``control.setpoint_rate_m3_s_per_min``); engineers may change it live (Tuning/SetpointRampRate)."""

    setpoint_min_interval_s: float = Field(
        2.0, ge=0.0, le=3600.0, description="least time between two accepted setpoint writes [s]"
    )
    ramp_rate_max_m3_s_per_min: float = Field(
        0.5, gt=0.0, le=10.0, description="highest ramp rate an engineer may set [m3/s per min]"
    )


class HistoryConfig(Frozen):
    enabled: bool = True
    database: Path = Field(Path("data/dispatch_history.sqlite"), description="SQLite file of the OPC UA history")
    retention_h: float = Field(168.0, gt=0.0, le=24 * 3650, description="values older than this are deleted [h]")
    prune_interval_s: float = Field(300.0, ge=1.0, le=86400.0, description="how often old values are deleted [s]")
    variables: tuple[str, ...] = Field(
        (
            "Flow",
            "FlowSetpoint",
            "FlowSetpointActive",
            "ControlState",
            "FlowEstimate",
            "DisturbanceEstimate",
            "Stations/NPS1/SpeedCommand",
            "Stations/NPS1/SuctionPressure",
            "Stations/NPS1/DischargePressure",
            "Stations/NPS2/SpeedCommand",
            "Stations/NPS2/SuctionPressure",
            "Stations/NPS2/DischargePressure",
        ),
        description="paths below Pipeline of the historized variables",
    )


class AlarmConfig(Frozen):
    pressure_margin_bar: float = Field(2.0, ge=0.0, le=50.0, description="'near' margin below the line maximum [bar]")
    dp_margin_bar: float = Field(1.0, ge=0.0, le=50.0, description="'near' margin below the station dp limit [bar]")
    suction_margin_bar: float = Field(0.25, ge=0.0, le=50.0, description="'near' margin above a suction minimum [bar]")
    flow_band_fraction: float = Field(0.05, gt=0.0, le=1.0, description="|flow - setpoint| band [-]")
    flow_band_delay_s: float = Field(120.0, ge=0.0, le=86400.0, description="out of band this long = alarm [s]")
    sensor_bad_delay_cycles: int = Field(3, ge=1, le=10000, description="bad this many cycles in a row = alarm")


class LimitsConfig(Frozen):
    """What one client, or all of them, may cost the dispatch process (docs/dispatch-opcua.md, Limits)."""

    max_connections: int = Field(100, ge=1, le=10000, description="TCP connections at once (signed in or not)")
    max_connections_per_address: int = Field(16, ge=1, le=10000, description="TCP connections from one address")
    max_sessions: int = Field(50, ge=1, le=10000, description="activated sessions at once")
    max_subscriptions: int = Field(200, ge=1, le=100000, description="subscriptions at once, all sessions")
    max_session_timeout_s: float = Field(600.0, ge=10.0, le=86400.0, description="ceiling of a session timeout [s]")
    max_message_bytes: int = Field(
        1 << 20, ge=65536, le=64 << 20, description="largest request message (all its chunks) [bytes]"
    )
    max_chunk_bytes: int = Field(65535, ge=8192, le=1 << 20, description="largest message chunk [bytes]")
    max_chunk_count: int = Field(32, ge=1, le=4096, description="most chunks of one request message")
    hello_timeout_s: float = Field(2.0, gt=0.0, le=60.0, description="a connection must say Hello within [s]")
    presignin_timeout_s: float = Field(
        10.0, gt=0.0, le=600.0, description="a connection must activate a session within [s]"
    )
    max_pending_messages: int = Field(32, ge=1, le=10000, description="messages waiting per connection")
    max_queued_bytes: int = Field(
        1 << 20, ge=65536, le=64 << 20, description="bytes waiting per connection before it is no longer read"
    )


class DispatchConfig(Frozen):
    """Whether the server runs at all is the service's ``[dispatch] enabled`` (``config/service.toml``)."""

    endpoint: str = Field(
        "opc.tcp://0.0.0.0:4840/oilpipe/controller", pattern=r"^opc\.tcp://[^/:]+:\d+(/.*)?$"
    )
    application_uri: str = Field("urn:oilpipe:controller:dispatch", min_length=1)
    server_name: str = "oilpipe controller (dispatch)"
    security: SecurityConfig = SecurityConfig()
    commands: CommandConfig = CommandConfig()
    history: HistoryConfig = HistoryConfig()
    alarms: AlarmConfig = AlarmConfig()
    limits: LimitsConfig = LimitsConfig()


def load_dispatch_config(path: Path | str | None = None) -> DispatchConfig:
    """Load ``dispatch.toml``; without a path, the one in the config directory if present."""
    if path is None:
        candidate = default_config_dir() / "dispatch.toml"
        if not candidate.exists():
            return DispatchConfig()
        path = candidate
    return load_toml_model(DispatchConfig, path)
