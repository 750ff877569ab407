"""The MOC core on generic pipes, against closed-form solutions.

Reference values: Wylie & Streeter, *Fluid Transients in Systems* (1993),
ch. 1-3 (instantaneous valve closure in a frictionless reservoir-pipe-valve
system: head H0 + c V0 / g at the valve for 0 < t < 2L/c, H0 - c V0 / g for
2L/c < t < 4L/c, period 4L/c); the vapour-cavity case follows from the same
wave analysis with the valve end held at vapour pressure.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from oilline.config import G_M_S2, PumpCurve
from oilline.hydraulics.friction import friction_gradient_array_pa_m
from plant_sim.moc import (
    FlowBoundary,
    MocConfig,
    PressureBoundary,
    PumpStationJunction,
    build_grid,
    line_pack_m3,
    moc_step,
    station_flow_m3_s,
    uniform_state,
    vardy_brunone_k,
)

RHO = 1000.0
AREA = 0.5
C = 1000.0
LENGTH = 1000.0
N = 20
Q0 = 0.5
V0 = Q0 / AREA
B = RHO * C / AREA


def _no_friction(q):
    return np.zeros_like(q)


def _pipe(elevation=None):
    cfg = MocConfig(reaches_per_section=N, sync_cycle_s=None)
    z = elevation if elevation is not None else (lambda x: np.zeros_like(x))
    return build_grid([0.0, LENGTH], C, AREA, RHO, z, cfg)


@pytest.mark.parametrize("profile", ["flat", "hilly"])
def test_frictionless_valve_closure_matches_joukowsky_to_1e9(profile):
    elevation = None if profile == "flat" else (lambda x: 30.0 * np.sin(math.pi * x / LENGTH) + 0.01 * x)
    g = _pipe(elevation)
    p_res = 20e5
    # Frictionless steady state: uniform head, so pressure follows the profile.
    p0 = p_res - RHO * G_M_S2 * (g.z_m - g.z_m[0])
    state = uniform_state(p0, Q0)
    junctions = [PressureBoundary(p_res), FlowBoundary(lambda t: 0.0)]
    h0 = p_res / (RHO * G_M_S2) + g.z_m[0]
    surge = C * V0 / G_M_S2
    period_steps = 4 * N  # 4L/c
    worst = 0.0
    for k in range(1, 3 * period_steps + 1):
        state = moc_step(g, state, junctions, _no_friction)
        # The valve shuts during the first step: time since closure is (k - 1) dt.
        phase = ((k - 1) // (2 * N)) % 2
        expected = h0 + surge if phase == 0 else h0 - surge
        head = state.p_pa[-1] / (RHO * G_M_S2) + g.z_m[-1]
        worst = max(worst, abs(head / expected - 1.0))
        # The reservoir end sees the reflected flow: -Q0, then +Q0, alternating every 2L/c from t = L/c.
        if k > N:
            sign = -1.0 if ((k - N - 1) // (2 * N)) % 2 == 0 else 1.0
            assert state.q_dn_m3_s[0] == pytest.approx(sign * Q0, rel=1e-9)
    assert worst < 1e-9


def test_vapour_cavity_at_valve_matches_wave_analysis():
    # P0 - p_v = B Q0 / 4: after the closure the valve end falls to p_v at t = 2L/c; each round trip of
    # the wave adds 2 (P0 - p_v) / B to the returning flow, so the cavity grows at 3/4 Q0 and 1/4 Q0,
    # peaks at Q0 * 2L/c at t = 6L/c and closes at t = 10L/c.
    g = _pipe()
    pv = 0.3e5
    p0 = pv + B * Q0 / 4.0
    state = uniform_state(np.full(g.n_nodes, p0), Q0)
    junctions = [PressureBoundary(p0), FlowBoundary(lambda t: 0.0)]
    vol, p_valve = [], []
    pack0 = line_pack_m3(g, state)
    v_in = 0.0
    mismatch = []
    for _ in range(12 * N):
        new = moc_step(g, state, junctions, _no_friction, 0.0, pv)
        v_in += 0.5 * g.dt_s * (state.q_dn_m3_s[0] + new.q_dn_m3_s[0])
        state = new
        vol.append(state.cavity_m3[-1])
        p_valve.append(state.p_pa[-1])
        # Continuity: liquid pack less vapour volume grows by what the reservoir supplies, less the
        # valve's outflow (Q0 falling to 0 over the first step, trapezoidal like the inflow). The
        # cavity volume is integrated with the new flows (psi = 1), the inflow by the trapezoid rule:
        # while a cavity is open they differ by at most half a step of flow, not cumulatively.
        mismatch.append(line_pack_m3(g, state) - pack0 - (v_in - 0.5 * g.dt_s * Q0))
    vol_a, p_a = np.array(vol), np.array(p_valve)
    steps = np.arange(1, vol_a.size + 1)
    t_closure = 1  # the valve shuts during step 1; tau = (k - t_closure) dt
    first_open = int(steps[vol_a > 0.0][0])
    collapse = int(steps[(steps > first_open) & (p_a > pv)][0])
    assert first_open - t_closure == 2 * N  # opens at tau = 2L/c
    assert collapse - t_closure in (10 * N - 1, 10 * N)  # closes at tau = 10L/c (round-off decides the step)
    assert int(np.argmax(vol_a)) + 1 - t_closure in (6 * N - 1, 6 * N)  # peak at tau = 6L/c
    assert vol_a.max() == pytest.approx(Q0 * 2 * LENGTH / C, rel=1e-9)
    # Held at vapour pressure while open, never below, and the collapse surge returns above p0.
    assert np.all(p_a[first_open - 1 : collapse - 1] == pv)
    assert p_a.min() >= pv
    assert p_a[collapse - 1] > p0
    mis = np.abs(np.array(mismatch))
    assert mis.max() <= 0.5 * g.dt_s * Q0 * (1 + 1e-9)
    assert mis[: first_open - 1].max() < 1e-12  # liquid before the cavity: exact
    assert mis[collapse:].max() < 1e-12  # and exact again once it has closed


def test_station_flow_on_the_pump_curve():
    curve = PumpCurve(a0_m=554.5, a1_s2_m5=200.0)
    rho = 870.0
    rho_g = rho * G_M_S2
    n = 0.8
    b = 2.5e6
    delta_c = 20e5 - 1e5  # discharge-side C_M minus suction pressure
    q = station_flow_m3_s(delta_c, b, n, curve, rho)
    assert q > 0.0
    # The discharge pressure from the characteristic equals suction + pump rise.
    assert delta_c + b * q == pytest.approx(rho_g * (curve.a0_m * n**2 - curve.a1_s2_m5 * q**2), rel=1e-12)


def test_station_check_valve_and_bypass():
    curve = PumpCurve(a0_m=554.5, a1_s2_m5=200.0)
    rho = 870.0
    shut_off = rho * G_M_S2 * curve.a0_m * 0.7**2
    # Line pressure above the shut-off head: the check valve holds, no flow, never negative.
    assert station_flow_m3_s(shut_off + 1.0, 2.5e6, 0.7, curve, rho) == 0.0
    assert station_flow_m3_s(5e5, 2.5e6, 0.0, curve, rho) == 0.0
    # Stopped station with the suction side higher: the bypass passes the flow with no head gain.
    q = station_flow_m3_s(-5e5, 5e6, 0.0, curve, rho)
    assert q == pytest.approx(5e5 / 5e6, rel=1e-12)
    # Flow beyond the pumps' zero-head point also goes through the bypass (no throttling).
    q = station_flow_m3_s(-2e7, 5e6, 0.2, curve, rho)
    assert q == pytest.approx(2e7 / 5e6, rel=1e-12)
    assert curve.a0_m * 0.2**2 - curve.a1_s2_m5 * q**2 < 0.0
    # No head loss term: the quadratic degenerates to a linear law.
    flat = PumpCurve(a0_m=100.0, a1_s2_m5=0.0)
    q = station_flow_m3_s(0.0, 1e6, 1.0, flat, rho)
    assert q == pytest.approx(rho * G_M_S2 * 100.0 / 1e6, rel=1e-12)


def test_suction_cavitation_caps_the_station_at_the_inflow():
    curve = PumpCurve()
    st = PumpStationJunction(curve, 870.0, speed=0.8)
    pv = 0.3e5
    b = 2.56e6
    # Upstream C+ that cannot feed what the pumps would draw: suction at p_v, flow = what arrives.
    cp, cm = 2e5, 15e5
    res = st.solve(0.0, cp, b, cm, b, 0.0, 0.5, pv)
    assert res.p_up_pa == pv
    assert res.q_up_m3_s == pytest.approx((cp - pv) / b)
    assert res.q_dn_m3_s == pytest.approx(res.q_up_m3_s)
    assert res.cavity_m3 == 0.0
    # Liquid receding from the suction: check valve shut, a vapour pocket opens.
    res = st.solve(0.0, 0.1e5, b, cm, b, 0.0, 0.5, pv)
    assert res.q_dn_m3_s == 0.0 and res.cavity_m3 > 0.0
    # Flag-only mode keeps the liquid solution, below vapour pressure.
    res = st.solve(0.0, cp, b, cm, b, 0.0, 0.5, None)
    assert res.p_up_pa < pv


def test_grid_fits_the_cycle_by_adjusting_the_wave_speed():
    def z(x):
        return np.zeros_like(x)

    area = math.pi * 0.72**2 / 4
    g = build_grid([0.0, 1e5, 2e5], 1198.0, area, 870.0, z, MocConfig())
    assert g.reaches == (167, 167)
    assert g.dt_s == 0.5
    assert 2.0 / g.dt_s == 4
    # The default grid makes L/c = 167 s exactly, 0.033 % below the configured 1198 m/s.
    assert 2e5 / g.wave_speed_m_s[0] == pytest.approx(167.0, rel=1e-12)
    assert g.wave_speed_adjustment[0] == pytest.approx(200e3 / 167 / 1198 - 1, rel=1e-9)
    assert g.n_nodes == 336 and not g.interior[167] and not g.interior[168]
    with pytest.raises(ValueError, match="167"):
        build_grid([0.0, 1e5, 2e5], 1198.0, area, 870.0, z, MocConfig(reaches_per_section=100))
    free = build_grid([0.0, 1e5, 2e5], 1198.0, area, 870.0, z, MocConfig(reaches_per_section=100, sync_cycle_s=None))
    assert free.wave_speed_m_s == (1198.0, 1198.0)


def test_brunone_damps_faster_and_vanishes_in_steady_flow():
    d = math.sqrt(4 * AREA / math.pi)

    def friction(q):
        return friction_gradient_array_pa_m(q, 1e-6, d, 1e-5, RHO)

    g = _pipe()
    p_res = 20e5
    grad0 = float(friction(np.array([Q0]))[0])
    p0 = p_res - grad0 * g.x_m
    runs = {}
    for k in (0.0, 0.05):
        state = uniform_state(p0, Q0)
        # Steady flow: the unsteady term is zero, the state does not move.
        still = moc_step(g, state, [PressureBoundary(p_res), FlowBoundary(lambda t: Q0)], friction, k)
        assert np.max(np.abs(still.p_pa - p0)) < 1e-6 * p_res
        junctions = [PressureBoundary(p_res), FlowBoundary(lambda t: 0.0)]
        trace = []
        for _ in range(40 * N):
            state = moc_step(g, state, junctions, friction, k)
            trace.append(state.p_pa[-1])
        runs[k] = np.array(trace)
    # Amplitude of the valve-pressure swing over the last period.
    amp = {k: np.ptp(v[-4 * N :]) for k, v in runs.items()}
    assert amp[0.05] < 0.8 * amp[0.0]
    assert vardy_brunone_k(2.4e5) == pytest.approx(0.5 * math.sqrt(7.41 / 2.4e5 ** math.log10(14.3 / 2.4e5**0.05)))
    assert vardy_brunone_k(1000.0) == pytest.approx(0.5 * math.sqrt(0.00476))
