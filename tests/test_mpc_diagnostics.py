"""The MPC's typed cycle report (controller/mpc/diagnostics.py) and the mapping the historian, the outputs and
the dispatch server read from it."""

from __future__ import annotations

from dataclasses import fields, replace

from controller.mpc.diagnostics import MpcDiagnostics, TargetReport

COMMON = dict(flow_estimate_m3_s=0.55, disturbance_estimate_m3_s=0.001, a_hat=0.98, nis=1.0, nis_window_mean=1.1,
              nis_window_bound=2.0, kf_updated=True, kf_outlier=False, relinearised="", viscosity_estimate_m2_s=4e-6,
              operating_point_m3_s=0.55, qp_status="solved", qp_solve_ms=0.4, qp_iterations=7.0, qp_rows=40.0,
              fallback_rung=0.0, slack_max=0.0, setpoint_unreachable=False, detectable=True, estimator_fault=False,
              disturbance_jumps=0.0)
LUMPED_ONLY = {"disturbance_frame_m3_s", "b1", "b2", "design_time_constant_s", "rls"}
WAVE_ONLY = {"friction_disturbance_pa_m", "design_model", "wave_delays_s", "kf_live"}


def test_every_field_has_its_place_in_the_mapping():
    names = {f.name for f in fields(MpcDiagnostics)}
    assert set(MpcDiagnostics._ORDER) | {"target", "slack"} == names
    assert len(MpcDiagnostics._ORDER) == len(set(MpcDiagnostics._ORDER))


def test_a_design_reports_its_own_fields_only_in_the_fixed_order():
    lumped = MpcDiagnostics(**COMMON, disturbance_frame_m3_s=0.0, b1=1e-3, b2=8e-4, design_time_constant_s=90.0,
                            rls="updated")
    wave = MpcDiagnostics(**COMMON, friction_disturbance_pa_m=0.2, design_model="wave", wave_delays_s="84,168",
                          kf_live=True)
    d_lumped, d_wave = lumped.as_dict(), wave.as_dict()
    assert LUMPED_ONLY <= set(d_lumped) and WAVE_ONLY.isdisjoint(d_lumped)
    assert WAVE_ONLY <= set(d_wave) and LUMPED_ONLY.isdisjoint(d_wave)
    order = list(MpcDiagnostics._ORDER)
    for d in (d_lumped, d_wave):
        assert list(d) == sorted(d, key=order.index)
    assert list(d_lumped)[:3] == ["flow_estimate_m3_s", "disturbance_estimate_m3_s", "disturbance_frame_m3_s"]


def test_the_target_and_the_slack_follow_the_fields():
    rec = MpcDiagnostics(**COMMON, target=TargetReport(0.56, (0.83, 0.52, 0.61), "solved", 0.3),
                         slack={"suction": 0.01, "dp": 0.0})
    d = rec.as_dict()
    assert list(d)[-8:] == ["target_flow_m3_s", "target_speed_nps1", "target_speed_nps2", "target_speed_nps3",
                            "target_status", "target_solve_ms", "slack_suction", "slack_dp"]
    assert d["target_speed_nps3"] == 0.61 and d["slack_suction"] == 0.01
    # A design that does not time its target leaves the key out rather than report a zero.
    untimed = replace(rec, target=TargetReport(0.56, (0.83, 0.52), "solved"), slack={})
    assert "target_solve_ms" not in untimed.as_dict() and "slack_dp" not in untimed.as_dict()
