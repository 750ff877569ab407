"""Controllers against the transient (MOC) plant: the wave design model, what is out of reach, closed loops.

Shortened runs built here (the full `paper-moc` is in docs/transient-model.md): 20 min of operation
from the steady state at 0.55 m3/s with the study's viscosity jump (4e-6 -> 5.5e-6 m2/s) at 300 s,
through the offline study loop (station PLCs included), with the designed controller configuration
(config/controller-moc.toml) against the default one (config/controller.toml, designed on the
lumped model). The flow meter is the study's, at the tank farm (200 km).
"""

from __future__ import annotations

import numpy as np
import pytest

from controller.mpc.adaptive import AdaptiveMpc
from controller.mpc.design_model import linearise_exact
from controller.mpc.settings import AdaptiveMpcSettings, WaveSettings
from controller.mpc.wave_model import WaveModel
from controller.mpc.wave_mpc import WaveMpc
from controller.registry import make_operating_controller
from controller.settings import ControllerSettings, load_controller_settings
from oilline.config import PlantConfig, default_config_dir
from oilline.hydraulics.line import Line
from oilline.hydraulics.steady import steady_flow, steady_point_for_flow
from oilline.scenarios import Scenario, load_scenario
from oilpipe.study import evaluate, run_scenario
from plant_sim.moc_plant import MocPlant

CFG = PlantConfig()
LINE = Line.from_config(CFG)
NU0, NU1 = 4e-6, 5.5e-6
BAND = 0.02 * 0.55


@pytest.fixture(scope="module")
def point():
    speeds = steady_point_for_flow(LINE, 0.55, NU0).speeds
    return speeds, steady_flow(LINE, speeds, NU0)


def _settings(name: str) -> ControllerSettings:
    return load_controller_settings(default_config_dir() / name)


def _short(duration_s: float = 1200.0, jump_s: float = 300.0, seed: int = 1) -> Scenario:
    d = load_scenario("paper-moc").model_dump()
    d.update(name="moc-short", start_from_rest=False, duration_s=duration_s,
             viscosity=({"t_s": 0.0, "m2_s": NU0}, {"t_s": jump_s, "m2_s": NU1}))
    d["noise"]["seed"] = seed
    return Scenario.model_validate(d)


def _run(settings: ControllerSettings, controller: str, scenario: Scenario | None = None):
    rec = run_scenario(scenario or _short(), CFG, settings, controller)
    return rec, evaluate(rec)


def _steps(plant_cls, speeds, q0, k, cycles):
    plant = plant_cls(CFG, q0, speeds)
    base = plant.outputs
    out = []
    for _ in range(cycles):
        sp = list(speeds)
        sp[k] += 0.01
        o = plant.step(tuple(sp), 2.0)
        out.append((o.flow_m3_s - base.flow_m3_s, o.suction_bar[1] - base.suction_bar[1],
                    o.discharge_bar[0] - base.discharge_bar[0], o.discharge_bar[1] - base.discharge_bar[1]))
    return np.array(out)


# ---------------------------------------------------------------------- the design model
def test_wave_model_reproduces_the_moc_step_responses(point):
    # The design model is configuration only (geometry, c, friction law, pump curves, meter position).
    speeds, q0 = point
    wm = WaveModel(LINE, q0, speeds, NU0, 2.0)
    assert wm.input_delays_s == pytest.approx((168.0, 84.0))  # 167 s / 83.5 s on the plant's grid
    lumped = linearise_exact(LINE, q0, speeds, NU0, 2.0)
    np.testing.assert_allclose(wm.static_gain, lumped.static_gain, rtol=1e-6)
    rows = np.vstack([wm.meter_row, wm.suction_row(1) / 1e5, wm.discharge_row(0) / 1e5, wm.discharge_row(1) / 1e5])
    S = wm.step_responses(rows, 300) * 0.01
    for k, delay in ((0, 167.0), (1, 83.5)):
        moc = _steps(MocPlant, speeds, q0, k, 300)
        t = 2.0 * np.arange(1, 301)
        # Nothing reaches the meter before the wave, in the plant and in the model.
        assert np.all(np.abs(moc[t < delay - 1.0, 0]) < 1e-9)
        assert np.all(np.abs(S[t < delay - 1.0, 0, k]) < 1e-12)
        err = np.abs(S[:, :, k] - moc)
        assert err[:, 0].max() < 1.5e-3  # m3/s: the wave fronts, 0.5 s / 1 s apart on the two grids
        assert err[:, 1:].max() < 0.05  # bar: NPS-2 suction, both discharges, at every instant
    # NPS-1 reaches NPS-2's suction only after the wave (the lumped map says at once: 84 s early).
    moc1 = _steps(MocPlant, speeds, q0, 0, 40)
    assert np.all(np.abs(moc1[:, 1]) < 1e-9)


def test_no_controller_can_hold_the_band_at_the_tank_farm_meter(point):
    # After the line-wide viscosity jump the metered flow at 200 km is the same for 83.5 s whatever the
    # stations do (the first wave from NPS-2 needs that long), and by then it has fallen out of the
    # +-2 % band: any causal controller is outside it for at least ~40 s.
    speeds, q0 = point
    flows = {}
    for name, move in (("held", 0.0), ("all out", 0.02)):
        plant = MocPlant(CFG, q0, speeds)
        plant.set_viscosity(NU1)
        n, out = list(speeds), []
        for _ in range(45):
            n = [min(v + move, 1.1) for v in n]
            out.append(plant.step(tuple(n), 2.0).flow_m3_s)
        flows[name] = np.array(out)
    t = 2.0 * np.arange(1, 46)
    early = t <= 82.0
    np.testing.assert_allclose(flows["all out"][early], flows["held"][early], atol=1e-12)
    drop = q0 - flows["held"]
    assert drop[t == 42.0][0] > BAND  # out of the band 42 s after the jump
    assert drop[t == 82.0][0] > 0.014  # 14.4 l/s when the first correction can arrive
    assert flows["all out"][t == 90.0][0] > flows["held"][t == 90.0][0] + 0.02  # ... and then it does


# ---------------------------------------------------------------------- settings and dispatch
def test_wave_design_is_off_by_default_and_selected_by_the_setting():
    assert not WaveSettings().enabled
    assert not ControllerSettings().adaptive.wave.enabled
    default = ControllerSettings()
    assert type(make_operating_controller("mpc", CFG, default, 2.0, 0.55)) is AdaptiveMpc
    moc = _settings("controller-moc.toml")
    assert moc.adaptive.wave.enabled and moc.pid.dead_time_s == 167.0
    ctl = make_operating_controller("mpc", CFG, moc, 2.0, 0.55)
    assert type(ctl) is WaveMpc and ctl.name == "mpc"
    # The lumped design refuses settings that ask for the wave design rather than ignore them.
    with pytest.raises(ValueError, match="adaptive.wave.enabled"):
        AdaptiveMpc(CFG, moc.adaptive, 2.0)
    for name in ("paper-moc", "pump-trip", "emergency-shutdown"):
        assert load_scenario(name).controller_config == "controller-moc.toml"


def test_horizon_shorter_than_the_wave_delay_is_refused(point):
    s = AdaptiveMpcSettings(wave=WaveSettings(enabled=True, prediction_horizon=60))
    ctl = WaveMpc(CFG, s, 2.0)
    with pytest.raises(ValueError, match="longest wave delay"):
        ctl._build_model(0.55, NU0)


# ---------------------------------------------------------------------- closed loop
@pytest.fixture(scope="module")
def runs():
    moc, default = _settings("controller-moc.toml"), _settings("controller.toml")
    no_wave = moc.model_copy(update={"adaptive": moc.adaptive.model_copy(
        update={"wave": moc.adaptive.wave.model_copy(update={"enabled": False})})})
    return {
        ("moc", "mpc"): _run(moc, "mpc"),
        ("moc", "pid"): _run(moc, "pid"),
        ("default", "mpc"): _run(default, "mpc"),
        ("default", "pid"): _run(default, "pid"),
        ("no_wave", "mpc"): _run(no_wave, "mpc"),
    }


def test_wave_mpc_holds_every_limit_and_comes_as_close_to_the_band_as_physics_allows(runs):
    rec, m = runs[("moc", "mpc")]
    assert m["limit_violation_cycles"] == 0
    assert m["fallback_cycles"] == 0
    assert m["min_nps2_suction_bar"] >= 8.3  # the QP's 8.5 bar (0.5 bar back-off) on the wave pressures
    assert m["max_pressure_rate_bar_s"] <= 0.5
    assert m["max_abs_error_l_s"] < 15.0  # the floor is 14.4 l/s (previous test)
    assert m["time_outside_band_s"] <= 80.0  # the floor is ~42 s; detection in 5 l/s meter noise costs the rest
    assert m["iae_m3"] < 2.5
    t = rec.column("t_s")
    e = rec.column("flow_true_m3_s") - 0.55
    assert np.all(np.abs(e[t < 340.0]) < BAND)  # inside the band until the jump's wave has done its worst
    assert np.all(np.abs(e[t > 440.0]) < BAND)  # ... and from 140 s after it
    assert all(r["mode"] == "Auto" and r["status"] == "ok" for r in rec.rows)
    assert all(r["qp_status"] == "solved" for r in rec.rows)


def test_retuned_pid_holds_the_limits_and_the_mpc_beats_it(runs):
    _, pid = runs[("moc", "pid")]
    _, mpc = runs[("moc", "mpc")]
    assert pid["limit_violation_cycles"] == 0
    assert pid["time_outside_band_s"] < 200.0
    assert mpc["iae_m3"] < 0.7 * pid["iae_m3"]
    assert mpc["time_outside_band_s"] < 0.6 * pid["time_outside_band_s"]


def test_designs_on_the_lumped_model_fall_short_on_the_moc_and_the_safety_layer_holds_them(runs):
    # The default tuning (PID with theta = 2 s, MPC on the rigid-column model) swings with the wave
    # delays; without the safety layer the swing took NPS-2's suction below 8 bar until its PLC tripped
    # it. The last word now holds every limit and the line keeps running; the PID re-tuned on the
    # line-up map at the estimated viscosity and the MPC's learned meter noise damp the swing (measured:
    # IAE 4.8 and 4.5 m3 against 3.5 and 1.6 m3 of the wave designs), still short of the designs for it.
    for ctl, ratio in (("pid", 1.2), ("mpc", 2.0)):
        rec, m = runs[("default", ctl)]
        good = runs[("moc", ctl)][1]
        assert m["iae_m3"] > ratio * good["iae_m3"]
        assert m["time_outside_band_s"] > good["time_outside_band_s"]
        assert m["limit_violation_cycles"] == 0
        assert m["min_nps2_suction_bar"] > CFG.pipeline.stations[1].suction_pressure_min_bar
        assert not any(tr["to"] == "Stopping" for tr in rec.transitions)


def test_removing_the_delay_model_from_the_mpc_breaks_it(runs):
    # The same configuration with the wave design model switched off (lumped design model, no delays).
    rec, m = runs[("no_wave", "mpc")]
    good = runs[("moc", "mpc")][1]
    assert m["iae_m3"] > 3 * good["iae_m3"]
    assert m["time_outside_band_s"] > 3 * good["time_outside_band_s"] or m["limit_violation_cycles"] > 0


def test_start_up_from_rest_keeps_the_line_full():
    # Start-up from rest on the MOC (first 20 min of `paper-moc`): the line rests shut in and full, the
    # first flow passes the tank farm's sustaining valve, which goes wide open at operating flow; no
    # limit is violated (the old rest state drained: 0.3 bar on the line for the first 394 s).
    sc = load_scenario("paper-moc").model_copy(update={"duration_s": 1300.0, "startup_s": 1200.0})
    rec, m = _run(_settings("controller-moc.toml"), "pid", sc)
    assert m["limit_violation_cycles"] == 0
    assert m["min_line_pressure_bar"] >= CFG.limits.line_pressure_min_transient_bar + 0.3 - 1e-9
    assert rec.rows[-1]["flow_true_m3_s"] == pytest.approx(0.55, abs=0.03)
