"""The last word: whatever a controller proposes, the plant's true state keeps every limit.

A "controller" here proposes random or extreme speeds every cycle; the
safety layer stands between it and the lumped plant (no station PLC behind
it, so nothing else could save the line), fed by the validator's reconciled
state from noisy transmitters, some of them faulty. Judged on the plant's
true outputs, never on what the layer believes.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.safety import SpeedLimits, clamp_speeds
from controller.safety_layer import SafetyLayer
from controller.settings import SafetySettings, ValidationSettings
from controller.validation import Validator
from oilline.config import PipelineConfig, PlantConfig, PumpCurve, Station
from oilline.hydraulics.line import Line
from oilline.hydraulics.steady import steady_flow, steady_point_for_flow
from plant_sim.model import LumpedPlant
from plant_sim.sensors import true_signals

CFG = PlantConfig()


def _noisy(true: dict[str, float], rng: np.random.Generator) -> dict[str, float]:
    return {k: v + (0.005 if k.endswith("_m3_s") else 0.02 if k.endswith("_bar") else 0.0) * rng.standard_normal()
            for k, v in true.items()}


def _violations(cfg: PlantConfig, out, prev_discharge, dt: float) -> list[str]:
    """The limits the plant's true state breaks now (a tiny tolerance for round-off)."""
    lim = cfg.limits
    bad = []
    for k, st in enumerate(cfg.pipeline.stations):
        if not out.running[k]:
            continue
        if out.discharge_bar[k] > lim.pressure_max_bar + 1e-6:
            bad.append(f"{st.name} discharge {out.discharge_bar[k]:.2f}")
        if out.discharge_bar[k] - out.suction_bar[k] > lim.station_dp_max_mpa * 10 + 1e-6:
            bad.append(f"{st.name} dP {out.discharge_bar[k] - out.suction_bar[k]:.2f}")
        if st.suction_pressure_min_bar is not None and out.suction_bar[k] < st.suction_pressure_min_bar - 1e-6:
            bad.append(f"{st.name} suction {out.suction_bar[k]:.2f}")
        if prev_discharge is not None and abs(out.discharge_bar[k] - prev_discharge[k]) / dt > lim.pressure_rate_max_bar_s + 1e-6:
            bad.append(f"{st.name} discharge rate")
    if out.min_line_bar < lim.line_pressure_min_bar - 1e-6:
        bad.append(f"line {out.min_line_bar:.2f} at {out.min_line_x_km} km")
    if out.max_pressure_bar > lim.pressure_max_bar + 1e-6:
        bad.append(f"line max {out.max_pressure_bar:.2f}")
    return bad


def _chaos(cfg: PlantConfig, start_speeds, propose, cycles: int, seed: int, fault=None):
    """Run ``propose(k, applied, rng)`` through the safety layer against the plant; the truth per cycle."""
    dt = 2.0
    line = Line.from_config(cfg)
    nu = cfg.pipeline.viscosity_m2_s
    plant = LumpedPlant(cfg, flow_m3_s=steady_flow(line, start_speeds, nu), speeds=start_speeds)
    validator = Validator(cfg.pipeline, ValidationSettings(), cycle_s=dt)
    layer = SafetyLayer(cfg, SafetySettings(), dt)
    limits = SpeedLimits(cfg, dt)
    rng = np.random.default_rng(seed)
    applied = tuple(start_speeds)
    on = tuple(True for _ in start_speeds)
    out = plant.outputs
    prev_discharge = None
    broken, decisions = [], []
    for k in range(cycles):
        readings = _noisy(true_signals(out, cfg.pipeline), rng)
        if fault is not None:
            readings = fault(k, readings)
        verdict = validator.validate(readings, k * dt)
        view = layer.observe(verdict.reconciliation, verdict.values, verdict.pv.bad, verdict.pv.speeds,
                             verdict.pv.running, k * dt)
        boxed = clamp_speeds(propose(k, applied, rng), applied, limits, on)
        decision = layer.enforce(boxed, applied, on, view, phase="operation")
        decisions.append(decision)
        applied = decision.speeds
        prev_discharge = out.discharge_bar
        out = plant.step(applied, dt)
        broken += [(k, b) for b in _violations(cfg, out, prev_discharge, dt)]
    return broken, decisions, out


START = steady_point_for_flow(Line.from_config(CFG), 0.55, 4e-6).speeds


@pytest.mark.parametrize("seed", [1, 2])
def test_random_speeds_every_cycle_never_break_a_true_limit(seed):
    broken, decisions, _ = _chaos(CFG, START, lambda k, a, rng: tuple(rng.uniform(0.0, 1.2, size=2)), 1500, seed)
    assert broken == []
    assert sum(d.intervened for d in decisions) > 100  # it had plenty to refuse


@pytest.mark.parametrize(
    "push",
    [(1.1, 1.1), (1.1, 0.5), (0.5, 1.1), (0.5, 0.5), (0.0, 0.0)],
    ids=["both max", "NPS-1 max", "NPS-2 max", "both min", "zero"],
)
def test_a_controller_stuck_at_an_extreme_is_held_inside_every_limit(push):
    broken, decisions, out = _chaos(CFG, START, lambda k, a, rng: push, 900, 3)
    assert broken == []
    binding = {b.split(" (")[0] for d in decisions for b in d.binding}
    assert binding  # the layer named what held the command


def test_a_suction_transmitter_reading_high_does_not_hide_a_low_suction():
    # NPS-2's suction transmitter reads 3 bar high; the controller pushes NPS-2 up. The redundancy check
    # finds the lie, the model's estimate from the other transmitters replaces it, and the true
    # suction stays above its limit.
    def lie(k, readings):
        readings["nps2_suction_pressure_bar"] += 3.0 if k >= 50 else 0.0
        return readings

    broken, decisions, out = _chaos(CFG, START, lambda k, a, rng: (a[0], a[1] + 0.02), 900, 4, fault=lie)
    assert broken == []
    assert out.suction_bar[1] >= CFG.pipeline.stations[1].suction_pressure_min_bar
    assert any("NPS2 suction" in b for d in decisions for b in d.binding)


def test_with_every_pressure_transmitter_dead_the_model_and_a_wider_margin_hold_the_line():
    dead = [t for t in true_signals(LumpedPlant(CFG).outputs, CFG.pipeline) if t.endswith("_pressure_bar")]

    def blind(k, readings):
        return {t: (None if t in dead and k >= 30 else v) for t, v in readings.items()}

    broken, decisions, _ = _chaos(CFG, START, lambda k, a, rng: tuple(rng.uniform(0.0, 1.2, size=2)), 600, 5,
                                  fault=blind)
    assert broken == []
    assert all(d.degraded for d in decisions[31:])


def test_the_layer_never_raises_and_holds_on_nonsense():
    layer = SafetyLayer(CFG, SafetySettings(), 2.0)
    validator = Validator(CFG.pipeline, ValidationSettings())
    plant = LumpedPlant(CFG, flow_m3_s=steady_flow(Line.from_config(CFG), START, 4e-6), speeds=START)
    readings = true_signals(plant.outputs, CFG.pipeline)
    verdict = validator.validate(readings, 0.0)
    view = layer.observe(verdict.reconciliation, verdict.values, verdict.pv.bad, verdict.pv.speeds,
                         verdict.pv.running, 0.0)
    for proposal in [(math.nan, math.inf), (-1e9, 1e9), (math.nan, math.nan)]:
        d = layer.enforce(proposal, START, (True, True), view, phase="operation")
        assert all(math.isfinite(v) for v in d.speeds)
        assert all(abs(v - p) <= CFG.limits.speed_rate_max_per_cycle + 1e-12 for v, p in zip(d.speeds, START, strict=True))
    broken_view = layer.observe(verdict.reconciliation, {k: math.nan for k in verdict.values}, frozenset(),
                                verdict.pv.speeds, verdict.pv.running, 2.0)
    d = layer.enforce((1.1, 1.1), START, (True, True), broken_view, phase="operation")
    assert all(abs(v - p) <= CFG.limits.speed_rate_max_per_cycle + 1e-12 for v, p in zip(d.speeds, START, strict=True))
    stopped = layer.enforce((0.8, 0.8), START, (True, False), view, phase="operation")
    assert stopped.speeds[1] == 0.0


def test_a_stop_may_drain_the_line_a_start_may_not_make_it_worse():
    # Coming to rest drains the high points whatever the speeds: stopping is never blocked by P_min.
    layer = SafetyLayer(CFG, SafetySettings(), 2.0)
    validator = Validator(CFG.pipeline, ValidationSettings())
    speeds = (0.25, 0.0)
    plant = LumpedPlant(CFG, flow_m3_s=steady_flow(Line.from_config(CFG), speeds, 4e-6), speeds=speeds)
    assert plant.outputs.slack_line  # the high point has drained: below the transient minimum
    verdict = validator.validate(true_signals(plant.outputs, CFG.pipeline), 0.0)
    view = layer.observe(verdict.reconciliation, verdict.values, verdict.pv.bad, verdict.pv.speeds,
                         verdict.pv.running, 0.0)
    down = layer.enforce((0.23, 0.0), speeds, (True, False), view, phase="stopping", allow_below_min=True)
    assert down.speeds[0] == pytest.approx(0.23)
    held = layer.enforce((0.23, 0.0), speeds, (True, False), view, phase="starting", allow_below_min=True)
    assert held.speeds[0] == pytest.approx(0.25) and "line >=" in " ".join(held.binding)
    up = layer.enforce((0.27, 0.0), speeds, (True, False), view, phase="starting", allow_below_min=True)
    assert up.speeds[0] == pytest.approx(0.27)  # a start-up raising the pressure is never held back


def test_three_stations_random_speeds_never_break_a_true_limit():
    pipe = PipelineConfig(
        length_km=300.0,
        route_points_km=(50.0, 240.0),
        stations=(
            Station(name="A", position_km=0.0, pump=PumpCurve()),
            Station(name="B", position_km=100.0, suction_pressure_min_bar=6.0, pump=PumpCurve()),
            Station(name="C", position_km=200.0, suction_pressure_min_bar=6.0, pump=PumpCurve(a0_m=400.0)),
        ),
    )
    cfg = PlantConfig(pipeline=pipe)
    broken, decisions, _ = _chaos(cfg, (0.9, 0.7, 0.7), lambda k, a, rng: tuple(rng.uniform(0.0, 1.2, size=3)),
                                  900, 6)
    assert broken == []
    assert sum(d.intervened for d in decisions) > 50
