"""Station PLCs that defend themselves, pure logic: rate limit, pressure overrides, heartbeat order, local stop.

The overrides are checked against the plant model itself: at a real operating point the PLC's
prediction from its own three transmitters must equal the lumped model's profile at the new speed
before the flow has moved (the rigid column), and the cap must put the predicted pressure exactly at
its limit less the margin.
"""

from __future__ import annotations

import numpy as np
import pytest

from oilline.config import ConfigError, PlantConfig, load_plant_config
from oilline.hydraulics.line import Line, flow_derivative_m3_s2, pressure_profile
from oilline.hydraulics.steady import steady_point_for_flow
from oilline.scenarios import NoiseConfig
from oilline.signals import HEAD_FLOW, measurement_names
from oilline.tagcodec import counter_newer, next_counter
from plant_sim.model import LumpedPlant
from plant_sim.plc import (
    PlcConfig,
    StationCommand,
    StationInputs,
    StationPlcs,
    SupervisorCommands,
    TripCause,
    WriteBack,
    load_plc_config,
    local_safe_speeds,
    override_cap,
    predict_pressures,
    station_inputs,
)
from plant_sim.sensors import Sensors, true_signals

CFG = load_plant_config()
DT = 2.0
NU = 4e-6
LINE = Line.from_config(CFG)
LIM = CFG.limits
MARGIN = PlcConfig().override_margin_bar
S2_MIN = CFG.pipeline.stations[1].suction_pressure_min_bar


def steady(flow: float = 0.55) -> LumpedPlant:
    pt = steady_point_for_flow(LINE, flow, NU)
    return LumpedPlant(CFG, flow_m3_s=pt.flow_m3_s, speeds=tuple(pt.speeds))


def cmds(hb: int, sp=(0.8, 0.5), run=(True, True), reset=(False, False), remote=(True, True)) -> SupervisorCommands:
    return SupervisorCommands(
        hb, tuple(StationCommand(r, z, s, m) for r, z, s, m in zip(run, reset, sp, remote, strict=True))
    )


def plcs_at(plant: LumpedPlant, cfg: PlantConfig = CFG, **kw) -> StationPlcs:
    out = plant.outputs
    return StationPlcs(PlcConfig(**kw), cfg, tuple(out.running), tuple(out.speeds))


# ---------------------------------------------------------------- speed-command rate limit


def test_default_rate_limit_is_a_little_above_the_controllers_own():
    controller_rate = LIM.speed_rate_max_per_cycle / DT  # 0.01 /s
    plc = load_plc_config()
    assert plc == PlcConfig()
    assert controller_rate < plc.speed_rate_max_per_s <= 1.5 * controller_rate


def test_rate_limit_moves_the_target_toward_the_setpoint_and_never_slows_a_stop():
    plant = steady()
    n0 = plant.outputs.speeds
    plcs = plcs_at(plant)
    step = PlcConfig().speed_rate_max_per_s * DT  # 0.025 per 2 s scan
    inp = station_inputs(plant.outputs)
    drive = plcs.scan_commands(0.0, DT, cmds(1, sp=(1.1, 0.3)), inp)
    assert drive.speed_targets == pytest.approx((n0[0] + step, n0[1] - step))
    drive = plcs.scan_commands(DT, DT, cmds(2, sp=(1.1, 0.3)), inp)
    assert drive.speed_targets == pytest.approx((n0[0] + 2 * step, n0[1] - 2 * step))
    # A setpoint within one step is reached exactly.
    drive = plcs.scan_commands(2 * DT, DT, cmds(3, sp=(n0[0] + 2 * step + 0.001, n0[1] - 2 * step)), inp)
    assert drive.speed_targets == pytest.approx((n0[0] + 2 * step + 0.001, n0[1] - 2 * step))
    assert not any(s.override for s in plcs.status())
    # Run 0: target 0 at once (the drive's own ramp stops it), not 0.025 per scan.
    drive = plcs.scan_commands(3 * DT, DT, cmds(4, run=(True, False)), inp)
    assert drive.speed_targets[1] == 0.0 and drive.running == (True, False)
    # A start ramps from the drive's actual speed, here still spinning down at 0.4.
    coasting = (inp[0], StationInputs(0.4, inp[1].suction_bar, inp[1].discharge_bar))
    drive = plcs.scan_commands(4 * DT, DT, cmds(5, sp=(n0[0], 0.9)), coasting)
    assert drive.running == (True, True) and drive.speed_targets[1] == pytest.approx(0.4 + step)


def test_a_trip_and_local_modes_own_ramp_are_not_slowed_by_the_rate_limit():
    plant = steady()
    inp = station_inputs(plant.outputs)
    plcs = plcs_at(plant, local_hold_s=0.0, local_ramp_per_s=0.005, speed_rate_max_per_s=0.001)
    plcs.trip(1, TripCause.EXTERNAL, 0.0)
    drive = plcs.scan_commands(0.0, DT, cmds(1, sp=(0.83, 0.52)), inp)
    assert drive.speed_targets[1] == 0.0 and drive.running == (True, False)
    # The supervisor releases NPS-1 to local: its ramp toward the safe speed (0.85) is local_ramp_per_s
    # (0.01 per scan, no hold here), not the supervisor rate limit (0.002 per scan).
    n1 = inp[0].speed
    assert n1 + 0.02 < local_safe_speeds(PlcConfig(), CFG)[0]
    plcs.scan_commands(DT, DT, cmds(2, remote=(False, True)), inp)
    drive = plcs.scan_commands(2 * DT, DT, cmds(3, remote=(False, True)), inp)
    assert plcs.status()[0].local_mode and drive.speed_targets[0] == pytest.approx(n1 + 0.02)


# ---------------------------------------------------------------- pressure overrides


@pytest.mark.parametrize("k", [0, 1])
@pytest.mark.parametrize("dn", [0.025, -0.05, 0.2])
def test_prediction_is_the_rigid_column_profile_before_the_flow_moves(k, dn):
    """From its own speed, suction and discharge the PLC predicts exactly the lumped model's profile."""
    out = steady().outputs
    st = CFG.pipeline.stations[k]
    speeds = list(out.speeds)
    speeds[k] += dn
    q = out.flow_m3_s
    prof = pressure_profile(LINE, q, flow_derivative_m3_s2(LINE, q, speeds, NU), speeds, NU)
    pred = predict_pressures(station_inputs(out)[k], st, CFG, speeds[k])
    assert pred.flow_m3_s == pytest.approx(q, rel=1e-9)  # the flow from the pump curve
    assert pred.discharge_bar == pytest.approx(prof.discharge_bar[k], abs=1e-9)
    assert pred.suction_bar == pytest.approx(prof.suction_bar[k], abs=1e-9)
    assert pred.dp_bar == pytest.approx(prof.discharge_bar[k] - prof.suction_bar[k], abs=1e-9)
    # Head station: its suction is the supply tank (share 0). NPS-2 at 100 of 200 km: half and half.
    rise = pred.dp_bar - (out.discharge_bar[k] - out.suction_bar[k])
    share = st.position_km / CFG.pipeline.length_km
    assert pred.discharge_bar - out.discharge_bar[k] == pytest.approx(rise * (1 - share))
    assert out.suction_bar[k] - pred.suction_bar == pytest.approx(rise * share)
    # Once the flow moves (one 2 s model step) the pressures are at or below what was predicted.
    plant = steady()
    after = plant.step(tuple(speeds), DT)
    if dn > 0:
        assert after.discharge_bar[k] <= pred.discharge_bar + 1e-9
        assert after.discharge_bar[k] - after.suction_bar[k] <= pred.dp_bar + 1e-9


def test_each_override_caps_at_its_limit_less_the_margin():
    nps1, nps2 = CFG.pipeline.stations
    dp_max = LIM.station_dp_max_mpa * 10.0
    cases = [
        # (station, inputs, limit that binds, predicted value at the cap)
        (nps1, StationInputs(0.92, 1.0, 34.0), "dp", lambda p: p.dp_bar, dp_max - MARGIN),
        (nps2, StationInputs(0.75, 8.6, 24.0), "suction", lambda p: p.suction_bar, S2_MIN + MARGIN),
        (nps2, StationInputs(0.95, 18.0, 39.0), "discharge", lambda p: p.discharge_bar, LIM.pressure_max_bar - MARGIN),
    ]
    for st, inp, limit, value, at in cases:
        cap = override_cap(inp, st, CFG, MARGIN)
        assert cap.limit == limit, (st.name, cap)
        assert value(predict_pressures(inp, st, CFG, cap.speed)) == pytest.approx(at, abs=1e-9), st.name
        # Every other prediction at the cap is inside its limit.
        p = predict_pressures(inp, st, CFG, cap.speed)
        assert p.dp_bar <= dp_max - MARGIN + 1e-9 and p.discharge_bar <= LIM.pressure_max_bar - MARGIN + 1e-9
        if st.suction_pressure_min_bar is not None:
            assert p.suction_bar >= st.suction_pressure_min_bar + MARGIN - 1e-9
    # Already past a limit: the cap is below the present speed (it lowers the speed at once) ...
    inp = StationInputs(0.7, 7.9, 22.0)
    cap = override_cap(inp, nps2, CFG, MARGIN)
    assert cap.limit == "suction" and cap.speed < inp.speed
    assert predict_pressures(inp, nps2, CFG, cap.speed).suction_bar == pytest.approx(S2_MIN + MARGIN)
    # ... and when even a zero rise would not do, at the speed where the pumps just stop lifting the flow.
    inp = StationInputs(0.6, 5.0, 9.0)
    cap = override_cap(inp, nps2, CFG, MARGIN)
    assert predict_pressures(inp, nps2, CFG, cap.speed).dp_bar == pytest.approx(0.0, abs=1e-9)
    # The head station has no suction override (its suction is the tank's), whatever the suction reads.
    assert override_cap(StationInputs(0.5, 0.2, 10.0), nps1, CFG, MARGIN).limit == "dp"


def test_overrides_never_act_at_a_normal_operating_point():
    plant = steady()
    plcs = plcs_at(plant)
    n = plant.outputs.speeds
    drive = plcs.scan_commands(0.0, DT, cmds(1, sp=n), station_inputs(plant.outputs))
    assert drive.speed_targets == pytest.approx(n)
    assert not any(s.cutback_active or s.override for s in plcs.status())
    assert plcs.take_events() == []


def test_overrides_hold_every_limit_against_a_faulty_supervisor_and_end_when_it_stops():
    """1.1/1.1 every cycle on the lumped plant: the PLCs cap both stations; no limit is crossed."""
    plant = steady()
    plcs = plcs_at(plant)
    worst = {"discharge": 0.0, "dp": 0.0, "suction": np.inf}
    kinds = []
    for k in range(150):
        out = plant.outputs
        drive = plcs.scan_commands(out.time_s, DT, cmds(k + 1, sp=(1.1, 1.1)), station_inputs(out))
        for i, running in enumerate(drive.running):
            plant.set_running(i, running)
        out = plant.step(drive.speed_targets, DT)
        plcs.scan_interlocks(out.time_s, DT, station_inputs(out))
        worst["discharge"] = max(worst["discharge"], *out.discharge_bar)
        worst["dp"] = max(worst["dp"], *(d - s for s, d in zip(out.suction_bar, out.discharge_bar, strict=True)))
        worst["suction"] = min(worst["suction"], out.suction_bar[1])
        kinds += [(e.kind, e.station, e.detail.get("limit")) for e in plcs.take_events()]
    assert worst["discharge"] <= LIM.pressure_max_bar
    assert worst["dp"] <= LIM.station_dp_max_mpa * 10.0
    assert worst["suction"] >= S2_MIN
    st = plcs.status()
    assert not any(s.tripped for s in st) and all(s.running for s in st)
    assert [s.override for s in st] == ["dp", "suction"] and all(s.cutback_active for s in st)
    assert ("override_start", 0, "dp") in kinds and ("override_start", 1, "suction") in kinds
    assert plant.outputs.flow_m3_s > 0.68  # the most the line carries within every limit (0.692 m3/s)
    # The supervisor comes back to sense: the overrides end.
    n = steady().outputs.speeds
    for k in range(150, 200):
        out = plant.outputs
        plant.step(plcs.scan_commands(out.time_s, DT, cmds(k + 1, sp=n), station_inputs(out)).speed_targets, DT)
    assert not any(s.override for s in plcs.status())
    assert {(e.kind, e.station) for e in plcs.take_events()} >= {("override_end", 0), ("override_end", 1)}


def test_overrides_work_for_any_number_of_stations():
    data = CFG.model_dump()
    data["pipeline"]["stations"] = (*data["pipeline"]["stations"], {
        "name": "NPS3", "position_km": 150.0, "speed_min": 0.5, "speed_max": 1.1, "suction_pressure_min_bar": 6.0,
        "pump": {"a0_m": 300.0, "a1_s2_m5": 100.0}})
    cfg3 = PlantConfig.model_validate(data)
    plc = PlcConfig(local_safe_speed={"NPS3": 0.5})
    plcs = StationPlcs(plc, cfg3, (True, True, True), (0.9, 0.7, 0.6))
    inputs = (StationInputs(0.9, 1.0, 30.0), StationInputs(0.7, 10.0, 20.0), StationInputs(0.6, 6.1, 12.0))
    drive = plcs.scan_commands(0.0, DT, SupervisorCommands(1, (StationCommand(True, False, 0.9),) * 3), inputs)
    st3 = cfg3.pipeline.stations[2]
    assert plcs.status()[2].override == "suction"
    assert drive.speed_targets[2] < 0.6  # below its present speed: raises its suction at once
    p = predict_pressures(inputs[2], st3, cfg3, drive.speed_targets[2])
    assert p.suction_bar == pytest.approx(st3.suction_pressure_min_bar + MARGIN)
    assert p.suction_bar - inputs[2].suction_bar == pytest.approx(-(p.dp_bar - 5.9) * 0.75)  # x / L = 150 / 200


# ---------------------------------------------------------------- heartbeat: serial-number order


def test_counter_newer_is_serial_number_order_with_wrap_around():
    assert counter_newer(1, 0) and counter_newer(0, 65535) and counter_newer(3, 65534)
    assert not counter_newer(7, 7) and not counter_newer(6, 7) and not counter_newer(65535, 0)
    assert counter_newer(7 + 32767, 7) and not counter_newer(7 + 32768, 7)
    for old in (0, 1, 32767, 32768, 65535):
        assert counter_newer(next_counter(old), old)
        assert not counter_newer(old, next_counter(old))


def test_a_repeated_or_older_heartbeat_counts_as_missing():
    plant = steady()
    inp = station_inputs(plant.outputs)
    plcs = plcs_at(plant, watchdog_cycles=3)
    t = 0.0
    for hb in (65534, 65535, 0, 1):  # wraps: each one is newer
        plcs.scan_commands(t, DT, cmds(hb), inp)
        assert plcs.heartbeat_age_cycles == 0, hb
        t += DT
    for k, hb in enumerate((1, 0, 65000), start=1):  # repeated, older, much older: all missing
        plcs.scan_commands(t, DT, cmds(hb), inp)
        t += DT
        assert plcs.heartbeat_age_cycles == k
    assert plcs.watchdog_expired and all(s.local_mode for s in plcs.status())
    plcs.scan_commands(t, DT, cmds(2), inp)  # newer than 1 (the newest seen), and remote requested
    assert plcs.heartbeat_age_cycles == 0 and not any(s.local_mode for s in plcs.status())


def test_the_first_heartbeat_may_resume_a_counter_from_anywhere():
    plant = steady()
    inp = station_inputs(plant.outputs)
    plcs = plcs_at(plant)
    plcs.scan_commands(0.0, DT, cmds(40001), inp)  # a supervisor that kept running across a plant restart
    assert plcs.heartbeat_age_cycles == 0
    plcs.scan_commands(DT, DT, cmds(40000), inp)
    assert plcs.heartbeat_age_cycles == 1


# ---------------------------------------------------------------- local stop


def test_local_stop_latches_refuses_run_and_releases():
    plant = steady()
    inp = station_inputs(plant.outputs)
    plcs = plcs_at(plant)
    plcs.local_stop(1, 10.0, source="test")
    st = plcs.status()[1]
    assert st.stopped_locally and not st.running and not st.run_command
    assert plcs.take_write_backs() == [WriteBack(1, "run", False)]  # the run coil is cleared
    # While latched: a run command is refused (coil cleared again); a trip reset does not release it.
    for hb in (1, 2):
        drive = plcs.scan_commands(10.0 + hb * DT, DT, cmds(hb, reset=(False, True)), inp)
        assert drive.running == (True, False) and drive.speed_targets[1] == 0.0
        assert WriteBack(1, "run", False) in plcs.take_write_backs()
        assert plcs.status()[1].stopped_locally
    plcs.local_release(1, 20.0, source="test")
    st = plcs.status()[1]
    assert not st.stopped_locally and not st.running
    # The station starts on the next run command, from its actual speed at the rate limit.
    drive = plcs.scan_commands(22.0, DT, cmds(3, sp=(0.83, 0.3)), (inp[0], StationInputs(0.0, 12.0, 12.0)))
    assert drive.running == (True, True) and drive.speed_targets[1] == pytest.approx(0.025)
    assert plcs.take_write_backs() == []
    events = [(e.kind, e.station, e.t_s) for e in plcs.take_events()]
    assert ("local_stop", 1, 10.0) in events and ("local_release", 1, 20.0) in events


def test_status_word_bits_include_the_local_stop():
    from oilline.tags import load_tag_table

    table = load_tag_table()
    for st in ("nps1", "nps2"):
        assert table.tag(f"{st}_status_word").bits[5] == "stopped_locally"
    assert [table.tag(f"nps{k}_stopped_locally").address for k in (1, 2)] == [9, 10]
    assert table.tag("lockstep_mode").address == 8


# ---------------------------------------------------------------- configuration


def test_plc_config_validates_the_new_keys(tmp_path):
    bad = tmp_path / "plc.toml"
    for text, match in [
        ('allowed_writers = ["10.0.0.0/33"]', r"plc\.allowed_writers.*not an IP address or CIDR"),
        ('allowed_writers = ["controller"]', r"plc\.allowed_writers.*not an IP address or CIDR"),
        ("allowed_writers = []", r"plc\.allowed_writers"),
        ("speed_rate_max_per_s = 0.0", r"plc\.speed_rate_max_per_s = 0\.0.*gt 0"),
        ("override_margin_bar = -0.1", r"plc\.override_margin_bar = -0\.1.*ge 0"),
        ("pressure_overide = false", r"plc\.pressure_overide"),
    ]:
        bad.write_text(f"[plc]\n{text}\n")
        with pytest.raises(ConfigError, match=match):
            load_plc_config(bad)
    bad.write_text('[plc]\nallowed_writers = ["127.0.0.1", "172.28.0.0/24", "::1"]\n')
    assert [str(n) for n in load_plc_config(bad).writer_networks()] == ["127.0.0.1/32", "172.28.0.0/24", "::1/128"]


# ---------------------------------------------------------------- the head-station meter


def test_head_meter_has_its_own_noise_stream_and_leaves_the_others_bit_identical():
    names = measurement_names(CFG.pipeline)
    assert names[-2:] == ["tank_pressure_bar", HEAD_FLOW]
    out = steady().outputs
    true = true_signals(out, CFG.pipeline)
    assert true[HEAD_FLOW] == out.flow_m3_s
    noise = NoiseConfig(seed=1)
    with_head = Sensors(noise, names)
    without = Sensors(noise, names[:-1])
    head = []
    for k in range(50):
        a, b = with_head.read(true, 2.0 * k), without.read(true, 2.0 * k)
        assert {n: a[n] for n in names[:-1]} == b  # bit for bit
        head.append(a[HEAD_FLOW] - true[HEAD_FLOW])
    assert np.std(head) == pytest.approx(noise.flow_sigma_m3_s, rel=0.3)  # the flow meter's noise
    ref = np.random.default_rng([noise.seed, 1]).standard_normal(50) * noise.flow_sigma_m3_s
    assert head == pytest.approx(list(ref), abs=1e-15)


def test_the_offline_study_applies_local_stop_events():
    from controller.settings import load_controller_settings
    from oilline.scenarios import Scenario
    from oilpipe.study import run_scenario

    sc = Scenario.model_validate({
        "name": "local-stop", "duration_s": 160.0, "start_from_rest": False,
        "events": [{"kind": "local_stop", "t_s": 40.0, "station": "NPS2", "end_s": 100.0}],
    })
    rec = run_scenario(sc, CFG, load_controller_settings(), "pid")
    t, running = rec.column("t_s"), rec.column("nps2_running")
    assert running[t < 40.0].all()
    assert not running[(t >= 42.0) & (t <= 100.0)].any()  # stopped from the step after the event on
    stopped = [r["t_s"] for r in rec.rows if r["nps2_speed"] == 0.0]
    assert stopped and min(stopped) > 40.0  # the drive ramps down to rest
