"""Analytical redundancy: the line model against the plant, and each transmitter fault found by the others.

The model is checked against the lumped plant (two ways of computing the same
pressures and flows must agree to round-off, steady or accelerating); the
detector is run on noisy readings of that plant, with a fault of each kind on
each transmitter, and on clean runs that must raise nothing.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.redundancy import LineObservationModel, Reconciler, _kind
from controller.settings import RedundancySettings
from oilline.config import PipelineConfig, PlantConfig, PumpCurve, Station
from oilline.hydraulics.line import Line
from oilline.hydraulics.steady import steady_flow, steady_point_for_flow
from oilline.signals import HEAD_FLOW
from plant_sim.model import LumpedPlant
from plant_sim.sensors import true_signals

CFG = PlantConfig()
THREE_STATION_SPEEDS = (0.9, 0.7, 0.7)
"""A packed three-station line: 0.595 m3/s, suctions 11.6 and 9.6 bar, every limit held."""
SIGMA = {"flow": 0.005, "pressure": 0.02}


def _steady_plant(cfg: PlantConfig = CFG, flow: float = 0.55) -> LumpedPlant:
    line = Line.from_config(cfg)
    if len(cfg.pipeline.stations) == 2:
        speeds = steady_point_for_flow(line, flow, cfg.pipeline.viscosity_m2_s).speeds
    else:
        speeds = THREE_STATION_SPEEDS
    return LumpedPlant(cfg, flow_m3_s=steady_flow(line, speeds, cfg.pipeline.viscosity_m2_s), speeds=speeds)


def _noisy(true: dict[str, float], rng: np.random.Generator) -> dict[str, float]:
    out = {}
    for tag, v in true.items():
        sigma = SIGMA["flow"] if tag.endswith("_m3_s") else SIGMA["pressure"] if tag.endswith("_bar") else 0.0
        out[tag] = v + sigma * rng.standard_normal()
    return out


def _run(cfg: PlantConfig, cycles: int, seed: int, fault=None, viscosity_jump_cycle: int | None = None):
    """Steady plant, noisy readings, an optional fault ``(tag, kind, magnitude, from_s)``; every reconciliation."""
    plant = _steady_plant(cfg)
    rec = Reconciler(cfg.pipeline, RedundancySettings(), 2.0)
    rng = np.random.default_rng(seed)
    speeds = plant.outputs.speeds
    out = []
    for k in range(cycles):
        t = 2.0 * k
        if k == viscosity_jump_cycle:
            plant.set_viscosity(cfg.pipeline.viscosity_m2_s * 1.375)
        o = plant.step(speeds, 2.0)
        values = _noisy(true_signals(o, cfg.pipeline), rng)
        if fault is not None and t >= fault[3]:
            tag, kind, mag, t0 = fault
            values[tag] += mag if kind == "bias" else mag * (t - t0)
        out.append(rec.update(values, frozenset(values), frozenset(), o.speeds, o.running, t))
    return rec, out


@pytest.mark.parametrize("speeds", [(0.83, 0.52), (0.9, 0.7), (0.6, 0.0)])
def test_the_line_model_reproduces_the_lumped_plant_steady_and_accelerating(speeds):
    running = tuple(n > 0.0 for n in speeds)
    line = Line.from_config(CFG)
    plant = LumpedPlant(CFG, flow_m3_s=steady_flow(line, speeds, 4e-6) * 0.8, speeds=speeds)
    for _ in range(3):  # the column accelerates: friction and inertia both in the gradient
        out = plant.step(speeds, 2.0)
    true = true_signals(out, CFG.pipeline)
    model = LineObservationModel(CFG.pipeline)
    # theta from the plant's state: the uniform gradient is (sum of rises - static) / L.
    rises, _ = model.rises_bar(out.flow_m3_s, out.speeds, running)
    static = line.static_back_pressure_pa / 1e5
    grad = (float(np.sum(rises)) - static) / CFG.pipeline.length_km
    theta = np.array([out.flow_m3_s, CFG.pipeline.inlet_pressure_bar, grad, grad])
    pred, _ = model.predict(theta, out.speeds, running)
    for tag, v in zip(model.tags, pred, strict=True):
        assert v == pytest.approx(true[tag], abs=1e-9), tag
    profile = model.pressure_profile_bar(theta, out.speeds, running, out.profile.x_km)
    assert np.allclose(profile, out.profile.pressure_bar, atol=1e-9)


def test_the_fit_recovers_the_state_from_noisy_transmitters():
    rec, out = _run(CFG, 60, seed=4)
    q_true = _steady_plant().outputs.flow_m3_s
    last = out[-1]
    assert last.determinate and last.detecting and not last.excluded
    # Eight transmitters and the pump curves: the flow is known far better than one meter's 5 l/s.
    assert last.flow_sigma_m3_s < 0.0015
    assert abs(last.flow_m3_s - q_true) < 4 * last.flow_sigma_m3_s


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_clean_line_raises_no_alarm_in_three_hours_with_a_viscosity_jump(seed):
    rec, out = _run(CFG, 5400, seed=seed, viscosity_jump_cycle=2700)
    assert not any(r.excluded for r in out)
    assert not rec.unisolable


FAULTS = [
    ("flow_m3_s", "bias", -0.02), ("flow_m3_s", "bias", 0.02), ("flow_m3_s", "drift", 1e-4),
    ("flow_m3_s", "drift", -1e-4), (HEAD_FLOW, "bias", 0.02), (HEAD_FLOW, "drift", -1e-4),
    ("nps1_suction_pressure_bar", "bias", 0.3), ("nps1_discharge_pressure_bar", "bias", -0.3),
    ("nps2_suction_pressure_bar", "bias", 3.0), ("nps2_suction_pressure_bar", "bias", -0.3),
    ("nps2_suction_pressure_bar", "drift", -0.005), ("nps2_discharge_pressure_bar", "drift", 0.005),
    ("route_76km_pressure_bar", "bias", -0.3), ("route_76km_pressure_bar", "drift", 0.005),
    ("tank_pressure_bar", "bias", 0.3), ("tank_pressure_bar", "drift", -0.005),
]


@pytest.mark.parametrize(("tag", "kind", "magnitude"), FAULTS)
def test_each_transmitter_fault_is_found_named_and_kept_out(tag, kind, magnitude):
    rec, out = _run(CFG, 600, seed=7, fault=(tag, kind, magnitude, 200.0))
    flagged = [(2.0 * k, r.excluded) for k, r in enumerate(out) if r.excluded]
    assert flagged, "never detected"
    t_first, first = flagged[0]
    assert list(first) == [tag]  # the right one, and only it
    assert 200.0 <= t_first <= 200.0 + (90.0 if kind == "drift" else 40.0)
    assert list(out[-1].excluded) == [tag]
    assert out[-1].excluded[tag].reason == kind  # a drift may first look like a bias; named by the end
    # The line goes on from the others: the faulty transmitter's reconciled value is the truth.
    truth = true_signals(_steady_plant().outputs, CFG.pipeline)[tag]
    sigma = SIGMA["flow"] if tag.endswith("_m3_s") else SIGMA["pressure"]
    assert abs(out[-1].estimates[tag] - truth) < 3 * sigma


def test_a_fault_that_clears_is_taken_back_a_small_steady_bias_is_not():
    cfg = CFG
    plant = _steady_plant(cfg)
    rng = np.random.default_rng(5)
    rec = Reconciler(cfg.pipeline, RedundancySettings(), 2.0)
    speeds = plant.outputs.speeds
    state = []
    for k in range(400):
        o = plant.step(speeds, 2.0)
        v = _noisy(true_signals(o, cfg.pipeline), rng)
        if 100 <= k < 200:
            v["route_76km_pressure_bar"] += 0.5  # a fault that ends at cycle 200
        if k >= 100:
            v["tank_pressure_bar"] += 0.06  # 3 sigma, for good
        state.append(set(rec.update(v, frozenset(v), frozenset(), o.speeds, o.running, 2.0 * k).excluded))
    assert "route_76km_pressure_bar" in state[199]
    assert "route_76km_pressure_bar" not in state[-1]
    back = next(k for k in range(200, 400) if "route_76km_pressure_bar" not in state[k])
    assert back <= 200 + RedundancySettings().readmit_cycles + 5
    assert "tank_pressure_bar" in state[-1]


def test_two_meters_that_disagree_with_no_pump_to_tell_are_reported_not_excluded():
    # The line at rest with both stations stopped: the pump curves say nothing about the flow, so a
    # difference between the meters cannot be blamed on either of them.
    rec = Reconciler(CFG.pipeline, RedundancySettings(), 2.0)
    rng = np.random.default_rng(2)
    plant = LumpedPlant(CFG, flow_m3_s=0.0, speeds=(0.0, 0.0))
    for k in range(200):
        o = plant.step((0.0, 0.0), 2.0)
        v = _noisy(true_signals(o, CFG.pipeline), rng)
        v["flow_m3_s"] += 0.05
        r = rec.update(v, frozenset(v), frozenset(), o.speeds, (False, False), 2.0 * k)
        assert not r.excluded
    assert rec.unisolable


def _three_station_config() -> PlantConfig:
    pipe = PipelineConfig(
        length_km=300.0,
        route_points_km=(50.0, 240.0),
        stations=(
            Station(name="A", position_km=0.0, pump=PumpCurve()),
            Station(name="B", position_km=100.0, suction_pressure_min_bar=6.0, pump=PumpCurve()),
            Station(name="C", position_km=200.0, suction_pressure_min_bar=6.0, pump=PumpCurve(a0_m=400.0)),
        ),
    )
    return PlantConfig(pipeline=pipe)


def test_a_three_station_line_is_reconciled_and_its_middle_station_checked():
    cfg = _three_station_config()
    plant = _steady_plant(cfg)
    assert min(plant.outputs.suction_bar[1:]) > 5.0 and plant.outputs.min_line_bar > 2.0
    model = LineObservationModel(cfg.pipeline)
    assert model.n_unknowns == 5 and len(model.tags) == 2 + 2 * 3 + 2 + 1
    rec, out = _run(cfg, 400, seed=3, fault=("b_suction_pressure_bar", "bias", -0.4, 200.0))
    assert not any(r.excluded for r in out[:100])
    assert list(out[-1].excluded) == ["b_suction_pressure_bar"]
    truth = true_signals(plant.outputs, cfg.pipeline)
    for tag in ("b_suction_pressure_bar", "c_discharge_pressure_bar", "route_240km_pressure_bar"):
        assert out[-1].estimates[tag] == pytest.approx(truth[tag], abs=0.1)


def test_bias_and_drift_are_told_apart_by_their_shape():
    rng = np.random.default_rng(0)
    noise = 0.02 * rng.standard_normal(150)
    t = np.arange(150, dtype=float)
    step = np.where(t >= 50, 0.3, 0.0) + noise
    ramp = np.where(t >= 50, 0.004 * (t - 50), 0.0) + noise
    assert _kind(step, 0.02) == "bias"
    assert _kind(ramp, 0.02) == "drift"
    assert _kind(np.full(150, 0.3) + noise, 0.02) == "bias"
    assert _kind(0.004 * t + noise, 0.02) == "drift"
    assert _kind(noise[:5], 0.02) == "bias" and math.isfinite(float(np.sum(noise)))
