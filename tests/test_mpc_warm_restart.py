"""Warm restart of the adaptive MPC: the saved state brings back what it had learned."""

import json

import pytest

from controller.base import ProcessValues
from controller.mpc.adaptive import AdaptiveMpc
from controller.settings import ControllerSettings
from oilline.config import PlantConfig
from oilline.hydraulics.line import Line
from oilline.hydraulics.steady import steady_flow, steady_point_for_flow
from plant_sim.model import LumpedPlant

CFG = PlantConfig()
SETTINGS = ControllerSettings().adaptive


def _pv(out, t):
    return ProcessValues(t_s=t, flow_m3_s=out.flow_m3_s, speeds=out.speeds, suction_bar=out.suction_bar,
                         discharge_bar=out.discharge_bar, route_pressure_bar=out.route_pressure_bar,
                         running=out.running)


def _run_through_jump(cycles: int = 600):
    line = Line.from_config(CFG)
    n0 = steady_point_for_flow(line, 0.55, 4e-6).speeds
    plant = LumpedPlant(CFG, flow_m3_s=steady_flow(line, n0, 4e-6), speeds=n0)
    mpc = AdaptiveMpc(CFG, SETTINGS, 2.0)
    applied = n0
    out = plant.outputs
    for k in range(cycles):
        if k == 60:
            plant.set_viscosity(5.5e-6)
        res = mpc.step(_pv(out, 2.0 * k), 0.55, applied)
        applied = res.speeds
        out = plant.step(applied, 2.0)
    return mpc, plant, out, applied


def test_restored_state_brings_back_the_identified_viscosity_and_disturbance():
    mpc, plant, out, applied = _run_through_jump()
    state = json.loads(json.dumps(mpc.export_state()))  # what the service writes: JSON
    d_before = mpc.last_diagnostics["disturbance_estimate_m3_s"]
    assert state["viscosity_estimate_m2_s"] > 4.6e-6  # it learned the jump

    warm = AdaptiveMpc(CFG, SETTINGS, 2.0)
    warm.restore_state(state)
    cold = AdaptiveMpc(CFG, SETTINGS, 2.0)
    t = 1200.0
    r_warm = warm.step(_pv(out, t), 0.55, applied)
    r_cold = cold.step(_pv(out, t), 0.55, applied)
    assert r_warm.diagnostics["viscosity_estimate_m2_s"] == pytest.approx(state["viscosity_estimate_m2_s"], rel=0.02)
    assert r_cold.diagnostics["viscosity_estimate_m2_s"] == pytest.approx(4e-6, rel=0.02)
    assert r_warm.diagnostics["disturbance_estimate_m3_s"] == pytest.approx(d_before, abs=1e-3)
    # Taking over warm moves the pumps no more than the running controller would.
    assert max(abs(a - b) for a, b in zip(r_warm.speeds, applied, strict=True)) <= 0.005


def test_a_state_that_is_not_ours_is_refused():
    mpc = AdaptiveMpc(CFG, SETTINGS, 2.0)
    with pytest.raises(ValueError):
        mpc.restore_state({"version": 99})
    with pytest.raises(ValueError):
        mpc.restore_state({"version": 1, "viscosity_estimate_m2_s": 1.0, "disturbance_m3_s": 0.0,
                           "disturbance_variance": 1e-6, "frame_setpoint_m3_s": 0.55})
    assert mpc.export_state() == {}  # nothing learned yet
