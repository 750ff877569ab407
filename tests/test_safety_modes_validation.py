"""The control path's guards: clamp, mode machine, measurement validation, start-up plans."""

import math

import numpy as np
import pytest

from controller.modes import Mode, ModeMachine
from controller.safety import SpeedLimits, clamp_speeds
from controller.settings import StartupSettings, ValidationSettings
from controller.split import SplitMap
from controller.startup import startup_plan, stop_plan
from controller.validation import Validator
from oilline.config import PlantConfig
from oilline.hydraulics.line import Line
from oilline.hydraulics.steady import steady_flow
from oilline.signals import measurement_names
from plant_sim.model import LumpedPlant
from plant_sim.sensors import true_signals

CFG = PlantConfig()
LIMITS = SpeedLimits(CFG, 2.0)


@pytest.mark.parametrize(
    "proposed",
    [(5.0, -3.0), (math.nan, math.inf), (0.0, 0.0), (1.1, 1.1), (-math.inf, 0.52), (0.84, 0.53)],
)
def test_clamp_holds_range_rate_and_pressure_rate_whatever_is_proposed(proposed):
    prev = (0.83, 0.52)
    out = clamp_speeds(proposed, prev, LIMITS)
    for k, v in enumerate(out):
        assert math.isfinite(v)
        assert 0.5 <= v <= 1.1
        assert abs(v - prev[k]) <= 0.02 + 1e-12
    steps = [o - p for o, p in zip(out, prev, strict=True)]
    assert max(abs(d) for d in LIMITS.discharge_steps_bar(prev, steps)) <= LIMITS.max_dp_per_cycle_bar + 1e-9


def test_pressure_rate_guard_matches_the_model():
    # A speed step on NPS-1 moves its discharge by the curve's slope: check against the profile.
    line = Line.from_config(CFG)
    q = steady_flow(line, (0.83, 0.52), 4e-6)
    p0 = LumpedPlant(CFG, flow_m3_s=q, speeds=(0.83, 0.52)).outputs
    p1 = LumpedPlant(CFG, flow_m3_s=q, speeds=(0.84, 0.52)).outputs
    predicted = LIMITS.discharge_steps_bar((0.83, 0.52), (0.01, 0.0))
    assert p1.discharge_bar[0] - p0.discharge_bar[0] == pytest.approx(predicted[0], rel=0.02)
    assert p1.discharge_bar[1] - p0.discharge_bar[1] == pytest.approx(predicted[1], rel=0.02)


def test_pressure_override_caps_speed_at_the_dp_limit():
    prev = (0.87, 0.82)  # just under the ceilings (0.875 and 0.825 at 0.3 m3/s)
    out = clamp_speeds((1.1, 1.1), prev, LIMITS, flow_m3_s=0.3, suction_bar=(1.0, 9.0))
    assert out[0] > prev[0] and out[1] > prev[1]  # it may rise, up to the ceiling
    rho_g = 870 * 9.81
    for n, suction in zip(out, (1.0, 9.0), strict=True):
        rise_bar = rho_g * (554.5 * n * n - 200.0 * 0.3**2) / 1e5
        assert rise_bar <= 35.0 - 0.3 + 1e-9 and suction + rise_bar <= 40.0 - 0.3 + 1e-9


def test_stopped_station_gets_zero_and_start_ramp_may_pass_below_min():
    assert clamp_speeds((0.9, 0.9), (0.0, 0.0), LIMITS, running=(True, False), allow_below_min=True)[1] == 0.0
    assert clamp_speeds((0.3, 0.0), (0.29, 0.0), LIMITS, running=(True, False), allow_below_min=True)[0] == pytest.approx(0.3)


def test_mode_machine_transitions():
    mm = ModeMachine()
    with pytest.raises(PermissionError):
        mm.request("auto", 0.0)
    mm.request("start", 0.0, user="alice")
    assert mm.mode == Mode.STARTING and mm.history[-1].by == "operator:alice"
    mm.sequence_done(10.0)
    assert mm.mode == Mode.AUTO
    mm.fall_back("pid", "qp failed", 12.0)
    assert mm.mode == Mode.FALLBACK and mm.fallback_kind == "pid"
    mm.recover(20.0)
    assert mm.mode == Mode.AUTO
    mm.request("fallback", 22.0)
    assert mm.recover(30.0) is None  # an operator's fallback is left only by the operator
    mm.request("manual", 31.0)
    mm.request("auto", 32.0)
    mm.request("stop", 40.0)
    mm.sequence_done(50.0)
    assert mm.mode == Mode.STOPPED
    with pytest.raises(ValueError):
        mm.request("explode", 51.0)
    assert [t.target for t in mm.history][-2:] == [Mode.STOPPING, Mode.STOPPED]


def _readings(outputs):
    return dict(true_signals(outputs, CFG.pipeline))


def _noisy(readings, rng):
    """The transmitters' noise of the study (flow 0.005 m3/s, pressure 0.02 bar), so nothing reads frozen."""
    return {k: v + (0.005 if k.endswith("_m3_s") else 0.02 if k.endswith("_bar") else 0.0) * rng.standard_normal()
            for k, v in readings.items()}


def test_validator_flags_each_kind_of_bad_reading_and_substitutes_from_the_others():
    v = Validator(CFG.pipeline, ValidationSettings(frozen_cycles=4))
    line = Line.from_config(CFG)
    plant = LumpedPlant(CFG, flow_m3_s=steady_flow(line, (0.83, 0.52), 4e-6), speeds=(0.83, 0.52))
    base = _readings(plant.outputs)
    q_true = plant.outputs.flow_m3_s
    good = v.validate(base, 0.0)
    assert not good.reasons and not good.pv.substituted
    cases = {"missing": None, "nan": math.nan, "range": 7.0, "jump": 0.7}
    for i, (why, value) in enumerate(cases.items()):
        base = {k: x * (1.0 + 1e-9 * (i + 1)) for k, x in _readings(plant.outputs).items()}  # never frozen
        verdict = v.validate(base | {"flow_m3_s": value}, 2.0 * (i + 1))
        assert verdict.reasons["flow_m3_s"] == why
        # The head meter and the pump curves still know the flow: the tank-farm meter is replaced by it.
        assert verdict.pv.flow_ok and "flow_m3_s" in verdict.pv.substituted
        assert verdict.pv.flow_m3_s == pytest.approx(q_true, abs=1e-6)
    base = _readings(plant.outputs)
    # Both meters gone: the pump curves alone do not replace them; the last good value, flagged.
    v_both = Validator(CFG.pipeline, ValidationSettings())
    v_both.validate(base, 0.0)
    verdict = v_both.validate(base | {"flow_m3_s": None, "head_flow_m3_s": math.nan}, 2.0)
    assert not verdict.pv.flow_ok and verdict.pv.flow_m3_s == q_true
    # Frozen: the same value again and again (noise expected).
    v2 = Validator(CFG.pipeline, ValidationSettings(frozen_cycles=4))
    reasons = [v2.validate(base | {"flow_m3_s": 0.55 + 1e-4 * (k % 2)}, k).reasons for k in range(3)]
    reasons += [v2.validate(base | {"flow_m3_s": 0.551}, 3 + k).reasons for k in range(4)]
    assert all("flow_m3_s" not in r for r in reasons[:6])
    assert reasons[6]["flow_m3_s"] == "frozen"
    # A spike is flagged; a level change the rest of the line shares is accepted after a few cycles.
    v3 = Validator(CFG.pipeline, ValidationSettings())
    rng = np.random.default_rng(1)
    v3.validate(_noisy(base, rng), 0.0)
    faster = LumpedPlant(CFG, flow_m3_s=steady_flow(line, (0.9, 0.6), 4e-6), speeds=(0.9, 0.6))
    shifted = _readings(faster.outputs)  # the whole line moved: flows, pumps and pressures agree
    flags = [v3.validate(_noisy(shifted, rng), 2.0 + 2.0 * k).reasons.get("flow_m3_s") for k in range(4)]
    assert flags == ["jump", "jump", None, None]


def test_a_new_level_only_one_meter_shows_is_a_bias():
    """The 'jump' that persists is a new level only when the other transmitters agree with it."""
    cfg = PlantConfig()
    line = Line.from_config(cfg)
    plant = LumpedPlant(cfg, flow_m3_s=steady_flow(line, (0.83, 0.52), 4e-6), speeds=(0.83, 0.52))
    v = Validator(cfg.pipeline, ValidationSettings())
    base = _readings(plant.outputs)
    rng = np.random.default_rng(3)
    window = 40
    for k in range(window):  # the detector warms up on a steady line
        assert not v.validate(_noisy(base, rng), 2.0 * k).reasons
    flags = []
    for k in range(6):
        r = _noisy(base, rng)
        flags.append(v.validate(r | {"flow_m3_s": r["flow_m3_s"] - 0.15}, 2.0 * (window + k)))
    assert [f.reasons.get("flow_m3_s") for f in flags] == ["jump", "jump", "bias", "bias", "bias", "bias"]
    # Control goes on from the others: the flow handed on is the head meter's and the pump curves'.
    assert all(f.pv.flow_ok and f.pv.flow_m3_s == pytest.approx(base["flow_m3_s"], abs=0.004) for f in flags)
    ex = flags[-1].reconciliation.excluded["flow_m3_s"]
    assert ex.reason == "bias" and ex.magnitude == pytest.approx(-0.15, abs=0.02)


def test_startup_plan_holds_suction_and_reaches_the_operating_point():
    split = SplitMap(CFG)
    plan = startup_plan(split, 0.55, 1800.0, StartupSettings())
    assert plan.speeds(0.0) == (0.0, 0.0)
    assert plan.speeds(1800.0) == pytest.approx(split.speeds(0.55))
    assert not plan.running(plan.run_from_s[1] - 1)[1] and plan.running(plan.run_from_s[1]) == (True, True)
    # NPS-1 alone up to the hand-over flow keeps NPS-2 suction far above its limit, and dP inside 3.5 MPa.
    q_a = 0.97 * 0.55
    discharge, suction2 = split.head_alone_pressures_bar(q_a)
    assert suction2 > 8.5 and discharge - 1.0 <= 35.0
    stop = stop_plan(split, (0.85, 0.53), 0.55, 1200.0, StartupSettings())
    assert stop.speeds(0.0) == pytest.approx((0.85, 0.53)) and stop.speeds(1200.0) == (0.0, 0.0)
    assert stop.running(0.0) == (True, True) and stop.running(1199.0) == (True, False)


def test_sensor_names_cover_every_measurement():
    names = measurement_names(CFG.pipeline)
    assert names == [
        "flow_m3_s", "nps1_suction_pressure_bar", "nps1_discharge_pressure_bar", "nps1_speed",
        "nps2_suction_pressure_bar", "nps2_discharge_pressure_bar", "nps2_speed", "route_76km_pressure_bar",
        "tank_pressure_bar", "head_flow_m3_s",
    ]
