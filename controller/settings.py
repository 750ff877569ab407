"""Tuning of everything in the controller: PID, start-up/stop, load split, modes, validation, MPC.

Loaded from ``config/controller.toml`` (all keys optional; defaults are the
study's values where it gives them).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from controller.mpc.settings import AdaptiveMpcSettings
from oilpipe.config import Frozen, default_config_dir, load_toml_model

__all__ = [
    "PidSettings",
    "StartupSettings",
    "SplitSettings",
    "ModeSettings",
    "ValidationSettings",
    "ControllerSettings",
    "load_controller_settings",
]


class PidSettings(Frozen):
    """PI(D) on flow, tuned by SIMC on the model's first-order approximation at the operating point.

    ``kc`` / ``ti_s`` left empty are computed by the SIMC rule from the
    exact linearisation: Kc = tau / (K (tau_c + theta)), Ti = min(tau, 4 (tau_c + theta)).
    The closed-loop time constant tau_c defaults to the plant's own tau
    (lambda tuning with lambda = tau, the usual choice for a flow loop whose
    meter is noisy: a faster loop only feeds the noise to the pumps).
    """

    closed_loop_time_constant_s: float | None = Field(
        None, gt=0.0, le=3600.0, description="SIMC tau_c [s]; None: the plant time constant"
    )
    dead_time_s: float = Field(2.0, ge=0.0, le=600.0, description="effective delay theta: hold + drive [s]")
    kc: float | None = Field(None, gt=0.0, le=1000.0, description="proportional gain [-], None: SIMC")
    ti_s: float | None = Field(None, gt=0.0, le=36000.0, description="integral time [s], None: SIMC")
    td_s: float = Field(0.0, ge=0.0, le=600.0, description="derivative time [s]")
    derivative_filter_s: float = Field(4.0, gt=0.0, le=600.0, description="measurement filter for D [s]")
    tracking_time_s: float | None = Field(None, gt=0.0, le=36000.0, description="anti-windup Tt [s], None: Ti")


class StartupSettings(Frozen):
    """Pressurisation from rest and controlled stop."""

    handover_flow_fraction: float = Field(
        0.97, gt=0.1, le=1.0, description="NPS-1 alone brings the flow to this fraction of the setpoint"
    )
    nps1_alone_share: float = Field(0.6, gt=0.05, lt=0.95, description="share of start-up time for NPS-1 alone")
    nps2_engage_share: float = Field(0.2, gt=0.01, lt=0.9, description="share for bringing NPS-2 in")
    settle_share: float = Field(0.1, ge=0.0, lt=0.5, description="share kept at the operating point before handover")
    stop_duration_s: float = Field(1200.0, gt=0.0, le=36000.0, description="controlled stop from operation [s]")
    stopped_flow_m3_s: float = Field(0.005, gt=0.0, le=0.5, description="flow below which the line counts as stopped")


class SplitSettings(Frozen):
    rule: Literal["centre", "upstream", "downstream"] = "centre"
    suction_margin_bar: float = Field(0.5, ge=0.0, le=20.0, description="margin above the NPS-2 suction limit [bar]")


class ModeSettings(Frozen):
    auto_return_healthy_cycles: int | None = Field(
        30, ge=1, le=100000, description="back to Auto after this many healthy cycles; None: operator only"
    )
    bad_flow_cycles_to_fallback: int = Field(1, ge=1, le=1000)
    bad_pressure_cycles_to_fallback: int = Field(3, ge=1, le=1000)


class ValidationSettings(Frozen):
    frozen_cycles: int = Field(5, ge=2, le=10000, description="identical readings in a row = frozen sensor")
    flow_max_step_m3_s: float = Field(0.05, gt=0.0, le=10.0, description="largest credible change per cycle")
    pressure_max_step_bar: float = Field(3.0, gt=0.0, le=100.0, description="largest credible change per cycle")


class ControllerSettings(Frozen):
    operating_controller: Literal["mpc", "pid"] = "mpc"
    pid: PidSettings = PidSettings()
    startup: StartupSettings = StartupSettings()
    split: SplitSettings = SplitSettings()
    modes: ModeSettings = ModeSettings()
    validation: ValidationSettings = ValidationSettings()
    adaptive: AdaptiveMpcSettings = AdaptiveMpcSettings()


def load_controller_settings(path: Path | str | None = None) -> ControllerSettings:
    if path is None:
        candidate = default_config_dir() / "controller.toml"
        if not candidate.exists():
            return ControllerSettings()
        path = candidate
    return load_toml_model(ControllerSettings, path)
