"""RLS (28)-(29) with its guards: convergence, freezing, covariance bounds, roll-back."""

import numpy as np
import pytest

from controller.mpc.rls import RecursiveLeastSquares


def _rls(theta0=0.8, **kw):
    args = dict(P0=10.0, forgetting=0.995, excitation_threshold=4e-3, trace_min=1.0, trace_max=1e3,
                theta_min=[0.5], theta_max=[0.999], max_step=0.05)
    args.update(kw)
    return RecursiveLeastSquares([theta0], **args)


def test_converges_on_a_synthetic_first_order_plant():
    """x(k) = a x(k-1) + b u(k-1) + v, a = 0.9311 (the line's pole), b known: the study's regression."""
    rng = np.random.default_rng(0)
    a_true, b = 0.9311, 0.035
    rls = _rls(0.85)
    x = 0.0
    for k in range(3000):
        u = 0.3 * np.sign(np.sin(2 * np.pi * k / 80.0))  # square wave: persistent excitation
        x_new = a_true * x + b * u + 1e-3 * rng.standard_normal()
        rls.update([x], x_new - b * u)
        x = x_new
    assert rls.theta[0] == pytest.approx(a_true, abs=2e-3)


def test_freezes_without_excitation():
    rls = _rls(0.9)
    theta, P = rls.theta.copy(), rls.P.copy()
    for k in range(500):
        res = rls.update([1e-3 * np.sin(k)], 0.5)  # |phi| < 4e-3 throughout, target far off
        assert not res.updated and res.reason == "no_excitation"
    np.testing.assert_array_equal(rls.theta, theta)
    np.testing.assert_array_equal(rls.P, P)  # no forgetting either: no wind-up


def test_noise_floor_raises_the_threshold():
    rls = _rls(0.9)
    assert rls.update([6e-3], 0.0, noise_floor=1e-2).reason == "no_excitation"
    assert rls.update([6e-3], 0.0).reason in ("updated", "step_too_large")


def test_learn_false_freezes():
    rls = _rls(0.9)
    res = rls.update([0.1], 0.0, learn=False)
    assert res.reason == "frozen" and rls.theta[0] == 0.9


def test_covariance_trace_stays_in_bounds():
    rls = _rls(0.9, trace_min=2.0, trace_max=50.0, max_step=1.0)
    rng = np.random.default_rng(3)
    for _ in range(3000):
        phi = 5e-3 * (1.0 + rng.random())
        rls.update([phi], 0.9 * phi + 1e-4 * rng.standard_normal())
        assert 2.0 - 1e-9 <= np.trace(rls.P) <= 50.0 + 1e-9
    # With rich excitation the trace hits the floor and stays there; without the floor it would go to 0.
    rls2 = _rls(0.9, trace_min=2.0, trace_max=50.0, max_step=1.0)
    for _ in range(3000):
        rls2.update([1.0], 0.9)
    assert np.trace(rls2.P) == pytest.approx(2.0)


def test_out_of_range_rolls_back_to_last_good():
    rls = _rls(0.9, P0=1e3, max_step=1.0)
    assert rls.update([0.01], 0.0092).updated  # a small, credible move
    good = rls.theta.copy()
    res = rls.update([0.01], 0.03)  # gain ~ 1/phi: would put a near 1.08, outside [0.5, 0.999]
    assert res.reason == "out_of_range"
    np.testing.assert_array_equal(rls.theta, good)


def test_step_too_large_rolls_back():
    rls = _rls(0.9, P0=1e3, max_step=0.01)
    res = rls.update([0.01], 0.0)  # would move a by about -0.08, inside the range but not credible
    assert res.reason == "step_too_large" and rls.theta[0] == 0.9
