"""Tuning of the adaptive-predictive controller; defaults are the study's (sections 5.2-5.4).

Where the study gives a value it is the default (Q_f, R_f, lambda_f, the
excitation threshold, H_p, H_u, Q_w, R_w). Everything the study does not
give (the fault test, the covariance bounds, the soft-constraint penalties,
the back-off margins, the fallback ladder) is documented with its reason in
``docs/controller-design.md``.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from oilline.config import Frozen

__all__ = [
    "KalmanSettings",
    "RlsSettings",
    "MpcSettings",
    "LadderSettings",
    "WaveSettings",
    "AdaptiveMpcSettings",
]


class KalmanSettings(Frozen):
    """Kalman filter (22)-(25) on x = [dQ, d] and its innovation monitor.

    The study's Q_f = diag(1e-6, 1e-7) lets the disturbance state follow the
    meter noise: on ``paper`` it reacts in 18 s but feeds the noise to the
    pumps, and the operating-phase IAE (9.7 m^3) is above the tuned PI's
    (5.9 m^3). The defaults here, diag(1e-8, 3e-10), keep that noise away
    from the pumps, and a CUSUM test on the innovation re-opens the
    disturbance covariance when a real step arrives, so d_hat still takes a
    viscosity jump within about a minute; see docs/performance-mpc.md.
    """

    process_noise_flow: float = Field(1e-8, gt=0.0, le=1.0, description="Q_f[0,0] [(m^3/s)^2]; study 1e-6")
    process_noise_disturbance: float = Field(
        3e-10, gt=0.0, le=1.0, description="Q_f[1,1] [(m^3/s)^2]; study 1e-7"
    )
    measurement_noise: float = Field(2.5e-5, gt=0.0, le=1.0, description="R_f [(m^3/s)^2]")
    initial_flow_variance: float = Field(2.5e-5, gt=0.0, le=1.0, description="P0[0,0] [(m^3/s)^2]")
    initial_disturbance_variance: float = Field(1e-6, gt=0.0, le=1.0, description="P0[1,1] [(m^3/s)^2]")
    outlier_gate: float = Field(
        16.0, gt=1.0, le=1e6, description="one sample with NIS above this is not learned from (4 sigma) [-]"
    )
    nis_window: int = Field(20, ge=5, le=10000, description="cycles in the windowed NIS test [-]")
    nis_window_probability: float = Field(
        0.999999, gt=0.5, lt=1.0, description="chi-square quantile of the windowed NIS fault test [-]"
    )
    jump_cusum_drift: float = Field(
        0.5, ge=0.0, le=10.0, description="CUSUM allowance k on the normalised innovation [-]"
    )
    jump_cusum_threshold: float = Field(
        8.0, gt=0.0, le=1000.0, description="CUSUM alarm h: a lasting innovation bias = a disturbance step [-]"
    )
    jump_disturbance_variance: float = Field(
        1e-6, ge=0.0, le=1.0,
        description="on a CUSUM alarm P[d, d] is raised to at least this (0: off) [(m^3/s)^2]",
    )
    fault_reinit_cycles: int = Field(
        30, ge=1, le=100000, description="a fault this long re-initialises the filter from the meter [cycles]"
    )
    settle_updates: int = Field(
        10, ge=0, le=10000,
        description="a filter started from the meter (take-over, re-initialisation) averages this many samples "
                    "before the MPC moves the pumps; it holds the applied speeds meanwhile [updates]",
    )
    viscosity_plausible_factor: float = Field(
        4.0, gt=1.0, le=100.0, description="estimated viscosity outside nominal / f .. nominal * f = fault [-]"
    )
    noise_adaptation: bool = Field(
        True, description="estimate the measurement noise online from the innovations (covariance matching)"
    )
    noise_window_cycles: int = Field(
        300, ge=10, le=10_000_000, description="time constant of the noise estimate [cycles]"
    )
    noise_warmup_cycles: int = Field(
        60, ge=1, le=10_000_000, description="samples before the estimate replaces the nominal noise [cycles]"
    )
    noise_dead_band: float = Field(
        1.5, ge=1.0, le=100.0,
        description="the nominal variance is kept while the estimate is within nominal / b .. nominal * b; "
                    "beyond it the estimate, divided (or multiplied) by b, is used [-]",
    )
    noise_sigma_ratio_min: float = Field(0.33, gt=0.0, le=1.0, description="lowest sigma / nominal sigma [-]")
    noise_sigma_ratio_max: float = Field(3.0, ge=1.0, le=100.0, description="highest sigma / nominal sigma [-]")


class RlsSettings(Frozen):
    """RLS (28)-(29) on the dynamics parameter a."""

    forgetting: float = Field(0.995, gt=0.5, le=1.0, description="lambda_f [-]")
    excitation_threshold_m3_s: float = Field(4e-3, ge=0.0, le=1.0, description="update only if |dQ_hat| above [m^3/s]")
    excitation_sigmas: float = Field(
        2.5, ge=0.0, le=10.0,
        description="also require |dQ_hat| above this many posterior std of dQ_hat (noise is not excitation) [-]",
    )
    settle_cycles: int = Field(
        30, ge=0, le=100000,
        description="no learning this long after a frame change or a disturbance step (d_hat still moving) [cycles]",
    )
    validity_fraction: float = Field(
        0.03, gt=0.0, le=1.0, description="learn only within Q_lin * (1 +- this): the linear model's range [-]"
    )
    speed_validity: float = Field(
        0.05, gt=0.0, le=1.0, description="... and with every speed within n_lin +- this [-]"
    )
    initial_covariance: float = Field(10.0, gt=0.0, le=1e6, description="P0 of a [1/(m^3/s)^2]")
    covariance_min: float = Field(1.0, gt=0.0, le=1e6, description="trace floor (keeps it able to track) [1/(m^3/s)^2]")
    covariance_max: float = Field(1e3, gt=0.0, le=1e9, description="trace ceiling against wind-up [1/(m^3/s)^2]")
    time_constant_factor: float = Field(
        2.0, gt=1.0, le=100.0, description="plausible a: time constant within physics / f .. physics * f [-]"
    )
    max_step: float = Field(0.01, gt=0.0, le=1.0, description="largest credible change of a in one update [-]")

    @model_validator(mode="after")
    def _bounds(self) -> RlsSettings:
        if self.covariance_min >= self.covariance_max:
            raise ValueError("covariance_min must be below covariance_max")
        return self


class MpcSettings(Frozen):
    """Design model, cost (26), constraints (27) and the QP."""

    prediction_horizon: int = Field(10, ge=1, le=200, description="H_p [cycles]")
    control_horizon: int = Field(3, ge=1, le=50, description="H_u [cycles]")
    output_weight: float = Field(100.0, gt=0.0, description="Q_w [1/(m^3/s)^2]")
    move_weight: float = Field(50.0, gt=0.0, description="R_w per station [1/(speed)^2]")
    split_weight: float = Field(
        1e-3, ge=0.0, description="secondary term: squared distance of the rises from the target split [1/bar^2]"
    )
    target_split_weight: float = Field(
        1.0, gt=0.0, description="split term of the steady-state target [1/bar^2]"
    )
    target_flow_penalty: float = Field(
        1e4, gt=0.0, description="exact (L1) penalty on the steady flow error of the target [1/(m^3/s)]"
    )
    slack_penalty: float = Field(
        1e3, gt=0.0, description="exact (L1) penalty on a pressure limit's slack, dynamic QP [1/bar]"
    )
    target_slack_penalty: float = Field(1e5, gt=0.0, description="the same in the steady-state target [1/bar]")
    slack_quadratic: float = Field(
        1e-2, ge=0.0, description="small quadratic slack weight: keeps the Hessian definite (DAQP) [1/bar^2]"
    )
    solver: Literal["clarabel", "osqp", "daqp"] = Field(
        "daqp",
        description="QP backend: 'daqp' (dense active set, its workspace kept and warm-started from cycle to cycle), "
        "or 'clarabel' / 'osqp' through qpsolvers (a fresh solve each cycle), for studies",
    )
    design_model: Literal["exact", "study"] = Field(
        "exact", description="linearisation of (12) ('exact') or the study's formula (19) ('study')"
    )
    input_hold: Literal["ramp", "zoh"] = Field(
        "ramp", description="drives ramp the speed over the cycle ('ramp', exact) or step it ('zoh', the study)"
    )
    pressure_margin_bar: float = Field(0.3, ge=0.0, le=10.0, description="back-off from every pressure limit [bar]")
    suction_margin_bar: float = Field(0.5, ge=0.0, le=10.0, description="back-off from each station's suction minimum [bar]")
    pressure_rate_share: float = Field(
        0.8, gt=0.0, le=1.0, description="share of the pressure-rate limit the plan may use (the clamp's) [-]"
    )
    pressure_bias_gain: float = Field(
        0.2, ge=0.0, le=1.0, description="filter gain of measured-minus-model pressure bias (0: off) [-]"
    )
    pressure_bias_max_bar: float = Field(2.0, ge=0.0, le=50.0, description="largest pressure bias taken [bar]")
    viscosity_filter_s: float = Field(
        60.0, gt=0.0, le=36000.0, description="time constant of the viscosity estimate's low-pass [s]"
    )
    viscosity_seed_samples: int = Field(
        10, ge=0, le=10000,
        description="at a cold start on a running line (no saved state), the viscosity is taken from the steady "
                    "balance of this many measured flows while the speeds stand still (0: off, else 3 or more; at most "
                    "kalman.settle_updates keeps the window inside the settling hold) [samples]",
    )
    viscosity_seed_max_samples: int = Field(
        10, ge=1, le=1_000_000,
        description="samples the cold-start balance is tried on before it gives up (10: the settling hold's) [samples]"
    )
    viscosity_seed_speed_tolerance: float = Field(
        2e-3, ge=0.0, le=1.0, description="largest speed spread of a steady window for the cold-start balance [-]"
    )
    viscosity_seed_acceleration_m3_s2: float = Field(
        2e-4, ge=0.0, le=1.0, description="largest flow trend of a steady window for the cold-start balance [m^3/s^2]"
    )
    relinearise_viscosity_change: float = Field(
        0.15, gt=0.0, le=10.0, description="re-linearise when the viscosity estimate moves by this fraction [-]"
    )
    unreachable_tolerance_m3_s: float = Field(
        1e-3, gt=0.0, le=0.1, description="target flow this far from the setpoint = setpoint unreachable [m^3/s]"
    )
    unreachable_cycles: int = Field(3, ge=1, le=1000, description="cycles in a row to raise or clear it [-]")
    track_local_band: float = Field(
        0.1, gt=0.0, le=1.0, description="while tracking, flow outside setpoint * (1 +- band): local model [-]"
    )

    @model_validator(mode="after")
    def _horizons(self) -> MpcSettings:
        if self.control_horizon > self.prediction_horizon:
            raise ValueError("control_horizon must not exceed prediction_horizon")
        n = self.viscosity_seed_samples
        if n != 0 and not 3 <= n <= self.viscosity_seed_max_samples:
            # A trend needs three samples to be judged against its noise.
            raise ValueError(f"viscosity_seed_samples {n}: 0 (off) or 3 .. viscosity_seed_max_samples "
                             f"({self.viscosity_seed_max_samples})")
        return self


class LadderSettings(Frozen):
    """Fallback ladder after a failed QP: shifted plan, hold, PID."""

    hold_cycles: int = Field(3, ge=0, le=1000, description="cycles on 'hold last safe speeds' before the PID [-]")
    estimator_fault_hold_cycles: int = Field(
        2, ge=0, le=1000, description="cycles on hold with an estimator fault before the PID [-]"
    )
    solution_tolerance: float = Field(1e-5, gt=0.0, le=1e-1, description="residual allowed in the solution check")


class WaveSettings(Frozen):
    """The wave design model (``controller.mpc.wave_model``) and the MPC built on it; off by default.

    With ``enabled`` the MPC predicts with the line's linearised
    water-hammer equations instead of the rigid-column model (12): the
    wave travel from each station to the flow meter (|x_meter - x_station| / c,
    83.5 s and 167 s on the study line with the meter at the tank farm) is
    in the model, as are the shape of the response and the station
    pressures' waves. It is the design for the MOC plant
    (``config/controller-moc.toml``); the lumped plant keeps the default
    design. See docs/controller-design.md, "Wave design model".
    """

    enabled: bool = Field(False, description="predict and estimate with the wave design model")
    substeps: int = Field(1, ge=1, le=8, description="MOC steps per cycle on the design grid [-]")
    prediction_horizon: int = Field(
        150, ge=10, le=1000, description="H_p [cycles]; must reach beyond the longest wave delay"
    )
    control_horizon: int = Field(3, ge=1, le=50, description="H_u [cycles]")
    output_weight: float = Field(300.0, gt=0.0, description="Q_w per predicted instant [1/(m^3/s)^2]")
    move_weight: float = Field(50.0, gt=0.0, description="R_w per station [1/(speed)^2]")
    split_weight: float = Field(
        1e-3, ge=0.0, description="squared distance of the rises from the target split, per instant [1/bar^2]"
    )
    constraint_stride: int = Field(
        1, ge=1, le=50, description="pressure limits at every this-many predicted instants (all of the first 5) [-]"
    )
    process_noise_friction: float = Field(
        3e-5, gt=0.0, le=1e3, description="random-walk variance of the friction disturbance g_d per cycle [(Pa/m)^2]"
    )
    process_noise_flow: float = Field(
        1e-10, ge=0.0, le=1.0, description="white noise on every node flow of the model per cycle [(m^3/s)^2]"
    )
    initial_friction_variance: float = Field(
        0.1, gt=0.0, le=1e6, description="P0 of g_d at a (re)start, mapped onto the steady state [(Pa/m)^2]"
    )
    jump_friction_variance: float = Field(
        0.3, ge=0.0, le=1e6, description="on a CUSUM alarm P[g_d, g_d] is raised to at least this (0: off) [(Pa/m)^2]"
    )
    pressure_measurements: bool = Field(
        True, description="the filter also reads the station and route pressure transmitters [-]"
    )
    pressure_noise_bar: float = Field(0.02, gt=0.0, le=10.0, description="transmitter noise, 1 sigma (R) [bar]")
    pressure_bias_noise_bar: float = Field(
        1e-3, ge=0.0, le=10.0, description="random walk of each transmitter's bias state per cycle, 1 sigma [bar]"
    )
    pressure_bias_initial_bar: float = Field(
        0.3, gt=0.0, le=100.0, description="initial uncertainty of each transmitter's bias, 1 sigma [bar]"
    )
    pressure_regate_cycles: int = Field(
        5, ge=1, le=10000, description="a transmitter gated out this many cycles in a row gets its bias restarted [-]"
    )
    restart_flow_filter_s: float = Field(
        30.0, gt=0.0, le=3600.0, description="low-pass of the meter used when the filter restarts steady [s]"
    )
    restart_min_samples: int = Field(
        15, ge=1, le=10000, description="meter samples the low-pass needs before it sets g_d at a restart [-]"
    )
    steady_init_band: float = Field(
        0.1, gt=0.0, le=1.0,
        description="outside setpoint * (1 +- band), or with a station off, the filter restarts steady at the meter [-]",
    )
    steady_init_speed_band: float = Field(
        0.05, gt=0.0, le=1.0,
        description="... and while a speed is further than this from the operating point's (the pump curves "
        "are linearised there) [-]",
    )


class AdaptiveMpcSettings(Frozen):
    kalman: KalmanSettings = KalmanSettings()
    rls: RlsSettings = RlsSettings()
    mpc: MpcSettings = MpcSettings()
    ladder: LadderSettings = LadderSettings()
    wave: WaveSettings = WaveSettings()
