"""The MPC's formulation: the study's gains, the builders, real QPs with Clarabel, the target, the ladder."""

import math

import numpy as np
import pytest

from controller.mpc.design_model import DesignModel, PressureMap, linearise_exact, linearise_study
from controller.mpc.ladder import FallbackLadder
from controller.mpc.mpc import StationMpc, first_move_gains
from controller.mpc.qp import (
    QpData,
    QpSolver,
    RiseLinearisation,
    check_solution,
    predict,
    solve_qp,
    unconstrained_solution,
)
from controller.mpc.settings import MpcSettings
from controller.mpc.target import steady_target
from oilline.hydraulics.steady import feasible_flow_range, steady_point_for_flow


def _study_model(a=0.8739, b=0.0385) -> DesignModel:
    t = -2.0 / math.log(a)
    return DesignModel(0.0, (0.0,), 4e-6, 2.0, t, (b / ((1.0 - a) * t),), hold="zoh", source="study")


def test_study_single_input_gains():
    """The study's design (a = 0.8739, b = 0.0385, x = [dQ, d], H_p 10, H_u 3, Q_w 100, R_w 50):
    du = -K_x dQ - K_f (d + b u) with K_x = 0.6433, K_f = 6.0340 (the study prints 0.64 and 6.03)."""
    g = first_move_gains(_study_model(), 10, 3, 100.0, 50.0)
    assert g["K_x"][0] == pytest.approx(0.6433, abs=5e-5)
    assert g["K_d"][0] == pytest.approx(6.0340, abs=5e-5)
    # The held input enters only through d + b u: its gain is b K_f.
    assert g["K_u"][0, 0] == pytest.approx(0.0385 * g["K_d"][0], rel=1e-9)


def test_study_formula_19_against_exact_linearisation(line):
    sp = steady_point_for_flow(line, 0.55, 4e-6)
    study = linearise_study(line, 0.55, (0.9285, 0.9285), 4e-6, 2.0)
    # The study's own printed figures follow from (19) with n0 = 0.9285.
    assert study.time_constant_s == pytest.approx(14.8, abs=0.05)
    assert study.static_gain[0] == pytest.approx(0.305, abs=0.001)
    assert study.a == pytest.approx(0.874, abs=5e-4) and study.b[0] == pytest.approx(0.0385, abs=2e-4)
    exact = linearise_exact(line, 0.55, sp.speeds, 4e-6, 2.0)
    # Exact slope (friction 2 K_h L Q with the Reynolds dependence of lambda): about 28 s.
    assert 26.0 < exact.time_constant_s < 29.0
    # Consistency: the exact T from a numerical step of the nonlinear model (12).
    from oilline.hydraulics.lumped import step_flow

    dn = 1e-3
    q1 = step_flow(line, 0.55, sp.speeds, (sp.speeds[0] + dn, sp.speeds[1]), 4e-6, 2.0, 40)
    # First cycle of a ramped step: dq = K w_new dn with the ramp weight of the design model.
    assert (q1 - 0.55) / dn == pytest.approx(exact.b_new[0], rel=0.02)


def test_ramp_split_weights_sum_to_the_zoh_gain(line):
    sp = steady_point_for_flow(line, 0.55, 4e-6)
    ramp = linearise_exact(line, 0.55, sp.speeds, 4e-6, 2.0, "ramp")
    zoh = linearise_exact(line, 0.55, sp.speeds, 4e-6, 2.0, "zoh")
    np.testing.assert_allclose(ramp.b_old + ramp.b_new, zoh.b, rtol=1e-12)
    assert np.all(zoh.b_old == 0.0)


def test_prediction_matches_stepping_the_model(line):
    sp = steady_point_for_flow(line, 0.55, 4e-6)
    m = linearise_exact(line, 0.55, sp.speeds, 4e-6, 2.0)
    rng = np.random.default_rng(0)
    du = 0.01 * rng.standard_normal(6)
    now = np.array(sp.speeds) + [0.003, -0.002]
    applied = np.array(sp.speeds) + [0.004, -0.001]
    pred = predict(m, 0.004, -2e-4, now, applied, 10, 3)
    q = pred.q_free + pred.Phi @ du
    # Step by step with DesignModel.predict.
    u = [applied + du[0:2], applied + du[0:2] + du[2:4], applied + du[0:2] + du[2:4] + du[4:6]]
    speeds = [now] + [u[min(i, 2)] for i in range(10)]
    dq = 0.004
    for i in range(10):
        dq = m.predict(dq, speeds[i], speeds[i + 1], -2e-4)
        assert q[i] == pytest.approx(dq, abs=1e-12)


def _mpc(line, **kw):
    s = MpcSettings(**kw)
    pmap = PressureMap(line, s.pressure_margin_bar, s.suction_margin_bar)
    return StationMpc(pmap, s, (0.5, 0.5), (1.1, 1.1), 0.02, 0.5 * 2.0 * 0.8, 1e-6), s


def test_unconstrained_case_matches_the_analytic_solution(line):
    """Near the operating point no limit is active: the QP's moves equal -P^-1 q, all slacks zero."""
    sp = steady_point_for_flow(line, 0.55, 4e-6)
    m = linearise_exact(line, 0.55, sp.speeds, 4e-6, 2.0)
    mpc, _ = _mpc(line)
    lin = RiseLinearisation.at(line, sp.speeds, 0.552)
    data = mpc.build(m, 0.002, 1e-5, 0.552, sp.speeds, sp.speeds, 0.0, sp.speeds, lin, {})
    sol = mpc.solve(m, 0.002, 1e-5, 0.552, sp.speeds, sp.speeds, 0.0, sp.speeds, lin, {}, data=data)
    assert sol.ok and sol.status == "solved"
    analytic = unconstrained_solution(data)
    du = np.asarray(sol.plan[0]) - np.asarray(sp.speeds)
    np.testing.assert_allclose(du, analytic[:2], atol=1e-7)
    assert sol.slack_max < 1e-7
    assert np.all(np.abs(analytic) < 0.02)  # the rate limit is not active either


def test_solution_meets_every_constraint_at_the_limits(line):
    """Pushed hard (a large flow error at 0.68 m^3/s): hard limits hold, every soft row holds with its slack,
    and the true pressures after the first move (nonlinear pump curves) respect the limits."""
    sp = steady_point_for_flow(line, 0.68, 4e-6)
    m = linearise_exact(line, 0.68, sp.speeds, 4e-6, 2.0)
    mpc, s = _mpc(line)
    lin = RiseLinearisation.at(line, sp.speeds, 0.66)
    data = mpc.build(m, -0.02, 0.0, 0.66, sp.speeds, sp.speeds, 0.0, sp.speeds, lin, {})
    sol = mpc.solve(m, -0.02, 0.0, 0.66, sp.speeds, sp.speeds, 0.0, sp.speeds, lin, {}, data=data)
    assert sol.ok
    x = np.concatenate([(np.asarray(sol.plan) - np.vstack([sp.speeds, sol.plan[:-1]])).ravel(),
                        [sol.slack[g] for g in data.slack_names]])
    assert check_solution(data, x, 1e-6) is None
    assert np.all(np.abs(np.diff(np.vstack([sp.speeds, sol.plan]), axis=0)) <= 0.02 + 1e-9)
    assert np.all(np.asarray(sol.plan) >= 0.5 - 1e-9) and np.all(np.asarray(sol.plan) <= 1.1 + 1e-9)
    # The first move, evaluated with the exact pump curves at the predicted flow.
    n1 = np.asarray(sol.plan[0])
    r = np.array(line.station_rises_pa(n1, float(sol.predicted_flow_m3_s[0]))) / 1e5
    pm = mpc.pmap
    for row in pm.station_rows:
        v = row.value_bar(*r)
        assert v >= row.lower_bar - 0.05 and v <= row.upper_bar + 0.05, row.name
    rate = np.abs(r - lin.rise_bar)  # NPS-1 discharge moves with r1; NPS-2's with (r1 + r2) / 2
    assert rate[0] <= 0.8 + 0.05 and 0.5 * (rate[0] + rate[1]) <= 0.8 + 0.05


def test_infeasible_limit_is_softened_and_the_slack_reports_it(line):
    """A suction minimum no split can meet (20 bar): the QP still solves and the slack says by how much."""
    from oilline.config import PlantConfig, Station
    from oilline.hydraulics.line import Line

    base = PlantConfig()
    st = base.pipeline.stations
    cfg = base.model_copy(update={"pipeline": base.pipeline.model_copy(update={"stations": (
        st[0], Station(name="NPS2", position_km=100.0, suction_pressure_min_bar=20.0))})})
    bad_line = Line.from_config(cfg)
    sp = steady_point_for_flow(line, 0.55, 4e-6)
    m = linearise_exact(line, 0.55, sp.speeds, 4e-6, 2.0)
    mpc, _ = _mpc(bad_line)
    lin = RiseLinearisation.at(bad_line, sp.speeds, 0.55)
    sol = mpc.solve(m, 0.0, 0.0, 0.55, sp.speeds, sp.speeds, 0.0, sp.speeds, lin, {})
    assert sol.ok
    assert sol.slack["suction_min"] > 5.0  # ~ 20.5 - 9.4 bar minus what the moves recover


def test_infeasible_hard_constraints_are_a_failure_not_a_solution():
    # x <= -1 and x >= 1: Clarabel must report it, and solve_qp must not return a solution.
    data = QpData(np.eye(1), np.zeros(1), np.array([[1.0], [-1.0]]), np.array([-1.0, -1.0]),
                  np.full(1, -np.inf), np.full(1, np.inf), 1)
    res = solve_qp(data, "clarabel", 1e-6)
    assert not res.ok and res.x is None and res.status != "solved"


def test_not_finite_data_is_a_failure():
    data = QpData(np.eye(2), np.array([np.nan, 0.0]), np.zeros((0, 2)), np.zeros(0), np.full(2, -1.0),
                  np.full(2, 1.0), 2)
    assert not solve_qp(data, "clarabel", 1e-6).ok


@pytest.mark.parametrize("solver", ["osqp", "daqp"])
def test_other_backends_agree_with_clarabel(line, solver):
    sp = steady_point_for_flow(line, 0.55, 4e-6)
    m = linearise_exact(line, 0.55, sp.speeds, 4e-6, 2.0)
    lin = RiseLinearisation.at(line, sp.speeds, 0.545)
    ref_mpc, _ = _mpc(line)
    other, _ = _mpc(line, solver=solver)
    args = (m, -0.005, -1e-4, 0.545, sp.speeds, sp.speeds, 0.0, sp.speeds, lin, {})
    a, b = ref_mpc.solve(*args), other.solve(*args)
    assert a.ok and b.ok
    np.testing.assert_allclose(a.plan, b.plan, atol=2e-4)


def test_target_reachable_has_no_offset_and_the_shortcut_equals_the_qp(line):
    sp = steady_point_for_flow(line, 0.55, 4e-6)
    m = linearise_exact(line, 0.55, sp.speeds, 4e-6, 2.0)
    s = MpcSettings()
    pmap = PressureMap(line, s.pressure_margin_bar, s.suction_margin_bar)
    ref = steady_point_for_flow(line, 0.55, 5e-6).speeds
    lin = RiseLinearisation.at(line, sp.speeds, 0.545)
    kw = dict(split_weight=1.0, flow_penalty=1e4, slack_penalty=1e5, slack_quadratic=1e-2,
              qp=QpSolver("clarabel", 1e-6))
    fast = steady_target(m, -8e-4, 0.55, ref, lin, pmap, (0.5, 0.5), (1.1, 1.1), {}, **kw)
    qp = steady_target(m, -8e-4, 0.55, ref, lin, pmap, (0.5, 0.5), (1.1, 1.1), {}, shortcut=False, **kw)
    assert fast.status == "analytic" and qp.status == "solved"
    assert abs(qp.flow_error_m3_s) < 1e-6 and fast.flow_error_m3_s == 0.0
    np.testing.assert_allclose(fast.speeds, qp.speeds, atol=1e-5)
    # Offset-free: at the target speeds the model's steady flow is the setpoint, disturbance included.
    du = np.asarray(fast.speeds) - np.asarray(m.speeds)
    assert m.static_gain @ du + (-8e-4) / (1.0 - m.a) == pytest.approx(0.0, abs=1e-9)


def test_target_unreachable_gives_the_largest_feasible_flow(line):
    """0.72 m^3/s at 4e-6: the target is the limit, and it is below the setpoint."""
    lo, hi = feasible_flow_range(line, 4e-6, 0.5)
    s = MpcSettings()
    pmap = PressureMap(line, s.pressure_margin_bar, s.suction_margin_bar)
    q_lin = hi
    n = steady_point_for_flow(line, q_lin, 4e-6).speeds
    m = linearise_exact(line, q_lin, n, 4e-6, 2.0)
    target = None
    speeds, flow = n, q_lin
    for _ in range(6):  # re-linearised at the present point each cycle, as in operation
        lin = RiseLinearisation.at(line, speeds, flow)
        target = steady_target(m, 0.0, 0.72, n, lin, pmap, (0.5, 0.5), (1.1, 1.1), {}, split_weight=1.0,
                               flow_penalty=1e4, slack_penalty=1e5, slack_quadratic=1e-2,
                               qp=QpSolver("clarabel", 1e-6))
        speeds, flow = target.speeds, target.flow_m3_s
    assert target.ok and target.slack_max_bar < 1e-6
    assert target.flow_error_m3_s < -0.02
    # Within the back-off of the exact maximum (0.3 bar on dP costs a few l/s).
    assert hi - 0.01 < target.flow_m3_s <= hi + 1e-3
    r = np.array(line.station_rises_pa(target.speeds, target.flow_m3_s)) / 1e5
    for row in pmap.station_rows:
        assert row.lower_bar - 0.02 <= row.value_bar(*r) <= row.upper_bar + 0.02, row.name


def test_ladder_order():
    lad = FallbackLadder(hold_cycles=2, estimator_fault_hold_cycles=1, speed_min=(0.5, 0.5),
                         speed_max=(1.1, 1.1), rate_per_cycle=0.02)
    plan = np.array([[0.80, 0.52], [0.81, 0.525], [0.82, 0.53]])
    assert lad.success(plan, (0.79, 0.52)).rung == 0
    step = lad.failure((0.80, 0.52))
    assert step.rung == 1 and step.speeds == (0.81, 0.525)
    step = lad.failure((0.81, 0.525))
    assert step.rung == 1 and step.speeds == (0.82, 0.53)
    step = lad.failure((0.82, 0.53))  # the plan is used up: hold the last safe speeds
    assert step.rung == 2 and step.speeds == (0.82, 0.53)
    lad2 = FallbackLadder(2, 1, (0.5, 0.5), (1.1, 1.1), 0.02)
    lad2.success(plan, (0.79, 0.52))
    assert [lad2.failure((0.8, 0.52)).rung for _ in range(6)] == [1, 1, 2, 2, 3, 3]
    # A shifted move that no longer meets the rate limit from the applied speeds is not used.
    lad3 = FallbackLadder(2, 1, (0.5, 0.5), (1.1, 1.1), 0.02)
    lad3.success(plan, (0.79, 0.52))
    assert lad3.failure((0.70, 0.52)).rung == 2
    # An estimator fault skips the shifted plan.
    lad4 = FallbackLadder(2, 1, (0.5, 0.5), (1.1, 1.1), 0.02)
    lad4.success(plan, (0.79, 0.52))
    assert [lad4.failure((0.8, 0.52), estimator_fault=True).rung for _ in range(3)] == [2, 3, 3]
