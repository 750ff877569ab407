"""Metric functions on synthetic signals with known integrals."""

import math

import numpy as np
import pytest

from oilpipe import metrics as m


def test_integrals_of_a_constant_error():
    dt = 2.0
    t = np.arange(0.0, 100.0, dt)
    e = np.full_like(t, -0.01)
    r = m.error_integrals(t, e, dt, 0.0)
    assert r["iae_m3"] == pytest.approx(1.0)  # 0.01 m3/s for 100 s
    assert r["ise_m6_s"] == pytest.approx(1e-4 * 100.0)
    # sum t |e| dt with zero-order hold: 0.01 * dt * sum(t) = 0.01 * 2 * (0 + 2 + ... + 98)
    assert r["itae_m3_s"] == pytest.approx(0.01 * 2.0 * sum(range(0, 100, 2)))


def test_integrals_of_a_sine_converge_to_the_analytic_values():
    dt = 0.001
    t = np.arange(0.0, 2 * math.pi, dt)
    r = m.error_integrals(t, np.sin(t), dt, 0.0)
    assert r["iae_m3"] == pytest.approx(4.0, rel=1e-3)
    assert r["ise_m6_s"] == pytest.approx(math.pi, rel=1e-3)


def test_band_overshoot_and_settling():
    dt = 1.0
    t = np.arange(0.0, 20.0, dt)
    sp = np.full_like(t, 1.0)
    flow = np.where(t < 5, 1.05, 1.0)  # 5 % high for 5 s, then on the setpoint
    flow[8] = 1.03  # one more excursion at t = 8
    e = flow - sp
    assert m.time_outside_band_s(e, sp, 0.02, dt) == 6.0
    assert m.overshoot_pct(flow, sp) == pytest.approx(5.0)
    assert m.settling_time_s(t, e, sp, 0.02, 0.0) == 9.0
    assert m.settling_time_s(t, np.full_like(t, 0.1), sp, 0.02, 0.0) is None
    assert m.overshoot_pct(np.full(3, 0.9), np.ones(3)) == 0.0
    # A step down: the approach from above is no overshoot, an undershoot after reaching it is.
    sp = np.array([1.0, 1.0, 0.8, 0.8, 0.8, 0.8])
    q = np.array([1.0, 1.0, 0.95, 0.85, 0.78, 0.8])
    assert m.overshoot_pct(q, sp) == pytest.approx(2.5)


def test_k_dist_and_rate_and_percentiles():
    assert m.k_dist(np.array([0.001, -0.004, 0.002]), -0.0123) == pytest.approx(0.004 / 0.0123)
    assert m.k_dist(np.array([]), 1.0) is None
    assert m.max_rate(np.array([1.0, 2.0, 0.0]), 2.0).tolist() == [0.0, 0.5, 1.0]
    p = m.percentiles_ms(list(range(1, 101)))
    assert p["max"] == 100 and p["p50"] == pytest.approx(50.5)


def test_response_time_of_a_first_order_step():
    tau = 20.0
    t = np.arange(0.0, 2000.0, 1.0)
    s = np.where(t < 1000.0, 0.0, 1.0 - np.exp(-(t - 1000.0) / tau))
    # 90 % of a first-order step is reached after tau ln 10.
    assert m.response_time_s(t, s, 1000.0, 300.0) == pytest.approx(tau * math.log(10.0), abs=1.0)
