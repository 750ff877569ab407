"""Tuning of everything in the controller: PID, start-up/stop, load split, modes, validation, MPC.

Loaded from ``config/controller.toml`` (all keys optional; defaults are the
study's values where it gives them).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from controller.mpc.settings import AdaptiveMpcSettings
from oilline.config import Frozen, default_config_dir, load_toml_model

__all__ = [
    "PidSettings",
    "StartupSettings",
    "SplitSettings",
    "ModeSettings",
    "ValidationSettings",
    "RedundancySettings",
    "SafetySettings",
    "LineupSettings",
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
    settle_samples: int = Field(
        10, ge=0, le=10000,
        description="a PID that takes command without having followed the flow (a take-over, a warm restart) "
                    "averages this many samples of the meter before it moves the pumps; it holds the applied "
                    "speeds meanwhile [samples]",
    )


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
    rule: Literal["centre", "upstream", "downstream", "energy"] = Field(
        "centre", description="how the running stations share the rise: the centre of the feasible set, the most "
                              "on the upstream or the downstream stations, or the least electric power "
                              "(oilline.hydraulics.split)",
    )
    suction_margin_bar: float = Field(0.5, ge=0.0, le=20.0, description="margin above the NPS-2 suction limit [bar]")


class ModeSettings(Frozen):
    auto_return_healthy_cycles: int | None = Field(
        30, ge=1, le=100000, description="back to Auto after this many healthy cycles (measurements healthy and the "
        "MPC's estimator without a fault); None: operator only"
    )
    bad_flow_cycles_to_fallback: int = Field(1, ge=1, le=1000)
    bad_pressure_cycles_to_fallback: int = Field(3, ge=1, le=1000)


class RedundancySettings(Frozen):
    """Analytical redundancy: every flow and pressure transmitter checked against the others.

    See ``controller.redundancy``. The sigmas are the instruments' datasheet
    values (the detector adapts them online within the noise-scale bounds).
    """

    enabled: bool = Field(True, description="cross-check the transmitters; False: the plain validator only")
    flow_meter_sigma_m3_s: float = Field(0.005, gt=0.0, le=1.0, description="flow-meter noise, 1 sigma [m^3/s]")
    pressure_sigma_bar: float = Field(0.02, gt=0.0, le=10.0, description="pressure-transmitter noise [bar]")
    pressure_model_sigma_bar: float = Field(
        0.0, ge=0.0, le=10.0, description="model error added to every pressure row (pump curves, profile) [bar]"
    )
    flow_model_sigma_m3_s: float = Field(
        0.0, ge=0.0, le=1.0, description="model error added to every flow row (line pack between meters) [m^3/s]"
    )
    gradient_continuity_sigma_bar_km: float = Field(
        1e-4, gt=0.0, le=10.0,
        description="how far the pressure gradients of neighbouring segments may differ (rigid column: 0) [bar/km]",
    )
    inlet_prior_sigma_bar: float = Field(1.0, gt=0.0, le=100.0, description="prior on the supply pressure [bar]")
    tank_prior_sigma_bar: float = Field(
        1.0, gt=0.0, le=100.0, description="prior on the line's pressure at the tank farm (its back pressure) [bar]"
    )
    flow_determinate_sigma_m3_s: float = Field(
        0.02, gt=0.0, le=1.0, description="the fit must know the flow this well to judge the transmitters [m^3/s]"
    )
    accept_z_max: float = Field(
        6.0, gt=0.0, le=1000.0,
        description="a persistent jump is a new level only if the others predict it within this many sigma",
    )
    cusum_k: float = Field(0.5, ge=0.0, le=10.0, description="CUSUM allowance on the normalised residual [sigma]")
    cusum_h: float = Field(16.0, gt=0.0, le=1000.0, description="CUSUM decision threshold [sigma]")
    z_clip: float = Field(4.0, gt=0.5, le=100.0, description="residuals are clipped here before the CUSUM [sigma]")
    isolability_max_correlation: float = Field(
        0.98, gt=0.0, lt=1.0, description="two residual signatures this alike cannot be told apart"
    )
    readmit_z_max: float = Field(
        3.0, gt=0.0, le=100.0,
        description="re-admission: mean prediction residual within this / sqrt(readmit_cycles) [sigma]",
    )
    readmit_cycles: int = Field(30, ge=2, le=100000, description="... over this many cycles in a row")
    warmup_cycles: int = Field(30, ge=1, le=100000, description="cycles of residuals before a transmitter is judged")
    noise_adapt: bool = Field(True, description="estimate each transmitter's noise online")
    noise_window_cycles: int = Field(900, ge=10, le=10_000_000, description="time constant of the noise estimate")
    noise_scale_min: float = Field(0.5, gt=0.0, le=1.0, description="lowest estimated / datasheet noise [-]")
    noise_scale_max: float = Field(3.0, ge=1.0, le=100.0, description="highest estimated / datasheet noise [-]")
    slack_margin_bar: float = Field(
        0.3, ge=0.0, le=10.0, description="a pressure this close to atmospheric marks a slack section [bar]"
    )
    steady_window_s: float = Field(
        0.0, ge=0.0, le=86400.0,
        description="judge the transmitters only when no speed moved more than steady_speed_band and no "
                    "station started or stopped for this long (a line whose pressure waves matter: about two "
                    "acoustic travel times 2 L / c); 0: every cycle (the rigid column holds) [s]",
    )
    steady_speed_band: float = Field(0.01, ge=0.0, le=2.0, description="see steady_window_s [-]")
    flowing_min_m3_s: float = Field(
        0.02, ge=0.0, le=10.0,
        description="judge the transmitters only while the line flows at least this much: at rest the check "
                    "valves hold the column, and a station's discharge is not its suction plus its pump's rise "
                    "[m^3/s]",
    )
    steady_flow_band_m3_s: float = Field(
        0.01, ge=0.0, le=10.0, description="... nor the reconciled flow more than this (a disturbance) [m^3/s]"
    )


class ValidationSettings(Frozen):
    frozen_cycles: int = Field(5, ge=2, le=10000, description="identical readings in a row = frozen sensor")
    flow_max_step_m3_s: float = Field(0.05, gt=0.0, le=10.0, description="largest credible change per cycle")
    pressure_max_step_bar: float = Field(3.0, gt=0.0, le=100.0, description="largest credible change per cycle")
    redundancy: RedundancySettings = RedundancySettings()


class LineupSettings(Frozen):
    """Which stations run (``controller.lineup_plan``): re-plans after a station stops, changes on demand."""

    mode: Literal["advise", "auto"] = Field(
        "advise",
        description="a setpoint outside the running line-up's range: advise the line-up that holds it "
                    "(status and a dispatch method) or change to it by a planned sequence",
    )
    replan_on_stop: bool = Field(
        True, description="a station that trips or is stopped: go on with the others when they can hold the "
                          "limits, instead of stopping the line",
    )
    change_duration_s: float = Field(
        120.0, gt=0.0, le=7200.0,
        description="a station takes its share over this, the flow moving to the setpoint; stations that only "
                    "stop hand theirs over in the share of it their rise is of a whole station's, at least half [s]",
    )
    outside_cycles: int = Field(
        5, ge=1, le=100000, description="the setpoint outside the running line-up's range this long first [cycles]"
    )
    tolerance_m3_s: float = Field(0.002, ge=0.0, le=1.0, description="... by more than this [m^3/s]")
    dwell_s: float = Field(
        600.0, ge=0.0, le=86400.0,
        description="after a change, or after the controller in command took command, a setpoint it cannot "
                    "reach inside the range starts no new change for this long (one outside the range does) [s]",
    )
    pressure_margin_bar: float = Field(
        0.3, ge=0.0, le=50.0, description="margin below P_max and dP max in a line-up's feasible range [bar]"
    )


class SafetySettings(Frozen):
    """The last word before the pumps (``controller.safety_layer``): margins and the prediction horizon."""

    pressure_max_margin_bar: float = Field(
        0.25, ge=0.0, le=50.0, description="kept below P_max along the line and at every discharge [bar]"
    )
    station_dp_margin_bar: float = Field(0.25, ge=0.0, le=50.0, description="kept below each station's dP max [bar]")
    suction_margin_bar: float = Field(
        0.4, ge=0.0, le=50.0, description="kept above each station's suction minimum (its PLC trips at the limit) [bar]"
    )
    line_pressure_margin_bar: float = Field(0.1, ge=0.0, le=50.0, description="kept above P_min along the route [bar]")
    degraded_margin_bar: float = Field(
        1.0, ge=0.0, le=50.0,
        description="added to every pressure margin while the line state rests on the model, not the transmitters [bar]",
    )
    prediction_horizon_s: float = Field(
        30.0, ge=0.0, le=3600.0, description="a command must hold every limit now and over this horizon [s]"
    )
    pressure_surge_deadband_bar: float = Field(
        0.1, ge=0.0, le=100.0,
        description="a discharge's change in one cycle beyond what the last command explains, less this, takes "
                    "its share of the pressure-rate limit (a trip elsewhere on the line: no speed may add to "
                    "its surge) [bar]",
    )
    pressure_rate_share: float = Field(
        0.9, gt=0.0, le=1.0,
        description="share of the pressure-rate limit a speed step may use when the layer moves the command "
                    "(the range clamp shapes every step to 0.8 of it first; the rest is the model's error) [-]",
    )
    flow_exponent: float = Field(
        1.8, ge=1.0, le=2.0, description="friction ~ Q^m for the flow's response (turbulent: about 1.8) [-]"
    )
    acceleration_filter_s: float = Field(
        10.0, gt=0.0, le=600.0, description="low-pass of the measured flow acceleration [s]"
    )


class ControllerSettings(Frozen):
    operating_controller: Literal["mpc", "pid"] = "mpc"
    pid: PidSettings = PidSettings()
    startup: StartupSettings = StartupSettings()
    split: SplitSettings = SplitSettings()
    modes: ModeSettings = ModeSettings()
    validation: ValidationSettings = ValidationSettings()
    safety: SafetySettings = SafetySettings()
    lineup: LineupSettings = LineupSettings()
    adaptive: AdaptiveMpcSettings = AdaptiveMpcSettings()


def load_controller_settings(path: Path | str | None = None) -> ControllerSettings:
    if path is None:
        candidate = default_config_dir() / "controller.toml"
        if not candidate.exists():
            return ControllerSettings()
        path = candidate
    return load_toml_model(ControllerSettings, path)
