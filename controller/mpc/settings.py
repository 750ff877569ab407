"""Tuning of the adaptive-predictive controller; defaults are the study's (sections 5.2-5.4)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from oilpipe.config import Frozen

__all__ = ["KalmanSettings", "RlsSettings", "MpcSettings", "AdaptiveMpcSettings"]


class KalmanSettings(Frozen):
    process_noise_flow: float = Field(1e-6, gt=0.0, le=1.0, description="Q_f[0,0] [(m^3/s)^2]")
    process_noise_disturbance: float = Field(1e-7, gt=0.0, le=1.0, description="Q_f[1,1] [(m^3/s)^2]")
    measurement_noise: float = Field(2.5e-5, gt=0.0, le=1.0, description="R_f [(m^3/s)^2]")


class RlsSettings(Frozen):
    forgetting: float = Field(0.995, gt=0.5, le=1.0)
    excitation_threshold_m3_s: float = Field(4e-3, ge=0.0, le=1.0)


class MpcSettings(Frozen):
    prediction_horizon: int = Field(10, ge=1, le=200, description="H_p [cycles]")
    control_horizon: int = Field(3, ge=1, le=50, description="H_u [cycles]")
    output_weight: float = Field(100.0, gt=0.0, description="Q_w")
    move_weight: float = Field(50.0, gt=0.0, description="R_w")
    solver: Literal["clarabel", "osqp", "daqp"] = "clarabel"
    design_model: Literal["exact", "study"] = Field(
        "exact", description="linearisation of (12) ('exact') or the study's formula (19) ('study')"
    )


class AdaptiveMpcSettings(Frozen):
    kalman: KalmanSettings = KalmanSettings()
    rls: RlsSettings = RlsSettings()
    mpc: MpcSettings = MpcSettings()
