"""What an MPC cycle reports, as one typed record for every design.

The historian, the study's outputs and the dispatch server read it as a mapping (:meth:`MpcDiagnostics.as_dict`:
the fields in this order, a design's ``None`` fields left out, one ``slack_<group>`` entry per softened
constraint group). The fields a design does not have are ``None``: ``disturbance_frame_m3_s``, ``b1``, ``b2``,
``design_time_constant_s`` and ``rls`` are the lumped design's; ``friction_disturbance_pa_m``, ``design_model``,
``wave_delays_s`` and ``kf_live`` the wave design's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["MpcDiagnostics", "TargetReport"]


@dataclass(frozen=True)
class TargetReport:
    """The cycle's steady target."""

    flow_m3_s: float
    speeds: tuple[float, ...]
    status: str
    solve_ms: float | None = None
    """The target QP's solve time, where the design reports it. [ms]"""


@dataclass(frozen=True)
class MpcDiagnostics:
    flow_estimate_m3_s: float
    disturbance_estimate_m3_s: float
    """The flow the estimated disturbance stands for, continuous across re-linearisations. [m3/s]"""
    a_hat: float
    """The identified pole of the lumped flow dynamics (the wave design: of its lumped twin)."""
    nis: float
    nis_window_mean: float
    nis_window_bound: float
    kf_updated: bool
    kf_outlier: bool
    relinearised: str
    viscosity_estimate_m2_s: float
    operating_point_m3_s: float
    qp_status: str
    qp_solve_ms: float
    qp_iterations: float
    """-1 where the solver does not report it."""
    qp_rows: float
    fallback_rung: float
    slack_max: float
    setpoint_unreachable: bool
    detectable: bool
    estimator_fault: bool
    disturbance_jumps: float
    target: TargetReport | None = None
    slack: dict[str, float] = field(default_factory=dict)
    """The softened constraints' slack by group, on a cycle whose QP solved. [bar]"""
    # The lumped design's
    disturbance_frame_m3_s: float | None = None
    b1: float | None = None
    b2: float | None = None
    design_time_constant_s: float | None = None
    rls: str | None = None
    # The wave design's
    friction_disturbance_pa_m: float | None = None
    design_model: str | None = None
    wave_delays_s: str | None = None
    kf_live: bool | None = None

    _ORDER = ("flow_estimate_m3_s", "disturbance_estimate_m3_s", "disturbance_frame_m3_s",
              "friction_disturbance_pa_m", "a_hat", "b1", "b2", "design_time_constant_s", "design_model",
              "wave_delays_s", "nis", "nis_window_mean", "nis_window_bound", "kf_updated", "kf_outlier", "kf_live",
              "rls", "relinearised", "viscosity_estimate_m2_s", "operating_point_m3_s", "qp_status", "qp_solve_ms",
              "qp_iterations", "qp_rows", "fallback_rung", "slack_max", "setpoint_unreachable", "detectable",
              "estimator_fault", "disturbance_jumps")
    """The mapping's order: the historian's and the outputs' columns follow it."""

    def as_dict(self) -> dict[str, float | str | bool]:
        out: dict[str, float | str | bool] = {}
        for name in self._ORDER:
            v = getattr(self, name)
            if v is not None:
                out[name] = v
        t = self.target
        if t is not None:
            out["target_flow_m3_s"] = t.flow_m3_s
            for k, n in enumerate(t.speeds):
                out[f"target_speed_nps{k + 1}"] = n
            out["target_status"] = t.status
            if t.solve_ms is not None:
                out["target_solve_ms"] = t.solve_ms
        for g, v in self.slack.items():
            out[f"slack_{g}"] = v
        return out

