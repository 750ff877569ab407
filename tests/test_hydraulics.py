"""Physics against independently computed numbers (physics-check.md; Colebrook to 1e-12)."""

import math

import numpy as np
import pytest

from oilline.config import PumpCurve
from oilline.hydraulics.friction import (
    RE_LAMINAR,
    RE_TURBULENT,
    colebrook,
    friction_factor,
    friction_factor_array,
    friction_gradient_array_pa_m,
    friction_gradient_pa_m,
    reynolds,
)
from oilline.hydraulics.line import driving_pressure_pa, flow_derivative_m3_s2, pressure_profile
from oilline.hydraulics.lumped import step_flow
from oilline.hydraulics.pump import pump_head_m, speed_for_pressure_rise, station_pressure_rise_pa
from oilline.hydraulics.steady import feasible_flow_range, steady_flow, steady_point_for_flow

D, EPS, RHO = 0.72, 0.046e-3, 870.0


def test_reynolds_and_lambda_at_nominal_flow():
    re = reynolds(0.55, D, 4e-6)
    assert re == pytest.approx(2.4315e5, rel=1e-4)  # physics-check.md: 2.43e5
    assert colebrook(re, EPS / D) == pytest.approx(0.01562, abs=5e-6)


def test_lambda_after_viscosity_jump():
    assert colebrook(reynolds(0.55, D, 5.5e-6), EPS / D) == pytest.approx(0.01649, abs=5e-6)


def test_colebrook_satisfies_its_equation():
    for re in (4e3, 1e4, 2.43e5, 1e7):
        lam = colebrook(re, EPS / D, tol=1e-14)
        rhs = -2.0 * math.log10(EPS / D / 3.7 + 2.51 / (re * math.sqrt(lam)))
        assert 1.0 / math.sqrt(lam) == pytest.approx(rhs, rel=1e-12)


def test_friction_drop_over_200_km():
    grad = friction_gradient_pa_m(0.55, 4e-6, D, EPS, RHO)
    assert grad * 200e3 / 1e5 == pytest.approx(34.4, abs=0.05)
    k_h = grad / 0.55**2
    assert k_h == pytest.approx(56.9, abs=0.05)  # K_h = lambda rho / (2 D A^2) [Pa s2/m7]
    assert friction_gradient_pa_m(0.55, 5.5e-6, D, EPS, RHO) * 200e3 / 1e5 == pytest.approx(36.4, abs=0.05)


def test_friction_regular_and_continuous_through_laminar_and_transition():
    assert friction_gradient_pa_m(0.0, 4e-6, D, EPS, RHO) == 0.0
    # Laminar: Hagen-Poiseuille, linear in Q.
    q = 1e-3
    area = math.pi * D**2 / 4
    expected = 32.0 * RHO * 4e-6 * q / (D**2 * area)
    assert friction_gradient_pa_m(q, 4e-6, D, EPS, RHO) == pytest.approx(expected, rel=1e-12)
    assert friction_gradient_pa_m(-q, 4e-6, D, EPS, RHO) == pytest.approx(-expected, rel=1e-12)
    # Continuity of lambda and of its slope at both ends of the transition.
    for re0 in (RE_LAMINAR, RE_TURBULENT):
        lo, hi = friction_factor(re0 * (1 - 1e-9), EPS / D), friction_factor(re0 * (1 + 1e-9), EPS / D)
        assert lo == pytest.approx(hi, rel=1e-6)
        h = re0 * 1e-4
        s_lo = (friction_factor(re0 - h, EPS / D) - friction_factor(re0 - 2 * h, EPS / D)) / h
        s_hi = (friction_factor(re0 + 2 * h, EPS / D) - friction_factor(re0 + h, EPS / D)) / h
        assert s_lo == pytest.approx(s_hi, rel=2e-2)


def test_vectorised_friction_matches_scalar():
    flows = np.array([0.0, 1e-4, 4.5e-3, 7e-3, 0.01, 0.3, 0.55, 1.2, -0.2])
    vec = friction_gradient_array_pa_m(flows, 4e-6, D, EPS, RHO)
    for q, v in zip(flows, vec, strict=True):
        assert v == pytest.approx(friction_gradient_pa_m(float(q), 4e-6, D, EPS, RHO), rel=1e-9, abs=1e-15)
    res = np.array([1e3, 3e3, 1e5])
    assert friction_factor_array(res, EPS / D) == pytest.approx([friction_factor(r, EPS / D) for r in res], rel=1e-9)


def test_pump_head_and_check_valve():
    curve = PumpCurve()
    assert pump_head_m(0.9285, 0.55, curve) == pytest.approx(417.5, abs=0.05)
    assert station_pressure_rise_pa(0.9285, 0.55, curve, RHO) / 1e5 == pytest.approx(35.6, abs=0.05)
    assert pump_head_m(0.0, 0.55, curve) == 0.0  # stopped: no head, flow passes the bypass
    assert pump_head_m(0.3, 0.55, curve) == 0.0  # too slow for the flow: bypass, not a throttle
    r = station_pressure_rise_pa(0.8, 0.55, curve, RHO)
    assert speed_for_pressure_rise(r, 0.55, curve, RHO) == pytest.approx(0.8, rel=1e-12)


def test_steady_flow_at_the_study_speeds(line):
    assert steady_flow(line, (0.9285, 0.9285), 4e-6) == pytest.approx(0.755, abs=5e-4)
    assert steady_flow(line, (0.9, 0.9), 4e-6) == pytest.approx(0.730, abs=5e-4)
    assert steady_flow(line, (0.692, 0.692), 4e-6) == pytest.approx(0.55, abs=1e-3)
    # Below the static back pressure the check valves stay shut.
    assert steady_flow(line, (0.05, 0.05), 4e-6) == 0.0


def test_open_loop_viscosity_jump(line):
    point = steady_point_for_flow(line, 0.55, 4e-6)
    dq = steady_flow(line, point.speeds, 5.5e-6) - steady_flow(line, point.speeds, 4e-6)
    assert -14e-3 < dq < -10e-3  # physics-check.md: -12.3 l/s at equal speeds; the real split is close


def test_load_split_respects_every_limit(line):
    point = steady_point_for_flow(line, 0.55, 4e-6, suction_margin_bar=0.5)
    assert point.feasible
    n1, n2 = point.speeds
    assert 0.5 <= n2 < n1 <= 1.1  # not a symmetric split: NPS-1 does most of the work
    assert point.suction_bar[1] >= 8.5 - 1e-9
    assert max(point.discharge_bar) <= 40.0
    assert max(point.rises_bar) <= 35.0
    assert point.min_line_bar >= 2.0
    assert steady_flow(line, point.speeds, 4e-6) == pytest.approx(0.55, abs=1e-9)
    lo, hi = feasible_flow_range(line, 4e-6, suction_margin_bar=0.0)
    assert hi == pytest.approx(0.692, abs=2e-3)  # issue 3: "above about 0.69 m3/s at nu 4e-6"
    assert not steady_point_for_flow(line, 0.72, 4e-6).feasible


def test_profile_meets_suction_boundary_when_accelerating(line):
    speeds = (0.85, 0.55)
    q = 0.4
    acc = flow_derivative_m3_s2(line, q, speeds, 4e-6)
    assert acc > 0
    prof = pressure_profile(line, q, acc, speeds, 4e-6)
    # Backward integration with the inertia share must land on the inlet pressure at NPS-1.
    rise1 = station_pressure_rise_pa(speeds[0], q, line.pipeline.stations[0].pump, RHO) / 1e5
    assert prof.discharge_bar[0] - rise1 == pytest.approx(line.pipeline.inlet_pressure_bar, abs=1e-9)
    assert prof.pressure_bar[-1] == pytest.approx(1.5)


def test_profile_floor_at_rest(line):
    prof = pressure_profile(line, 0.0, 0.0, (0.0, 0.0), 4e-6)
    assert prof.floored  # the high point would fall below atmospheric without the floor (15)
    assert prof.pressure_bar.min() == pytest.approx(1.0)


def test_dynamics_reach_the_steady_flow_and_time_constant(line):
    speeds = (0.83, 0.52)
    q_ss = steady_flow(line, speeds, 4e-6)
    q = 0.9 * q_ss
    for _ in range(300):
        q = step_flow(line, q, speeds, speeds, 4e-6, 2.0, 4)
    assert q == pytest.approx(q_ss, rel=1e-9)
    # Linearised time constant of (12) with K_h frozen: 26.3 s (physics-check.md, 2 K_h L Q + 2 x 2 rho g a1 Q).
    q0, n0 = 0.55, (0.692, 0.692)
    k_h = line.friction_gradient_pa_m(q0, 4e-6) / q0**2
    frozen = 2 * k_h * 200e3 * q0 + 2 * 2 * RHO * 9.81 * 200.0 * q0
    assert line.pipeline.inertance_pa_s2_m3 / frozen == pytest.approx(26.3, abs=0.1)
    # With lambda falling with Re the friction grows slower than Q^2: the true time constant is longer.
    slope = (driving_pressure_pa(line, q0 + 1e-5, n0, 4e-6) - driving_pressure_pa(line, q0 - 1e-5, n0, 4e-6)) / 2e-5
    # Exact: d/dQ [lambda(Re) k Q^2] = k (2 lambda Q + Q^2 dlambda/dRe dRe/dQ), Colebrook slope implicit.
    from oilline.hydraulics.friction import _colebrook_slope

    area = math.pi * D**2 / 4
    re = reynolds(q0, D, 4e-6)
    k = RHO / (2 * D * area**2) * 200e3
    d_friction = k * (2 * colebrook(re, EPS / D) * q0 + q0**2 * _colebrook_slope(re, EPS / D, 1e-12) * re / q0)
    exact = d_friction + 2 * 2 * RHO * 9.81 * 200.0 * q0
    assert -slope == pytest.approx(exact, rel=1e-6)
    assert line.pipeline.inertance_pa_s2_m3 / exact > 27.5


def test_check_valve_stops_reverse_flow(line):
    q = 0.3
    for _ in range(500):
        q = step_flow(line, q, (0.0, 0.0), (0.0, 0.0), 4e-6, 2.0, 4)
        assert q >= 0.0
    assert q == 0.0


def test_rise_free_pressure_plus_upstream_rises_is_the_steady_profile(line):
    """The one helper the line-up analysis, the split map and the starved-station check share: at a steady
    state it gives every station's suction and discharge as the backward-integrated profile does."""
    nu, speeds = 4.0e-6, (0.83, 0.52)
    q = steady_flow(line, speeds, nu)
    prof = pressure_profile(line, q, 0.0, speeds, nu)
    base = line.rise_free_pressure_pa(line.friction_gradient_pa_m(q, nu))
    rises = line.station_rises_pa(speeds, q)
    for k, i in enumerate(line.station_index):
        upstream = sum(rises[:k])
        if k:
            assert (base[i] + upstream) / 1e5 == pytest.approx(prof.suction_bar[k], abs=1e-6)
        assert (base[i] + upstream + rises[k]) / 1e5 == pytest.approx(prof.discharge_bar[k], abs=1e-6)
    # Vectorised over flows: one column per flow, the same numbers.
    grads = np.array([line.friction_gradient_pa_m(x, nu) for x in (0.4, q, 0.6)])
    table = line.rise_free_pressure_pa(grads)
    assert table.shape == (len(line.x_m), 3) and np.allclose(table[:, 1], base, rtol=0, atol=1e-6)
