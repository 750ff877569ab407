"""The cold start's viscosity: from the steady balance of the settling hold's measured flows.

A controller that starts without a saved state knows the oil only by the
datasheet (4e-6 m^2/s here). Taking over a line that runs a heavier oil, its
design model would be another oil's for minutes; the balance of the measured
flow and the held speeds gives the oil's viscosity within the hold.
"""

import math

import numpy as np
import pytest

from controller.base import ProcessValues
from controller.mpc.adaptive import AdaptiveMpc
from controller.mpc.design_model import viscosity_from_balance
from controller.mpc.settings import AdaptiveMpcSettings, MpcSettings
from controller.mpc.viscosity_seed import ViscositySeed
from oilline.config import PlantConfig
from oilline.hydraulics.line import Line
from oilline.hydraulics.steady import steady_point_for_flow
from plant_sim.model import LumpedPlant

CFG = PlantConfig()
LINE = Line.from_config(CFG)
DT = 2.0
OIL_M2_S = 6e-6
PLAUSIBLE = (1e-6, 1.6e-5)


def _steady_plant(nu=OIL_M2_S, flow=0.55):
    st = steady_point_for_flow(LINE, flow, nu)
    plant = LumpedPlant(CFG, flow_m3_s=flow, speeds=st.speeds)
    plant.set_viscosity(nu)
    return plant, st.speeds


def _pv(out, t, rng, sigma=0.005):
    return ProcessValues(t_s=t, flow_m3_s=out.flow_m3_s + sigma * rng.standard_normal(), speeds=out.speeds,
                         suction_bar=out.suction_bar, discharge_bar=out.discharge_bar,
                         route_pressure_bar=out.route_pressure_bar)


def _seed(samples=10, max_samples=10):
    return ViscositySeed(LINE, samples, max_samples, 2e-3, 2e-4, PLAUSIBLE)


def test_a_steady_window_gives_the_oils_viscosity_at_its_mean_flow():
    plant, speeds = _steady_plant()
    rng = np.random.default_rng(3)
    seed = _seed()
    got = []
    noisy = []
    for k in range(10):
        out = plant.step(speeds, DT)
        noisy.append(out.flow_m3_s + 0.005 * rng.standard_normal())
        got.append(seed.push(k * DT, noisy[-1], out.speeds))
    assert got[:-1] == [None] * 9 and seed.done
    # Exactly the balance at the window's mean (the flow noise of the mean, 1.6 l/s, is ~4 % of viscosity).
    assert seed.mean_flow_m3_s == pytest.approx(float(np.mean(noisy)), abs=1e-12)
    assert got[-1] == pytest.approx(viscosity_from_balance(LINE, float(np.mean(noisy)), speeds), rel=1e-9)
    assert got[-1] == pytest.approx(OIL_M2_S, rel=0.1)
    assert seed.push(20.0, 0.55, speeds) is None  # once: a done seed takes nothing more


def test_noise_free_the_balance_is_the_oils():
    plant, speeds = _steady_plant()
    seed = _seed()
    got = [seed.push(k * DT, plant.step(speeds, DT).flow_m3_s, speeds) for k in range(10)]
    assert got[-1] == pytest.approx(OIL_M2_S, rel=1e-3)


def test_a_gap_in_the_samples_is_a_gap_in_time_not_a_shorter_window():
    """A steady flow sampled with a gap is steady; a trend sampled with a gap is the same trend."""
    speeds = (0.85, 0.6)
    times = [0, 2, 4, 6, 8, 30, 32, 34, 36, 38]
    flat = _seed()
    assert [flat.push(t, 0.55, speeds) for t in times][-1] is not None
    # 1e-3 m3/s^2 rising: read on the true times it is a trend; numbered 0..9 it would look 2.6 times slower.
    rising = _seed()
    assert [rising.push(t, 0.55 + 1e-3 * t, speeds) for t in times] == [None] * 10


def test_moving_speeds_or_a_trending_flow_give_nothing_and_it_gives_up():
    plant, speeds = _steady_plant()
    seed = _seed()
    for k in range(10):  # the speeds ramp: not a steady window
        s = tuple(v + 0.001 * k for v in speeds)
        assert seed.push(k * DT, plant.step(s, DT).flow_m3_s, s) is None
    assert seed.done and math.isnan(seed.mean_flow_m3_s)
    # A flow that still rises after a speed step (noise-free, so any trend is one): also nothing.
    plant, speeds = _steady_plant()
    stepped = tuple(v + 0.02 for v in speeds)
    plant.step(stepped, DT)
    seed = _seed()
    out = [seed.push(k * DT, plant.step(stepped, DT).flow_m3_s, stepped) for k in range(10)]
    assert out == [None] * 10 and seed.done


def test_an_implausible_balance_is_not_taken():
    plant, speeds = _steady_plant()
    seed = ViscositySeed(LINE, 10, 10, 2e-3, 2e-4, (1e-6, 3e-6))  # 6e-6 lies outside
    assert all(seed.push(k * DT, plant.step(speeds, DT).flow_m3_s, speeds) is None for k in range(10))
    assert seed.done


@pytest.mark.parametrize("samples", [1, 2, 11])
def test_a_window_too_short_to_judge_or_longer_than_its_tries_is_refused(samples):
    with pytest.raises(ValueError, match="viscosity_seed_samples"):
        MpcSettings(viscosity_seed_samples=samples)
    assert MpcSettings(viscosity_seed_samples=0).viscosity_seed_samples == 0


def _take_over(settings, cycles, setpoint=0.55, seed=7):
    plant, speeds = _steady_plant()
    ctl = AdaptiveMpc(CFG, settings, DT)
    rng = np.random.default_rng(seed)
    applied, out = speeds, plant.outputs
    seeded_at = None
    for k in range(cycles):
        o = ctl.step(_pv(out, k * DT, rng), setpoint, applied)
        if o.diagnostics["relinearised"] == "viscosity_seed":
            seeded_at = k
        applied = o.speeds
        out = plant.step(applied, DT)
    return ctl, out, seeded_at


def test_a_cold_take_over_knows_the_oil_after_its_settling_hold():
    """The datasheet says 4e-6 m^2/s, the line runs 6e-6: at the end of the hold the estimate is the oil's,
    and the filter's flow the measured mean's."""
    ctl, out, seeded_at = _take_over(AdaptiveMpcSettings(), 12)
    assert seeded_at == 10  # the tenth update (the first cycle starts the filter), the last of the hold
    d = ctl.last_diagnostics
    assert d["viscosity_estimate_m2_s"] == pytest.approx(OIL_M2_S, rel=0.1)
    assert d["flow_estimate_m3_s"] == pytest.approx(out.flow_m3_s, abs=4e-3)
    # Without the seed the estimate is still the datasheet's at the same moment: the test can fail.
    off = AdaptiveMpcSettings(mpc=MpcSettings(viscosity_seed_samples=0))
    ctl0, _, never = _take_over(off, 12)
    assert never is None and ctl0.last_diagnostics["viscosity_estimate_m2_s"] < 4.4e-6


def test_the_seeded_state_is_a_fixed_point_of_the_new_model_away_from_its_operating_point():
    """Taking over at 0.55 m3/s with a setpoint of 0.60: the frame is the setpoint's, so the window's flow and
    speeds are off its operating point; the seeded disturbance holds that point where it is, and the steady
    flow the model expects (the viscosity estimate's input) is the window's mean."""
    settings = AdaptiveMpcSettings()
    plant, speeds = _steady_plant()
    ctl = AdaptiveMpc(CFG, settings, DT)
    rng = np.random.default_rng(11)
    out = plant.outputs
    for k in range(11):  # the hold: the speeds stay where they are; its last update seeds
        o = ctl.step(_pv(out, k * DT, rng), 0.60, speeds)
        if k < 10:
            assert o.speeds == pytest.approx(speeds, abs=1e-12)
            assert o.diagnostics["relinearised"] != "viscosity_seed"
        out = plant.step(speeds, DT)
    assert o.diagnostics["relinearised"] == "viscosity_seed"
    m, x = ctl.model, ctl.kf.x
    n = np.asarray(speeds)
    assert abs(float(x[0])) > 0.03 and float(np.max(np.abs(n - np.asarray(m.speeds)))) > 0.01
    assert m.predict(float(x[0]), n, n, float(x[1])) == pytest.approx(float(x[0]), abs=1e-12)
    q_ss = m.flow_m3_s + (float(m.b @ (n - np.asarray(m.speeds))) + float(x[1]) + m.c) / (1.0 - m.a)
    assert q_ss == pytest.approx(m.flow_m3_s + float(x[0]), abs=1e-12)
    assert m.flow_m3_s + float(x[0]) == pytest.approx(0.55, abs=3 * 0.005 / math.sqrt(10))
    # The flow state is as sure as the mean of the hold's samples, no surer.
    assert float(ctl.kf.P[0, 0]) <= float(ctl.kf.R[0, 0]) / 10 + 1e-15


def test_a_restart_mid_window_starts_a_fresh_window():
    """A line-up change restarts the filter: the samples of the old line-up are not mixed with the new."""
    plant, speeds = _steady_plant()
    ctl = AdaptiveMpc(CFG, AdaptiveMpcSettings(), DT)
    rng = np.random.default_rng(5)
    out = plant.outputs
    for k in range(5):
        ctl.step(_pv(out, k * DT, rng), 0.55, speeds)
        out = plant.step(speeds, DT)
    first = ctl._seed
    assert first is not None and not first.done
    ctl.restart()
    ctl.step(_pv(out, 10.0, rng), 0.55, speeds)
    assert ctl._seed is not None and ctl._seed is not first


def test_a_start_from_rest_is_not_seeded():
    """A filter that starts on a line at rest (a start-up follows, its speeds ramp) learns the oil by the
    low-pass, as before."""
    ctl = AdaptiveMpc(CFG, AdaptiveMpcSettings(), DT)
    pv = ProcessValues(t_s=0.0, flow_m3_s=0.0, speeds=(0.3, 0.0), suction_bar=(1.0, 5.0),
                       discharge_bar=(10.0, 5.0), route_pressure_bar=())
    ctl.track(pv, 0.55, (0.3, 0.0))
    assert ctl._seed is None and ctl.kf is not None


def test_a_take_over_that_tracks_its_first_cycle_is_seeded():
    """The control core lets every controller track the first cycle of a take-over before the one in
    command steps: the filter starts in ``track``, and the hold that follows still seeds it."""
    plant, speeds = _steady_plant()
    ctl = AdaptiveMpc(CFG, AdaptiveMpcSettings(), DT)
    rng = np.random.default_rng(7)
    out = plant.outputs
    ctl.track(_pv(out, 0.0, rng), 0.55, speeds)
    out = plant.step(speeds, DT)
    relins, applied = [], speeds
    for k in range(1, 12):
        o = ctl.step(_pv(out, k * DT, rng), 0.55, applied)
        relins.append(o.diagnostics["relinearised"])
        applied = o.speeds
        out = plant.step(applied, DT)
    assert "viscosity_seed" in relins
    assert ctl.last_diagnostics["viscosity_estimate_m2_s"] == pytest.approx(OIL_M2_S, rel=0.1)
