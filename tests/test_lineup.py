"""Station line-ups (issue 12): feasible ranges checked on the plant, re-planning after a trip, changes on
demand (advised and applied, or automatic), a stop that never raises pressure, and both controllers
reporting an unreachable setpoint the same way. Judged on the plant's truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.lineup import VISCOSITY_BUCKET, LineupAnalysis, LineupMap
from controller.settings import load_controller_settings
from oilline.config import load_plant_config
from oilline.hydraulics.line import Line
from oilline.hydraulics.steady import steady_flow
from oilline.scenarios import (
    CommandEvent,
    LineupEvent,
    NoiseConfig,
    Scenario,
    SetpointStep,
    StationTripEvent,
    ViscosityStep,
)
from oilpipe.study import evaluate, run_scenario
from plant_sim.model import LumpedPlant

PLANT = load_plant_config()
SETTINGS = load_controller_settings()
LINE = Line.from_config(PLANT)
LIM = PLANT.limits
BOTH, HEAD, TAIL = (0, 1), (0,), (1,)


def _settings(mode: str):
    return SETTINGS.model_copy(update={"lineup": SETTINGS.lineup.model_copy(update={"mode": mode})})


@pytest.fixture(scope="module")
def analysis() -> LineupAnalysis:
    return LineupAnalysis(PLANT, SETTINGS.split.suction_margin_bar, SETTINGS.lineup.pressure_margin_bar)


def _settle(speeds, running, nu, flow):
    plant = LumpedPlant(PLANT, flow_m3_s=flow, speeds=tuple(speeds))
    for k, on in enumerate(running):
        plant.set_running(k, on)
    plant.set_viscosity(nu)
    for _ in range(600):
        out = plant.step(tuple(speeds), 2.0)
    return out


def _bucket(nu: float) -> float:
    """The viscosity the analysis computes a range at (its cache's 5 % buckets)."""
    return VISCOSITY_BUCKET ** round(math.log(nu) / math.log(VISCOSITY_BUCKET))


@pytest.mark.parametrize("nu", [_bucket(3e-6), _bucket(4e-6), _bucket(8e-6)])
def test_every_range_holds_on_the_plant_and_ends_at_a_limit(analysis, nu):
    ranges = analysis.ranges(nu)
    assert ranges[BOTH] is not None and ranges[HEAD] is not None
    for lineup, rng in ranges.items():
        if rng is None:
            continue
        for q in (rng.flow_min_m3_s, 0.5 * (rng.flow_min_m3_s + rng.flow_max_m3_s), rng.flow_max_m3_s):
            speeds = analysis.point(lineup, q, nu)
            assert speeds is not None, (lineup, q)
            running = [k in lineup for k in range(2)]
            assert all((s == 0.0) != on for s, on in zip(speeds, running, strict=True))
            # Independently: the plant's own hydraulics settle at that flow and hold every limit.
            assert steady_flow(LINE, speeds, nu) == pytest.approx(q, rel=2e-3)
            out = _settle(speeds, running, nu, q)
            assert out.flow_m3_s == pytest.approx(q, rel=2e-3)
            assert out.max_pressure_bar <= LIM.pressure_max_bar + 1e-6
            assert out.min_line_bar >= LIM.line_pressure_min_bar - 1e-6
            assert max(out.station_dp_mpa) <= LIM.station_dp_max_mpa + 1e-6
            if running[1]:
                assert out.suction_bar[1] >= 8.0
        # Just beyond either end no split holds the limits.
        assert analysis.point(lineup, rng.flow_max_m3_s + 0.003, nu) is None
        if rng.flow_min_m3_s > 0.01:
            assert analysis.point(lineup, rng.flow_min_m3_s - 0.003, nu) is None


def test_the_head_station_alone_covers_what_two_cannot(analysis):
    """NPS-1 alone holds about 0.55 m3/s at 4e-6; at high viscosity two stations cannot go below about
    0.50 m3/s, and NPS-1 alone can; NPS-2 alone holds nothing (the inlet cannot feed its suction)."""
    assert analysis.feasible_range(HEAD, 4e-6).flow_max_m3_s == pytest.approx(0.55, abs=0.02)
    assert analysis.feasible_range(TAIL, 4e-6) is None
    both, head = analysis.feasible_range(BOTH, 8e-6), analysis.feasible_range(HEAD, 8e-6)
    assert both.flow_min_m3_s > 0.45
    assert head.contains(0.45) and not both.contains(0.45)


def test_the_map_follows_the_range(analysis):
    m = LineupMap(analysis, HEAD, 4e-6)
    assert m.speeds(m.flow_max_m3_s + 0.1) == m.speeds(m.flow_max_m3_s)  # clipped
    assert m.speeds(0.45)[1] == 0.0
    assert m.flow_for_speeds(m.speeds(0.45)) == pytest.approx(0.45, rel=2e-3)


def _steady(setpoint, nu=4e-6, events=(), duration=2400.0, setpoints=()):
    return Scenario(name="lineup", duration_s=duration, start_from_rest=False, startup_s=0.0,
                    setpoint=(SetpointStep(t_s=0.0, flow_m3_s=setpoint), *setpoints),
                    viscosity=(ViscosityStep(t_s=0.0, m2_s=nu),),
                    noise=NoiseConfig(flow_sigma_m3_s=0.005, pressure_sigma_bar=0.02, seed=3), events=tuple(events))


def _col(rec, key) -> np.ndarray:
    """A column of the record, text columns included."""
    return np.array([r[key] for r in rec.rows])


def _after(rec, t0, key):
    return _col(rec, key)[rec.column("t_s") >= t0]


@pytest.mark.parametrize("controller", ["mpc", "pid"])
def test_a_trip_re_plans_onto_the_head_station(analysis, controller):
    sc = _steady(0.60, events=[StationTripEvent(t_s=600.0, station="NPS2")])
    rec = run_scenario(sc, PLANT, SETTINGS, controller)
    m = evaluate(rec)
    assert m["limit_violation_cycles"] == 0
    modes = set(_after(rec, 600.0, "mode"))
    assert "Stopping" not in modes and "Stopped" not in modes, modes
    # The line goes on at the largest flow NPS-1 alone holds, within the band of it.
    q_max = analysis.feasible_range(HEAD, 4e-6).flow_max_m3_s
    late = _after(rec, 1500.0, "flow_true_m3_s")
    assert np.all(np.abs(late - q_max) < 0.02 * q_max), (late.min(), late.max(), q_max)
    # Both controllers say so the same way: the setpoint unreachable, on NPS1 alone.
    assert all(_after(rec, 1500.0, "setpoint_unreachable"))
    assert set(_after(rec, 1500.0, "lineup")) == {"NPS1"}
    # Nothing is commanded to the tripped station.
    assert np.all(_after(rec, 602.0, "nps2_speed_cmd") == 0.0)


@pytest.mark.parametrize("controller", ["mpc", "pid"])
def test_a_commanded_stop_never_raises_pressure(controller):
    sc = _steady(0.62, events=[CommandEvent(t_s=600.0, command="stop")], duration=2400.0)
    rec = run_scenario(sc, PLANT, SETTINGS, controller)
    assert evaluate(rec)["limit_violation_cycles"] == 0
    p1 = _after(rec, 600.0, "nps1_discharge_bar")
    flow = _after(rec, 600.0, "flow_true_m3_s")
    assert p1.max() <= p1[0] + 0.3, (p1[0], p1.max())  # not raised on the way down (noise-free truth)
    assert flow.max() <= flow[0] + 0.002
    assert flow[-1] < 0.05 and set(_after(rec, 2300.0, "mode")) == {"Stopped"}


def test_a_stop_after_a_trip_commands_only_the_station_left():
    sc = _steady(0.55, events=[StationTripEvent(t_s=400.0, station="NPS2"), CommandEvent(t_s=1200.0, command="stop")])
    rec = run_scenario(sc, PLANT, SETTINGS, "mpc")
    assert evaluate(rec)["limit_violation_cycles"] == 0
    assert np.all(_after(rec, 402.0, "nps2_speed_cmd") == 0.0)
    p1 = _after(rec, 1200.0, "nps1_discharge_bar")
    assert p1.max() <= p1[0] + 0.3


def test_advise_then_apply_the_advised_lineup(analysis):
    """At high viscosity two stations cannot go as low as 0.45: the controller advises NPS-1 alone, and the
    operator's apply starts the planned change; the line then holds the setpoint."""
    sc = _steady(0.55, nu=8e-6, setpoints=(SetpointStep(t_s=300.0, flow_m3_s=0.45),),
                 events=[LineupEvent(t_s=600.0)])
    rec = run_scenario(sc, PLANT, _settings("advise"), "mpc")
    assert evaluate(rec)["limit_violation_cycles"] == 0
    t = rec.column("t_s")
    before = [r for r in rec.rows if 400.0 <= r["t_s"] < 600.0]
    assert all(r["lineup"] == "NPS1+NPS2" for r in before)
    assert all(r["setpoint_unreachable"] for r in before[10:])
    assert all("NPS1" in str(r.get("lineup_advice", "")) for r in before[10:])
    applied = [tr for tr in rec.transitions if "applied by scenario" in tr["reason"]]
    assert applied, rec.transitions
    flow = rec.column("flow_true_m3_s")
    late = (t > 1500.0)
    assert set(_col(rec, "lineup")[late]) == {"NPS1"}
    assert np.abs(flow[late] - 0.45).max() < 0.02 * 0.45


def test_apply_is_refused_when_nothing_is_advised():
    sc = _steady(0.55, events=[LineupEvent(t_s=300.0)], duration=600.0)
    rec = run_scenario(sc, PLANT, _settings("advise"), "mpc")
    refused = [tr for tr in rec.transitions if "refused" in tr["reason"]]
    assert refused and "no line-up is advised" in refused[0]["reason"]
    assert set(_col(rec, "lineup")) == {"NPS1+NPS2"}


@pytest.mark.parametrize("controller", ["mpc", "pid"])
def test_auto_changes_lineup_and_back(controller):
    sc = _steady(0.55, nu=8e-6, duration=3600.0,
                 setpoints=(SetpointStep(t_s=300.0, flow_m3_s=0.45), SetpointStep(t_s=1800.0, flow_m3_s=0.58)))
    rec = run_scenario(sc, PLANT, _settings("auto"), controller)
    assert evaluate(rec)["limit_violation_cycles"] == 0
    t = rec.column("t_s")
    flow = rec.column("flow_true_m3_s")
    lineup = _col(rec, "lineup")
    mid = (t > 1200.0) & (t < 1800.0)
    assert set(lineup[mid]) == {"NPS1"}
    assert np.abs(flow[mid] - 0.45).max() < 0.02 * 0.45
    late = t > 3000.0
    assert set(lineup[late]) == {"NPS1+NPS2"}
    assert np.abs(flow[late] - 0.58).max() < 0.02 * 0.58


def test_start_from_rest_on_the_head_station_alone():
    sc = Scenario(name="head-start", duration_s=2400.0, startup_s=900.0, start_from_rest=True,
                  setpoint=(SetpointStep(t_s=0.0, flow_m3_s=0.42),), viscosity=(ViscosityStep(t_s=0.0, m2_s=8e-6),),
                  noise=NoiseConfig(seed=2))
    rec = run_scenario(sc, PLANT, _settings("auto"), "mpc")
    assert evaluate(rec)["limit_violation_cycles"] == 0
    assert np.all(rec.column("nps2_speed_cmd") == 0.0)  # NPS-2 never runs
    late = _after(rec, 1500.0, "flow_true_m3_s")
    assert np.abs(late - 0.42).max() < 0.02 * 0.42


def test_two_station_intervals_agree_with_the_linear_program():
    """The pair check (intervals on the free rise) and the max-margin split without a solver against HiGHS:
    the same feasible flows, the same best margin (the split may differ only where the margin ties)."""
    a = LineupAnalysis(PLANT)
    checked = 0
    for nu in (VISCOSITY_BUCKET**a.bucket(v) for v in (3e-6, 1e-5, 4e-5, 8e-5)):  # the ranges' viscosities
        rng = a.feasible_range(BOTH, nu)
        assert rng is not None
        for q in np.linspace(rng.flow_min_m3_s - 0.02, rng.flow_max_m3_s + 0.02, 30):
            lp, pair = a._solve(BOTH, float(q), nu), a._solve_pair(BOTH, float(q), nu)
            near_edge = min(abs(q - rng.flow_min_m3_s), abs(q - rng.flow_max_m3_s)) < 1e-4
            if not near_edge:
                assert (lp is None) == (pair is None), (nu, q)
                assert (lp is None) == (not rng.contains(float(q))), (nu, q)
            if lp is not None and pair is not None:
                assert pair[0] == pytest.approx(lp[0], abs=1e-6), (nu, q)
                checked += 1
    assert checked >= 60


def test_a_change_that_starts_a_station_waits_for_its_rise_and_starts_from_the_applied_speeds(analysis):
    """A station that starts delivers no rise below its zero-rise speed at the flow: the plan keeps the others'
    rises until it can (the lead), and it starts from the speeds applied, not from the map's for the flow."""
    from controller.lineup_plan import LineupPlanner
    from controller.split import SplitMap
    from oilline.hydraulics.pump import speed_for_pressure_rise

    nu = _bucket(7e-6)
    planner = LineupPlanner(analysis, SplitMap(PLANT), SETTINGS.lineup, cycle_s=2.0)
    assert planner.after_stop(HEAD, nu) is not None
    applied = (0.9, 0.0)  # a little off the map's speed for the flow: the map's viscosity is not the oil's
    flow = steady_flow(LINE, applied, nu)
    ch = planner.start_change(BOTH, flow, nu, 100.0, "test", 0.52, speeds_now=applied)
    assert ch is not None
    rho = PLANT.pipeline.density_kg_m3
    zero_rise = speed_for_pressure_rise(0.0, flow, PLANT.pipeline.stations[1].pump, rho)
    assert ch.lead_s >= zero_rise / LIM.speed_rate_max_per_cycle * 2.0
    for t in np.arange(100.0, 100.0 + ch.lead_s, 2.0):
        speeds, run = planner.change_speeds(float(t))
        assert speeds[0] == pytest.approx(applied[0], abs=1e-6)  # NPS-1 holds its rise through the lead
        assert run == (True, True)
    assert planner.change_speeds(100.0 + ch.lead_s + 30.0)[0][0] < applied[0] - 1e-3  # then hands over
    # The lead is part of the change, which takes what it is configured to.
    assert ch.duration_s == SETTINGS.lineup.change_duration_s and ch.lead_s <= 0.5 * ch.duration_s
    assert not ch.done(100.0 + ch.duration_s - 2.0) and ch.done(100.0 + ch.duration_s)


def test_a_change_that_only_stops_a_station_takes_the_share_of_the_time_its_rise_is(analysis):
    """A whole station's rise is handed over in change_duration_s; NPS-2 near its speed floor hands its few
    bar over in less, never under half of it; more rise to hand over, more time (campaign seed 2, run 3)."""
    from controller.lineup_plan import LineupPlanner
    from controller.split import SplitMap

    nu = _bucket(4e-6)
    full = SETTINGS.lineup.change_duration_s
    both = analysis.feasible_range(BOTH, nu)
    q = both.flow_min_m3_s + 0.002
    durations = []
    # On the map's split NPS-2 carries a few bar there; with NPS-1 slowed and NPS-2 fast, most of the rise.
    for speeds in (analysis.point(BOTH, q, nu), (0.6, 0.97)):
        planner = LineupPlanner(analysis, SplitMap(PLANT), SETTINGS.lineup, cycle_s=2.0)
        ch = planner.start_change(HEAD, q, nu, 100.0, "test", 0.46, speeds_now=speeds)
        assert ch is not None and ch.lead_s == 0.0
        assert 0.5 * full <= ch.duration_s < full
        assert ch.duration_s % 2.0 == pytest.approx(0.0)
        assert not ch.done(100.0 + ch.duration_s - 2.0) and ch.done(100.0 + ch.duration_s)
        # The plan ends on NPS-1 alone at the new setpoint.
        end, run = planner.change_speeds(100.0 + ch.duration_s)
        assert run == (True, False) and end[1] == 0.0
        assert steady_flow(LINE, end, nu) == pytest.approx(ch.flow_to_m3_s, rel=5e-3)
        durations.append(ch.duration_s)
    assert durations[0] == 0.5 * full < durations[1]


def test_the_change_trim_closes_on_the_flow_and_is_bounded():
    from controller.lineup_trim import ChangeTrim

    trim = ChangeTrim(2.0, kc=0.9, ti_s=30.0, filter_s=4.0, max_speed_trim=0.05)
    planned = (0.85, 0.45)
    # The flow 10 l/s short of the plan: the staying station speeds up, more with every cycle (integral).
    first = trim.step(planned, 0.52, 0.51, [0], LINE, 5e-6)
    later = [trim.step(planned, 0.52, 0.51, [0], LINE, 5e-6) for _ in range(5)][-1]
    assert first[1] == later[1] == 0.45  # only the staying station is trimmed
    assert planned[0] < first[0] < later[0]
    # A bad meter holds the trim as it is.
    assert trim.step(planned, 0.52, None, [0], LINE, 5e-6) == pytest.approx(later)
    # Far short for long: never more than its bound.
    for _ in range(500):
        out = trim.step(planned, 0.60, 0.40, [0], LINE, 5e-6)
    assert out[0] == pytest.approx(planned[0] + 0.05)
    trim.reset()
    assert trim.step(planned, 0.52, 0.52, [0], LINE, 5e-6) == pytest.approx(planned)


@pytest.mark.parametrize("controller", ["mpc", "pid"])
def test_a_change_at_the_edge_of_both_ranges_keeps_the_flow_in_the_band(controller):
    """Campaign seed 3, run 193 (6.98e-6 m2/s, 0.517 m3/s at the top of NPS-1's range, meter noise
    0.0104 m3/s): the change back to both stations took the flow 15 l/s under the setpoint for a minute,
    its plan started from one sample of the meter, handed NPS-1's rise over while NPS-2 was still ramping
    and ran open loop. The PID calls the setpoint out of reach of both stations after 10 min and runs the
    change both ways; the MPC, which takes the oil's viscosity from its settling hold, holds it on both
    and never calls it out of reach."""
    from oilpipe.campaign import judge, sample_scenario

    sc = sample_scenario(3, 193)
    rec = run_scenario(sc, PLANT, _settings("auto"), controller)
    changed_back = any("line-up change done: running on NPS1+NPS2" in tr["reason"] for tr in rec.transitions)
    assert changed_back == (controller == "pid")
    if controller == "mpc":
        assert not any("line-up change" in tr["reason"] for tr in rec.transitions)
    verdict = judge(sc, rec, evaluate(rec), feasible=True)
    assert verdict["limit_violation_cycles"] == 0
    assert verdict["outside_band_quiet_s"] == 0.0, verdict


def test_an_unreachable_call_while_the_mpc_learns_the_line_starts_no_change():
    """The same run with an MPC that starts from the datasheet's oil (no viscosity seed): in its first
    minute it calls the setpoint out of reach of both stations (its model is another oil's); within
    ``lineup.dwell_s`` of its taking command that starts no change (a controller's model is only as
    good as what it has learned of the line)."""
    from oilpipe.campaign import judge, sample_scenario

    base = _settings("auto")
    mpc = base.adaptive.mpc.model_copy(update={"viscosity_seed_samples": 0})
    settings = base.model_copy(update={"adaptive": base.adaptive.model_copy(update={"mpc": mpc})})
    sc = sample_scenario(3, 193)
    rec = run_scenario(sc, PLANT, settings, "mpc")
    first_minute = [r["status"] for r in rec.rows if r["t_s"] <= 60.0]
    assert "setpoint_unreachable" in first_minute
    assert not any("line-up change" in tr["reason"] for tr in rec.transitions)
    verdict = judge(sc, rec, evaluate(rec), feasible=True)
    assert verdict["limit_violation_cycles"] == 0
    assert verdict["outside_band_quiet_s"] == 0.0, verdict
