"""AdaptiveMpc in closed loop with the lumped plant: band, limits, take-over, unreachable setpoint, faults.

A small harness (the study loop is the lead's): LumpedPlant stepped at 2 s,
flow-meter noise sigma 0.005 m^3/s, viscosity jump via set_viscosity.
"""

import math

import numpy as np
import pytest

from controller.base import ProcessValues
from controller.mpc.adaptive import AdaptiveMpc
from controller.mpc.settings import AdaptiveMpcSettings
from oilline.config import PlantConfig
from oilline.hydraulics.line import Line
from oilline.hydraulics.steady import feasible_flow_range, steady_point_for_flow
from plant_sim.model import LumpedPlant

CFG = PlantConfig()
LINE = Line.from_config(CFG)
DT = 2.0


def _pv(out, t, rng, bias=0.0, bad=frozenset()):
    return ProcessValues(t_s=t, flow_m3_s=out.flow_m3_s + 0.005 * rng.standard_normal() + bias,
                         speeds=out.speeds, suction_bar=out.suction_bar, discharge_bar=out.discharge_bar,
                         route_pressure_bar=out.route_pressure_bar, bad=bad)


def _run(cycles, setpoint=lambda t: 0.55, jump_t=math.inf, seed=1, ctl=None, plant=None, bias=lambda t: 0.0):
    st = steady_point_for_flow(LINE, 0.55, 4e-6)
    plant = plant or LumpedPlant(CFG, flow_m3_s=0.55, speeds=st.speeds)
    ctl = ctl or AdaptiveMpc(CFG, AdaptiveMpcSettings(), DT)
    rng = np.random.default_rng(seed)
    applied, out = tuple(plant.outputs.speeds), plant.outputs
    rows = []
    for k in range(cycles):
        t = k * DT
        if t >= jump_t:
            plant.set_viscosity(5.5e-6)
        o = ctl.step(_pv(out, t, rng, bias(t)), setpoint(t), applied)
        assert all(math.isfinite(v) for v in o.speeds)
        assert all(abs(a - b) <= 0.02 + 1e-12 for a, b in zip(o.speeds, applied, strict=True))
        applied = o.speeds
        prev = out
        out = plant.step(applied, DT)
        rows.append((t + DT, out, prev, o))
    return rows, ctl


def _limits_held(rows):
    lim = CFG.limits
    for _, out, prev, _ in rows:
        assert out.suction_bar[1] >= 8.0
        assert out.max_pressure_bar <= lim.pressure_max_bar
        assert out.min_line_bar >= lim.line_pressure_min_bar
        assert max(out.station_dp_mpa) <= lim.station_dp_max_mpa
        for k in range(2):
            assert abs(out.discharge_bar[k] - prev.discharge_bar[k]) / DT <= lim.pressure_rate_max_bar_s


REQUIRED = ("flow_estimate_m3_s", "disturbance_estimate_m3_s", "a_hat", "nis", "qp_status", "qp_solve_ms",
            "qp_iterations", "fallback_rung", "slack_max", "setpoint_unreachable", "detectable")


def test_viscosity_jump_stays_in_band_and_holds_every_limit():
    rows, ctl = _run(900, jump_t=600.0)
    err = np.array([abs(out.flow_m3_s - 0.55) for _, out, _, _ in rows])
    assert err.max() < 0.011  # +-2 % of 0.55, on the true flow, the jump included
    _limits_held(rows)
    assert all(o.status == "ok" for *_, o in rows)
    assert all(all(k in o.diagnostics for k in REQUIRED) for *_, o in rows)
    # The filter started from the meter averages settle_updates samples first, holding the speeds; then
    # every cycle is a solved QP on rung 0.
    settle = ctl.settings.kalman.settle_updates
    assert all(o.speeds == rows[0][3].speeds for *_, o in rows[:settle])
    assert all(o.diagnostics["qp_status"] == "solved" and o.diagnostics["fallback_rung"] == 0
               for *_, o in rows[settle:])
    d = np.array([o.diagnostics["disturbance_estimate_m3_s"] for *_, o in rows])
    t = np.array([r[0] for r in rows])
    # The jump lowers the flow: the disturbance estimate goes negative within about a minute, and stays.
    assert d[(t > 400) & (t < 600)].mean() == pytest.approx(0.0, abs=3e-4)
    assert d[(t > 700) & (t < 1800)].mean() < -5e-4
    # The viscosity estimate follows the jump; the pole stays near the exact one.
    nu = rows[-1][3].diagnostics["viscosity_estimate_m2_s"]
    assert nu == pytest.approx(5.5e-6, rel=0.1)
    assert rows[-1][3].diagnostics["a_hat"] == pytest.approx(0.929, rel=0.02)
    assert rows[-1][3].diagnostics["detectable"] is True
    # Offset-free: the mean error over the last 10 minutes is well inside the noise.
    assert np.mean([out.flow_m3_s for _, out, _, _ in rows[-300:]]) == pytest.approx(0.55, abs=1.5e-3)


def test_unreachable_setpoint_delivers_the_largest_feasible_flow():
    hi = feasible_flow_range(LINE, 4e-6, 0.5)[1]
    rows, _ = _run(400, setpoint=lambda t: 0.55 if t < 100 else 0.72)
    _limits_held(rows)
    late = rows[-100:]
    assert all(o.status == "setpoint_unreachable" for *_, o in late)
    assert all(o.diagnostics["setpoint_unreachable"] for *_, o in late)
    q = np.mean([out.flow_m3_s for _, out, _, _ in late])
    assert hi - 0.012 < q < hi + 0.002
    assert rows[40][3].status == "ok"  # before the step


def test_track_then_take_over_is_bumpless():
    """Another mode holds the speeds while the estimates warm up; the first MPC move is small."""
    st = steady_point_for_flow(LINE, 0.55, 4e-6)
    plant = LumpedPlant(CFG, flow_m3_s=0.55, speeds=st.speeds)
    ctl = AdaptiveMpc(CFG, AdaptiveMpcSettings(), DT)
    rng = np.random.default_rng(4)
    out = plant.outputs
    for k in range(150):
        ctl.track(_pv(out, k * DT, rng), 0.55, st.speeds)
        d = ctl.last_diagnostics
        assert d["qp_status"] == "" and d["fallback_rung"] == 0.0 and "flow_estimate_m3_s" in d
        out = plant.step(st.speeds, DT)
    assert ctl.last_diagnostics["flow_estimate_m3_s"] == pytest.approx(0.55, abs=3e-3)
    o = ctl.step(_pv(out, 150 * DT, rng), 0.55, st.speeds)
    assert o.status == "ok"
    assert max(abs(a - b) for a, b in zip(o.speeds, st.speeds, strict=True)) < 0.005


def test_startup_ramp_tracking_then_control():
    """Track a speed ramp from 0.3 m^3/s up to the operating point (a start-up's end), then take over."""
    st = steady_point_for_flow(LINE, 0.55, 4e-6)
    n0 = steady_point_for_flow(LINE, 0.53, 4e-6).speeds
    n0 = (n0[0] * 0.8, 0.5)
    plant = LumpedPlant(CFG, flow_m3_s=0.3, speeds=n0)
    ctl = AdaptiveMpc(CFG, AdaptiveMpcSettings(), DT)
    rng = np.random.default_rng(5)
    out = plant.outputs
    for k in range(300):
        f = min(k / 200.0, 1.0)
        cmd = tuple(a + f * (b - a) for a, b in zip(n0, st.speeds, strict=True))
        ctl.track(_pv(out, k * DT, rng), 0.55, cmd)
        assert not ctl.last_diagnostics["estimator_fault"]
        out = plant.step(cmd, DT)
    rows, _ = _run(300, ctl=ctl, plant=plant)
    assert all(o.status == "ok" for *_, o in rows)
    assert abs(rows[-1][1].flow_m3_s - 0.55) < 0.008


def test_failed_qp_lands_on_the_ladder_never_on_the_pumps(monkeypatch):
    """Every solve fails: shifted plan, then hold, then hand-over; speeds always finite and rate-limited."""
    rows, ctl = _run(20)
    from controller.mpc.qp import QpResult

    def broken(data):
        return QpResult(False, "failed: injected", None, math.nan, -1, 0.1)

    monkeypatch.setattr(ctl.mpc.qp, "solve", broken)
    rows2, _ = _run(8, ctl=ctl, plant=None)
    rungs = [o.diagnostics["fallback_rung"] for *_, o in rows2]
    statuses = [o.status for *_, o in rows2]
    assert rungs[:2] == [1.0, 1.0]  # the last plan had H_u = 3 moves
    assert rungs[2:5] == [2.0, 2.0, 2.0]
    assert rungs[5:] == [3.0] * 3
    assert statuses[:5] == ["qp_failed"] * 5 and statuses[5:] == ["handover_pid"] * 3
    assert all(o.diagnostics["qp_status"] == "failed: injected" for *_, o in rows2)


def test_bad_flow_is_not_learned_from():
    rows, ctl = _run(30)
    st = steady_point_for_flow(LINE, 0.55, 4e-6)
    plant = LumpedPlant(CFG, flow_m3_s=0.55, speeds=st.speeds)
    a_before = ctl.model.a
    rng = np.random.default_rng(6)
    out = plant.outputs
    t0 = 30 * DT
    applied = rows[-1][3].speeds
    for k in range(10):
        pv = ProcessValues(t_s=t0 + k * DT, flow_m3_s=2.0, speeds=out.speeds, suction_bar=out.suction_bar,
                           discharge_bar=out.discharge_bar, route_pressure_bar=out.route_pressure_bar,
                           bad=frozenset({"flow_m3_s"}))
        o = ctl.step(pv, 0.55, applied)
        assert o.diagnostics["kf_updated"] is False
        assert o.diagnostics["flow_estimate_m3_s"] < 0.6  # the 2.0 m^3/s reading never entered
        applied = o.speeds
        out = plant.step(applied, DT)
    del rng
    assert ctl.model.a == a_before


def test_meter_bias_is_reported_not_absorbed():
    """A +30 l/s meter bias (6 sigma): gated, the NIS window flags it, status estimator_fault then hand-over."""
    rows, _ = _run(120, bias=lambda t: 0.03 if t >= 100.0 else 0.0)
    t = np.array([r[0] for r in rows])
    statuses = [o.status for *_, o in rows]
    first = next(i for i, s in enumerate(statuses) if s != "ok")
    assert 100.0 <= t[first] <= 130.0
    assert statuses[first] == "estimator_fault"
    assert "handover_pid" in statuses[first:first + 5]
    # Not absorbed: the disturbance estimate did not move to explain the bias.
    d = [o.diagnostics["disturbance_estimate_m3_s"] for *_, o in rows[first - 5:first + 3]]
    assert max(abs(v) for v in d) < 5e-4
