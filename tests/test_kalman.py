"""Kalman filter (22)-(25), the NIS monitor and the offset-free detectability check."""

import numpy as np
import pytest

from controller.mpc.design_model import study_single_input_model
from controller.mpc.kalman import (
    InnovationMonitor,
    KalmanFilter,
    chi2_quantile,
    offset_free_detectable,
)


def _filter():
    # A = [[a, 1], [0, 1]] (the study's structure), a = 1/2, B = [1, 0], C = [1, 0],
    # Q = diag(0.1, 0.01), R = 0.2, x0 = 0, P0 = I.
    return KalmanFilter([[0.5, 1.0], [0.0, 1.0]], [[1.0], [0.0]], [[1.0, 0.0]], np.diag([0.1, 0.01]), [[0.2]],
                        [0.0, 0.0], np.eye(2))


def test_two_steps_against_hand_computation():
    """Two predict/update steps worked out by hand (exact fractions, rounded here).

    Step 1, u = 1, y = 1.2:
      x- = [1, 0]; P- = A A^T + Q = [[1.35, 1], [1, 1.01]]
      S = 1.35 + 0.2 = 1.55; K = [1.35, 1] / 1.55 = [0.870968, 0.645161]; e = 0.2
      x+ = [1.174194, 0.129032]
      P+ = P- - K S K^T = [[0.174194, 0.129032], [0.129032, 0.364839]]
    Step 2, u = 0, y = 0.9:
      x- = [0.5 * 1.174194 + 0.129032, 0.129032] = [0.716129, 0.129032]
      P- = A P+ A^T + Q = [[0.637419, 0.429355], [0.429355, 0.374839]]
      S = 0.837419; e = 0.183871; K = [0.761171, 0.512712]; NIS = e^2 / S = 0.040372
      x+ = [0.856086, 0.223305]
      P+ = [[0.152234, 0.102542], [0.102542, 0.154703]]
    """
    kf = _filter()
    np.testing.assert_allclose(kf.predict([1.0]), [1.0, 0.0])
    np.testing.assert_allclose(kf.P, [[1.35, 1.0], [1.0, 1.01]], atol=1e-12)
    up = kf.update([1.2])
    np.testing.assert_allclose(up.gain.ravel(), [0.870968, 0.645161], atol=1e-6)
    np.testing.assert_allclose(kf.x, [1.174194, 0.129032], atol=1e-6)
    np.testing.assert_allclose(kf.P, [[0.174194, 0.129032], [0.129032, 0.364839]], atol=1e-6)
    np.testing.assert_allclose(kf.predict([0.0]), [0.716129, 0.129032], atol=1e-6)
    np.testing.assert_allclose(kf.P, [[0.637419, 0.429355], [0.429355, 0.374839]], atol=1e-6)
    up = kf.update([0.9])
    assert up.applied
    assert up.innovation[0] == pytest.approx(0.183871, abs=1e-6)
    assert up.innovation_cov[0, 0] == pytest.approx(0.837419, abs=1e-6)
    assert up.nis == pytest.approx(0.040372, abs=1e-6)
    np.testing.assert_allclose(kf.x, [0.856086, 0.223305], atol=1e-6)
    np.testing.assert_allclose(kf.P, [[0.152234, 0.102542], [0.102542, 0.154703]], atol=1e-6)


def test_gated_sample_changes_nothing():
    kf = _filter()
    kf.predict([1.0])
    x, P = kf.x.copy(), kf.P.copy()
    up = kf.update([50.0], gate=16.0)
    assert not up.applied and up.nis > 16.0
    np.testing.assert_array_equal(kf.x, x)
    np.testing.assert_array_equal(kf.P, P)


def test_joseph_form_stays_symmetric_positive_over_many_steps():
    rng = np.random.default_rng(0)
    A, B, C = study_single_input_model()
    kf = KalmanFilter(A, B, C, np.diag([1e-8, 1e-9]), [[2.5e-5]], [0.0, 0.0], np.diag([1e-2, 1e-2]))
    for _ in range(5000):
        kf.predict([0.0])
        kf.update([0.005 * rng.standard_normal()])
    assert np.allclose(kf.P, kf.P.T, atol=0)
    assert np.all(np.linalg.eigvalsh(kf.P) > 0.0)


def test_consistent_filter_has_mean_nis_one():
    """On data from its own model the NIS is chi-square(1): mean 1 within sampling error."""
    rng = np.random.default_rng(1)
    A, B, C = study_single_input_model()
    Q, R = np.diag([1e-6, 1e-7]), 2.5e-5
    kf = KalmanFilter(A, B, C, Q, [[R]], [0.0, 0.0], np.diag([1e-4, 1e-4]))
    x = np.zeros(2)
    nis = []
    for k in range(6000):
        x = A @ x + rng.multivariate_normal([0.0, 0.0], Q)
        kf.predict([0.0])
        up = kf.update(C @ x + np.sqrt(R) * rng.standard_normal())
        if k > 200:
            nis.append(up.nis)
    assert np.mean(nis) == pytest.approx(1.0, abs=0.06)


def test_transform_moves_state_and_covariance():
    kf = _filter()
    T = np.array([[1.0, 0.0], [0.3, 1.0]])
    kf.transform(T, [0.5, -0.1])
    np.testing.assert_allclose(kf.x, [0.5, -0.1])
    np.testing.assert_allclose(kf.P, T @ T.T)


@pytest.mark.parametrize("p, dof, expected", [(0.95, 10, 18.307), (0.999, 30, 59.703), (0.99, 5, 15.086)])
def test_chi2_quantile(p, dof, expected):
    # Reference values from standard chi-square tables.
    assert chi2_quantile(p, dof) == pytest.approx(expected, rel=0.01)


def test_monitor_flags_a_biased_innovation_not_white_noise():
    rng = np.random.default_rng(2)
    mon = InnovationMonitor(window=20, probability=0.999999)
    for _ in range(2000):
        mon.push(rng.standard_normal() ** 2)
        assert not mon.fault
    # A meter bias of 3 sigma: NIS about 10 per sample.
    for _ in range(10):
        mon.push((3.0 + rng.standard_normal()) ** 2)
    assert mon.fault


def test_offset_free_detectability():
    A, _, C = study_single_input_model()
    assert offset_free_detectable(A, C, 1)
    # A disturbance that enters neither the state nor the output cannot be estimated.
    assert not offset_free_detectable([[0.9, 0.0], [0.0, 1.0]], [[1.0, 0.0]], 1)
    # An integrating plant (a = 1) with an output disturbance: rank [[I - A, 0], [C, C_d]] = 1 < 2.
    assert not offset_free_detectable([[1.0, 0.0], [0.0, 1.0]], [[1.0, 1.0]], 1)
