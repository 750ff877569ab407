"""The MOC plant on the study line: Joukowsky, steady state, grid convergence, boundaries, outputs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from oilline.config import PlantConfig
from oilline.hydraulics.line import BAR, Line, Profile, pressure_profile
from oilline.hydraulics.steady import steady_flow, steady_point_for_flow
from oilline.signals import measurement_names
from plant_sim.moc import MocConfig
from plant_sim.moc_plant import MocPlant, lumped_profile_on_grid
from plant_sim.model import LumpedPlant, PlantOutputs
from plant_sim.plants import make_plant
from plant_sim.sensors import true_signals

CFG = PlantConfig()
LINE = Line.from_config(CFG)
NU = CFG.pipeline.viscosity_m2_s


@pytest.fixture(scope="module")
def operating_point() -> tuple[tuple[float, float], float]:
    """Speeds that hold 0.55 m3/s within the limits, and the exact steady flow of (12) at those speeds."""
    speeds = steady_point_for_flow(LINE, 0.55, NU).speeds
    return speeds, steady_flow(LINE, speeds, NU)


def test_make_plant_selects_the_moc():
    plant = make_plant(CFG.model_copy(update={"plant_model": "moc"}))
    assert isinstance(plant, MocPlant)
    assert isinstance(make_plant(CFG), LumpedPlant)


def test_joukowsky_on_the_study_line(operating_point):
    speeds, q0 = operating_point
    plant = MocPlant(CFG, q0, speeds)
    p_before = plant.state.p_pa[-1]
    plant.set_delivery_valve(False)
    plant.step(speeds, plant.grid.dt_s)  # one MOC step
    rise = plant.state.p_pa[-1] - p_before
    dv = q0 / CFG.pipeline.area_m2
    rho = CFG.pipeline.density_kg_m3
    c_grid = plant.grid.wave_speed_m_s[-1]
    assert rise == pytest.approx(rho * c_grid * dv, rel=1e-9)
    # Against the configured c = 1198 m/s the grid's wave-speed adjustment (-0.033 %) is all that differs.
    assert rise == pytest.approx(rho * CFG.pipeline.wave_speed_m_s * dv, rel=5e-4)
    assert rise / BAR == pytest.approx(14.08, abs=0.01)
    assert plant.state.q_up_m3_s[-1] == 0.0


def test_initial_profile_is_the_lumped_profile(operating_point):
    speeds, q0 = operating_point
    moc = MocPlant(CFG, q0, speeds).outputs
    lumped = LumpedPlant(CFG, q0, speeds).outputs
    assert moc.flow_m3_s == pytest.approx(lumped.flow_m3_s, rel=1e-12)
    for a, b in zip(moc.suction_bar + moc.discharge_bar, lumped.suction_bar + lumped.discharge_bar, strict=True):
        assert a == pytest.approx(b, rel=1e-9)
    assert moc.min_line_bar == pytest.approx(lumped.min_line_bar, abs=1e-5)  # at 190 km, interpolated
    assert moc.min_line_x_km == lumped.min_line_x_km
    # Between MOC nodes the profile is interpolated linearly: z(x) is curved, so 1e-4 bar, not exact.
    assert np.max(np.abs(moc.profile.pressure_bar - lumped.profile.pressure_bar)) < 1e-4
    assert moc.route_pressure_bar[0] == pytest.approx(lumped.route_pressure_bar[0], abs=1e-4)


def test_profile_on_grid_agrees_with_pressure_profile_at_shared_nodes(operating_point):
    speeds, q0 = operating_point
    g = MocPlant(CFG, q0, speeds).grid
    for dqdt in (0.0, 2e-3):  # steady, and accelerating (the inertia share spread along the line)
        p = lumped_profile_on_grid(LINE, g, q0, dqdt, speeds, NU) / BAR
        ref = pressure_profile(LINE, q0, dqdt, speeds, NU)
        # 0 km and 100 km (discharge side) and 200 km are nodes of both grids; 100 km also has the suction.
        assert p[g.section_start[0]] == pytest.approx(ref.discharge_bar[0], rel=1e-12)
        assert p[g.section_end[0]] == pytest.approx(ref.suction_bar[1], rel=1e-12)
        assert p[g.section_start[1]] == pytest.approx(ref.discharge_bar[1], rel=1e-12)
        assert p[-1] == pytest.approx(ref.pressure_bar[-1], rel=1e-12)


def test_steady_state_holds_and_conserves_volume(operating_point):
    speeds, q0 = operating_point
    plant = MocPlant(CFG, q0, speeds)
    start = plant.outputs
    p_start = plant.state.p_pa.copy()
    pack0 = plant.line_pack_m3()
    for _ in range(1000):
        out = plant.step(speeds, 2.0)
    assert plant.state.t_s == pytest.approx(2000.0)
    assert out.flow_m3_s == pytest.approx(start.flow_m3_s, rel=1e-6)
    assert np.max(np.abs(plant.state.p_pa / p_start - 1.0)) < 1e-6
    assert np.max(np.abs(plant.state.q_dn_m3_s / q0 - 1.0)) < 1e-6
    for a, b in zip(out.suction_bar + out.discharge_bar, start.suction_bar + start.discharge_bar, strict=True):
        assert a == pytest.approx(b, rel=1e-6)
    assert plant.volume_in_m3 == pytest.approx(q0 * 2000.0, rel=1e-6)
    assert plant.volume_in_m3 - plant.volume_out_m3 == pytest.approx(0.0, abs=1e-6)
    assert plant.line_pack_m3() - pack0 == pytest.approx(0.0, abs=1e-6)
    assert plant.cavitation_events == []


def _packing_run(speeds, q0, reaches: int, cycles: int = 300):
    """Tank valve shut on the flowing line with both stations held at speed; station and tank pressures."""
    plant = MocPlant(CFG, q0, speeds, moc=MocConfig(reaches_per_section=reaches))
    pack0 = plant.line_pack_m3()
    plant.set_delivery_valve(False)
    trace = []
    for _ in range(cycles):
        out = plant.step(speeds, 2.0)
        trace.append((out.tank_pressure_bar, out.suction_bar[1], out.discharge_bar[0], out.discharge_bar[1]))
    packed = plant.line_pack_m3() - pack0
    return np.array(trace), packed, plant.volume_in_m3 - plant.volume_out_m3


@pytest.fixture(scope="module")
def packing(operating_point):
    speeds, q0 = operating_point
    return {n: _packing_run(speeds, q0, n) for n in (167, 334)}


def test_grid_convergence_of_line_packing(packing):
    (coarse, packed_c, _), (fine, packed_f, _) = packing[167], packing[334]
    # The transient is large: Joukowsky 14 bar plus line packing up to ~49 bar at the closed valve.
    assert fine[:, 0].max() - fine[:, 0].min() > 30.0
    # Every node compared here exists on both grids, at times both grids reach (2 s cycles).
    span = fine.max(axis=0) - fine.min(axis=0)
    err = np.abs(coarse - fine).max(axis=0) / span
    assert np.all(err < 0.01), err
    assert abs(coarse.max() / fine.max() - 1.0) < 0.01
    assert packed_c == pytest.approx(packed_f, rel=0.01)
    assert packed_f == pytest.approx(175.5, rel=0.01)


def test_volume_balance_of_line_packing_converges(packing):
    mismatch = {n: abs(packed - net) / net for n, (_, packed, net) in packing.items()}
    # Friction at the foot of the characteristics is first order: the balance closes to O(dx).
    assert mismatch[167] < 0.005
    assert 1.6 < mismatch[167] / mismatch[334] < 2.4


def test_check_valves_stop_reverse_flow_after_a_trip_of_both_stations(operating_point):
    speeds, q0 = operating_point
    plant = MocPlant(CFG, q0, speeds)
    p_steady_max = plant.outputs.max_pressure_bar
    plant.set_running(0, False)
    plant.set_running(1, False)
    g = plant.grid
    dt = g.dt_s
    nps1_closed_at = None
    for _ in range(int(400 / dt)):
        plant.step(speeds, dt)
        q_st = plant.state.q_dn_m3_s[list(g.section_start)]
        assert np.all(q_st >= 0.0)
        if nps1_closed_at is None and q_st[0] == 0.0:
            nps1_closed_at = plant.time_s
    # NPS-1's check valve shuts within seconds, while its drive is still running down.
    assert nps1_closed_at is not None and nps1_closed_at < 10.0
    assert plant.outputs.speeds == (0.0, 0.0)
    _, p_min, p_max = plant.pressure_envelope_bar()
    # Both stations losing head only lowers pressures: nothing above the steady NPS-1 discharge.
    assert p_max.max() == pytest.approx(p_steady_max, rel=1e-12)
    # DVCM: nothing below vapour pressure anywhere, at any sub-step, and the separation is recorded.
    assert p_min.min() >= plant.moc.vapour_pressure_bar - 1e-9
    events = plant.cavitation_events
    assert events
    for e in events:
        assert 0.0 <= e.x_km <= 200.0
        assert e.min_pressure_bar == pytest.approx(plant.moc.vapour_pressure_bar)
        assert e.end_s is None or e.end_s > e.start_s
    assert min(e.start_s for e in events) > 100.0  # waves first need to travel and reflect
    summary = plant.column_separation_summary()
    assert summary["events"] == len(events)
    assert summary["peak_vapour_m3"] > 0.0


def test_flag_mode_keeps_pressures_below_vapour_and_reports_them(operating_point):
    speeds, q0 = operating_point
    plant = MocPlant(CFG, q0, speeds, moc=MocConfig(cavitation="flag"))
    plant.set_running(0, False)
    plant.set_running(1, False)
    for _ in range(200):
        plant.step(speeds, 2.0)
    _, p_min, _ = plant.pressure_envelope_bar()
    pv = plant.moc.vapour_pressure_bar
    assert p_min.min() < pv  # not clipped
    events = plant.cavitation_events
    assert events and min(e.min_pressure_bar for e in events) < pv
    assert all(e.max_volume_m3 == 0.0 for e in events)
    assert float(np.sum(plant.state.cavity_m3)) == 0.0


def test_outputs_are_the_same_kind_as_the_lumped_model(operating_point):
    speeds, q0 = operating_point
    moc = MocPlant(CFG, q0, speeds)
    lumped = LumpedPlant(CFG, q0, speeds)
    a, b = moc.step(speeds, 2.0), lumped.step(speeds, 2.0)
    assert isinstance(a, PlantOutputs) and isinstance(a.profile, Profile)
    for f in dataclasses.fields(PlantOutputs):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        assert type(va) is type(vb), f.name
        if isinstance(va, tuple):
            assert len(va) == len(vb), f.name
    np.testing.assert_array_equal(a.profile.x_km, b.profile.x_km)
    assert a.profile.pressure_bar.shape == LINE.p_min_mask.shape
    # The minimum over the P_min mask is never above the profile's own minimum there.
    assert a.min_line_bar <= a.profile.pressure_bar[LINE.p_min_mask].min() + 1e-12
    assert true_signals(a, CFG.pipeline).keys() == true_signals(b, CFG.pipeline).keys()
    assert list(true_signals(a, CFG.pipeline)) == measurement_names(CFG.pipeline)
    assert a.flow_m3_s == pytest.approx(b.flow_m3_s, rel=1e-9)
    assert a.time_s == b.time_s == 2.0


def test_flow_meter_position_is_honoured(operating_point):
    speeds, q0 = operating_point
    pipe = CFG.pipeline.model_copy(update={"flow_meter_position_km": 0.0})
    cfg = CFG.model_copy(update={"pipeline": pipe})
    plant = MocPlant(cfg, q0, speeds)
    plant.set_delivery_valve(False)
    out = plant.step(speeds, 2.0)
    # The stop at the tank farm has not reached the inlet yet: the meter at 0 km still reads q0.
    assert out.flow_m3_s == pytest.approx(q0, rel=1e-9)
    assert plant.state.q_up_m3_s[-1] == 0.0


def test_head_meter_sees_a_speed_step_at_once_and_the_tank_farm_meter_a_wave_later(operating_point):
    speeds, q0 = operating_point
    plant = MocPlant(CFG, q0, speeds)
    assert plant.outputs.head_flow_m3_s == pytest.approx(q0, rel=1e-9)
    up = (speeds[0] + 0.05, speeds[1])
    out = plant.step(up, 2.0)
    assert out.head_flow_m3_s > q0 + 1e-3  # the NPS-1 outlet: the first grid node of the line
    assert out.head_flow_m3_s == plant.state.q_dn_m3_s[plant.grid.section_start[0]]
    assert out.flow_m3_s == pytest.approx(q0, rel=1e-9)  # 200 km away: the wave needs L / c = 167 s
    lumped = LumpedPlant(CFG, q0, speeds).step(up, 2.0)
    assert lumped.head_flow_m3_s == lumped.flow_m3_s  # the rigid column has one flow


def test_cycle_that_is_not_a_whole_number_of_steps_carries_the_remainder():
    plant = MocPlant(CFG)
    dt = plant.grid.dt_s
    plant.step((0.0, 0.0), 0.75)
    assert plant.state.t_s == pytest.approx(dt)
    assert plant.outputs.time_s == pytest.approx(0.75)
    for _ in range(3):
        plant.step((0.0, 0.0), 0.75)
    assert plant.state.t_s == pytest.approx(3.0)


def test_manual_terminal_starts_from_the_lumped_rest_profile():
    # With the delivery valve left to the operator (terminal="manual") the rest state is the lumped
    # model's: open onto the tank farm, floored at atmospheric (a line that drains, see the next tests).
    moc, lumped = MocPlant(CFG, terminal="manual").outputs, LumpedPlant(CFG).outputs
    assert moc.running == lumped.running == (False, False)
    assert moc.speeds == lumped.speeds == (0.0, 0.0)
    # Interpolated between MOC nodes, where the floor at atmospheric puts a kink: 1e-3 bar, not exact.
    np.testing.assert_allclose(moc.profile.pressure_bar, lumped.profile.pressure_bar, atol=1e-3)
    assert moc.profile.pressure_bar[0] == lumped.profile.pressure_bar[0]
    assert moc.discharge_bar == pytest.approx(lumped.discharge_bar)
    assert moc.flow_m3_s == 0.0


def test_viscosity_jump_moves_the_moc_to_the_lumped_steady_flow(operating_point):
    speeds, q0 = operating_point
    plant = MocPlant(CFG, q0, speeds)
    plant.set_viscosity(5.5e-6)
    for _ in range(600):
        out = plant.step(speeds, 2.0)
    q_new = steady_flow(LINE, speeds, 5.5e-6)
    assert q_new < q0 - 0.005
    assert out.flow_m3_s == pytest.approx(q_new, rel=2e-3)
    with pytest.raises(ValueError):
        plant.set_viscosity(0.0)


def test_rest_state_is_shut_in_and_liquid_full():
    # The study line cannot rest full with its valve open onto a 1.5 bar tank: the 22 m high point would
    # sit at -0.38 bar. At rest the terminal's back-pressure valve holds the line packed: a static column
    # whose highest point holds the transient line minimum plus 0.3 bar. That is an exact discrete
    # equilibrium of the MOC (no flow, no friction): it holds to round-off.
    plant = MocPlant(CFG)
    out = plant.outputs
    assert plant.delivery_valve_opening == 0.0
    assert out.flow_m3_s == 0.0
    assert not out.slack_line
    lim = CFG.limits.line_pressure_min_transient_bar
    assert out.min_line_bar == pytest.approx(lim + 0.3, abs=1e-9)
    assert plant.state.p_pa.min() / BAR == pytest.approx(lim + 0.3, abs=1e-9)
    assert plant.shut_in_bar == pytest.approx(lim + 0.3 + LINE.rho_g * float(LINE.z_m.max()) / BAR, abs=0.01)
    p0 = plant.state.p_pa.copy()
    for _ in range(300):
        plant.step((0.0, 0.0), 2.0)
    assert np.max(np.abs(plant.state.p_pa - p0)) < 1e-6
    assert plant.outputs.flow_m3_s == 0.0
    assert not plant.cavitation_events


def test_start_up_through_the_sustaining_valve_never_goes_slack():
    # NPS-1 alone ramped as in the start-up plan's first phase: the first flow passes the valve once
    # NPS-1 lifts the line side above the set point, and the valve goes wide open (tank pressure) once
    # the flow holds the line full by itself; the line never falls below the sustained minimum.
    plant = MocPlant(CFG)
    plant.set_running(0, True)
    first_flow = wide_open = None
    lowest = np.inf
    for k in range(700):
        n1 = min(0.12 + 0.0008 * k, 0.65)
        out = plant.step((n1, 0.0), 2.0)
        if first_flow is None and out.flow_m3_s > 0.0:
            first_flow = out.time_s
        if wide_open is None and plant.delivery_valve_opening == 1.0:
            wide_open = out.time_s
        lowest = min(lowest, out.min_line_bar)
    assert first_flow is not None and wide_open is not None and 100.0 < first_flow < wide_open
    assert out.tank_pressure_bar == pytest.approx(CFG.pipeline.tank_pressure_bar)
    assert lowest >= CFG.limits.line_pressure_min_transient_bar + 0.3 - 1e-6
    assert not plant.cavitation_events
    assert out.flow_m3_s > 1.6 * plant.full_line_flow_m3_s


def test_after_a_stop_the_sustaining_valve_keeps_the_line_from_draining(operating_point):
    # Both stations trip from operation. With the valve left open onto the 1.5 bar tank (manual) the
    # line keeps draining into the tank farm through the slack delivery section (about 0.08 m3/s after
    # 20 min, docs/transient-model.md); the terminal's sustaining valve stops the outflow instead, and
    # far less vapour is left in the line (column separation during the run-down itself is the trip's,
    # not the valve's: the down-surges meet at the high points).
    speeds, q0 = operating_point
    vapour, flow = {}, {}
    for terminal in ("auto", "manual"):
        plant = MocPlant(CFG, q0, speeds, terminal=terminal)
        plant.set_running(0, False)
        plant.set_running(1, False)
        for _ in range(600):
            out = plant.step(speeds, 2.0)
        vapour[terminal] = plant.column_separation_summary()["open_vapour_m3"]
        flow[terminal] = out.flow_m3_s
        if terminal == "auto":
            assert 0.1 < plant.full_line_flow_m3_s < 0.2
            assert plant.delivery_valve_opening == 0.0
    assert flow["auto"] == 0.0
    assert flow["manual"] > 0.05
    assert vapour["auto"] < 0.5 * vapour["manual"]


def test_an_explicit_valve_command_hands_the_terminal_to_manual(operating_point):
    speeds, q0 = operating_point
    plant = MocPlant(CFG, q0, speeds)
    assert plant.terminal == "auto"
    plant.set_delivery_valve(False)
    assert plant.terminal == "manual" and plant.delivery_valve_opening == 0.0
    for _ in range(200):  # the packing line pushes far above the set point: nothing reopens the valve
        plant.step(speeds, 2.0)
    assert plant.outputs.flow_m3_s == 0.0
