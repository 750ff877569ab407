"""The meter noise learned from the innovations (issue 12): bounded, convergent, blind to a bias; in closed
loop, no handover at any flow-meter noise of 0.002-0.012 m3/s, and a real fault still found."""

from __future__ import annotations

import numpy as np
import pytest

from controller.mpc.kalman import NoiseEstimator
from controller.settings import load_controller_settings
from oilline.config import load_plant_config
from oilline.scenarios import (
    ModeEvent,
    NoiseConfig,
    Scenario,
    SensorFaultEvent,
    SetpointStep,
    ViscosityStep,
)
from oilpipe.study import evaluate, run_scenario

NOMINAL = 0.005**2


def _feed(est: NoiseEstimator, sigma: float, n: int, seed: int = 3, mean: float = 0.0, prior: float = 0.0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        est.update([mean + sigma * rng.standard_normal()], [prior])


def test_unknown_noise_is_taken_high_then_the_estimate_converges():
    est = NoiseEstimator([NOMINAL], window=300, warmup=60, early=10, sigma_ratio_max=3.0)
    # Before any sample the meter is trusted least: its first samples must not drive the pumps.
    assert est.R[0] == pytest.approx(NOMINAL * 9.0)
    _feed(est, 0.010, 9)
    assert est.R[0] == pytest.approx(NOMINAL * 9.0)
    _feed(est, 0.010, 50, seed=9)
    assert not est.learned[0]  # the fault test still judges against a confidence bound
    assert NOMINAL < est.R[0] < NOMINAL * 9.0
    _feed(est, 0.010, 3000, seed=4)
    assert est.learned[0]
    # var(e) - H P H^T -> R: here with a prior variance of 0 the estimate is the innovation variance.
    assert est.estimate[0] == pytest.approx(0.010**2, rel=0.2)
    # Beyond the dead band the ratio less (b - 1): continuous at the band's edge, and close to the estimate.
    ratio = est.estimate[0] / NOMINAL
    assert est.R[0] == pytest.approx(NOMINAL * (ratio - (est.dead_band - 1.0)), rel=1e-12)


def test_the_prior_variance_is_taken_off():
    est = NoiseEstimator([NOMINAL], window=400, warmup=60)
    prior = 0.006**2
    _feed(est, float(np.sqrt(0.008**2 + prior)), 4000, prior=prior)
    assert est.estimate[0] == pytest.approx(0.008**2, rel=0.2)


def test_inside_the_dead_band_the_nominal_stays():
    est = NoiseEstimator([NOMINAL], window=300, warmup=60, dead_band=1.5)
    _feed(est, 0.0055, 3000)  # variance ratio 1.21 < 1.5
    assert est.R[0] == NOMINAL


def test_bounded_both_ways():
    loud = NoiseEstimator([NOMINAL], window=200, warmup=60, sigma_ratio_min=0.33, sigma_ratio_max=3.0)
    _feed(loud, 0.05, 3000)  # ten times the nominal sigma
    assert loud.R[0] == pytest.approx(NOMINAL * 3.0**2, rel=1e-9)
    quiet = NoiseEstimator([NOMINAL], window=200, warmup=60, sigma_ratio_min=0.33, sigma_ratio_max=3.0)
    _feed(quiet, 1e-5, 3000)
    # The estimate's floor is 0.33 sigma; through the dead band's rule the filter never trusts a meter blindly.
    assert quiet.estimate[0] == pytest.approx(NOMINAL * 0.33**2, rel=1e-9)
    assert NOMINAL * 0.33**2 <= quiet.R[0] < NOMINAL


def test_the_fault_test_variance_adapts_at_once_and_keeps_its_bounds():
    est = NoiseEstimator([NOMINAL], window=300, warmup=60, sigma_ratio_max=3.0)
    assert est.test_variance()[0] == pytest.approx(NOMINAL * 9.0)  # no samples: the upper limit
    _feed(est, 0.012, 20)
    early = est.test_variance()[0]
    # An upper confidence bound of 20 samples: above the true variance, within the limits.
    assert 0.012**2 < early <= NOMINAL * 9.0
    _feed(est, 0.012, 2000, seed=8)
    assert est.test_variance()[0] == pytest.approx(est.estimate[0], rel=1e-12)
    assert est.test_variance()[0] == pytest.approx(0.012**2, rel=0.2)
    quiet = NoiseEstimator([NOMINAL], window=300, warmup=60)
    _feed(quiet, 0.001, 2000)
    assert quiet.test_variance()[0] == NOMINAL  # never touchier than the datasheet
    loud = NoiseEstimator([NOMINAL], window=300, warmup=60, sigma_ratio_max=3.0)
    _feed(loud, 0.05, 2000)
    assert loud.test_variance()[0] == pytest.approx(NOMINAL * 9.0)  # noisier than 3 sigma: a fault


def test_a_bias_still_shows_in_the_early_test_variance():
    est = NoiseEstimator([NOMINAL], window=300, warmup=60)
    _feed(est, 0.005, 30, mean=0.1)
    # The spread about the mean, not the mean: a 0.1 offset is 20 nominal sigmas and stays one.
    assert 0.1**2 / est.test_variance()[0] > 100.0


def test_a_bias_is_a_mean_not_noise():
    est = NoiseEstimator([NOMINAL], window=300, warmup=60)
    _feed(est, 0.005, 3000, mean=0.08)  # a constant offset 16 sigma wide
    assert est.estimate[0] == pytest.approx(0.005**2, rel=0.25)
    assert est.R[0] == NOMINAL


def test_non_finite_innovations_are_skipped_and_reset_forgets():
    est = NoiseEstimator([NOMINAL, 0.02**2], window=300, warmup=10)
    rng = np.random.default_rng(2)
    for _ in range(20):
        est.update([float("nan"), 0.1 * rng.standard_normal()], [0.0, 0.0])
    assert not est.learned[0] and est.learned[1]
    assert est.R[0] == pytest.approx(NOMINAL * 9.0) and est.R[1] > 0.02**2
    est.reset()
    assert not est.learned.any() and est.estimate.tolist() == [NOMINAL, 0.02**2]


# ---------------------------------------------------------------- closed loop (the study's plant)

PLANT = load_plant_config()
SETTINGS = load_controller_settings()


def _steady(flow_sigma: float, pressure_sigma: float = 0.02, events=(), seed: int = 5,
            duration_s: float = 1200.0) -> Scenario:
    return Scenario(name="noise", duration_s=duration_s, start_from_rest=False, startup_s=0.0,
                    setpoint=(SetpointStep(t_s=0.0, flow_m3_s=0.55),), viscosity=(ViscosityStep(t_s=0.0, m2_s=4e-6),),
                    noise=NoiseConfig(flow_sigma_m3_s=flow_sigma, pressure_sigma_bar=pressure_sigma, seed=seed),
                    events=tuple(events))


def _handovers(rec) -> list[dict]:
    return [tr for tr in rec.transitions if {tr["from"], tr["to"]} == {"Auto", "Fallback"}]


@pytest.mark.parametrize("flow_sigma, pressure_sigma, seed",
                         [(0.002, 0.005, 5), (0.008, 0.02, 5), (0.012, 0.05, 5), (0.012, 0.05, 6), (0.010, 0.03, 6)])
def test_no_handover_at_any_meter_noise(flow_sigma, pressure_sigma, seed):
    sc = _steady(flow_sigma, pressure_sigma, seed=seed)
    mpc = run_scenario(sc, PLANT, SETTINGS, "mpc")
    assert _handovers(mpc) == [], mpc.transitions
    assert evaluate(mpc)["limit_violation_cycles"] == 0
    # The true flow stays inside +-2 % (0.011 m3/s): the noise does not reach the pumps.
    err = np.abs(mpc.column("flow_true_m3_s") - 0.55)
    assert err.max() < 0.011


def test_the_issue_case_the_mpc_at_or_below_the_pid():
    """Flow-meter noise 0.008 m3/s: 39 handovers and an MPC worse than the PID before the estimator learned it."""
    sc = _steady(0.008, 0.02, duration_s=2400.0)
    mpc, pid = (evaluate(run_scenario(sc, PLANT, SETTINGS, c)) for c in ("mpc", "pid"))
    assert mpc["fallback_cycles"] == 0
    assert mpc["iae_m3"] <= pid["iae_m3"], (mpc["iae_m3"], pid["iae_m3"])


def test_a_real_fault_is_still_found_at_the_highest_noise():
    """The issue-11 reproduction (a meter reading low by 0.15 m3/s) at the top of the noise range."""
    sc = _steady(0.012, 0.05, events=[SensorFaultEvent(t_s=600.0, tag="flow_m3_s", fault="bias", magnitude=-0.15)])
    for name in ("mpc", "pid"):
        rec = run_scenario(sc, PLANT, SETTINGS, name)
        m = evaluate(rec)
        assert m["limit_violation_cycles"] == 0, name
        assert any(f.startswith("flow_m3_s:") for f in m["sensor_faults_flagged"]), (name, m["sensor_faults_flagged"])
        verdict = [r["verdict_flow_m3_s"] for r in rec.rows]
        t = rec.column("t_s")
        flagged = [tt for tt, v in zip(t, verdict, strict=True) if v != "ok"]
        assert flagged and flagged[0] >= 600.0 and flagged[0] < 700.0, (name, flagged[:3])
        # The line is not stopped for it: the flow stays inside the band after the fault was handled.
        late = t > 900.0
        assert np.abs(rec.column("flow_true_m3_s")[late] - 0.55).max() < 0.011 * 2, name


@pytest.mark.parametrize("flow_sigma", [0.002, 0.008, 0.012])
def test_a_handover_moves_the_true_flow_less_than_the_meter_noise_band(flow_sigma):
    """Auto -> Fallback -> Auto -> Manual -> Auto by operator requests at a steady 0.55 m3/s: in the 2 min after
    each handover the plant's true flow stays within the meter's noise band (2 sigma) of its mean over the
    2 min before it, whatever the noise: the incoming controller starts from the applied speeds and the
    filtered estimate, not from one noisy sample. (A restored state: tests/test_service_faults.py.)"""
    times = (600.0, 1200.0, 1800.0, 2400.0)
    sc = _steady(flow_sigma, events=[ModeEvent(t_s=t, mode=m) for t, m in zip(
        times, ("fallback", "auto", "manual", "auto"), strict=True)], duration_s=2600.0)
    rec = run_scenario(sc, PLANT, SETTINGS, "mpc")
    got = [(tr["t_s"], tr["from"], tr["to"]) for tr in rec.transitions if tr["t_s"] > 0.0]
    assert got == [(600.0, "Auto", "Fallback"), (1200.0, "Fallback", "Auto"), (1800.0, "Auto", "Manual"),
                   (2400.0, "Manual", "Auto")], rec.transitions
    t, q = rec.column("t_s"), rec.column("flow_true_m3_s")
    for th in times:
        ref = q[(t >= th - 120.0) & (t < th)].mean()
        excursion = np.abs(q[(t >= th) & (t < th + 120.0)] - ref).max()
        assert excursion < 2.0 * flow_sigma, (th, excursion)


def test_no_return_to_auto_while_the_mpc_filter_still_faults():
    """Campaign seed 4, run 35 (the oil thins from 7.60e-6 to 3.06e-6 m2/s, meter noise 0.0026 m3/s): the
    MPC's innovation test hands over to the PID after the jump. The return counted only the measurements'
    health, so the MPC came back while its own filter still faulted and handed over again: four handovers
    that no fault caused. The return now waits for the filter too: one handover out, one back."""
    from oilpipe.campaign import judge, sample_scenario

    settings = SETTINGS.model_copy(update={"lineup": SETTINGS.lineup.model_copy(update={"mode": "auto"})})
    sc = sample_scenario(4, 35)
    rec = run_scenario(sc, PLANT, settings, "mpc")
    handovers = [(tr["from"], tr["to"], tr["reason"]) for tr in _handovers(rec)]
    assert [h[:2] for h in handovers] == [("Auto", "Fallback"), ("Fallback", "Auto")], rec.transitions
    assert handovers[0][2] == "estimator innovation out of bounds"
    verdict = judge(sc, rec, evaluate(rec), feasible=True)
    assert verdict["limit_violation_cycles"] == 0
    assert verdict["pass_handovers"], verdict
