"""Station PLC logic (plant_sim.plc), pure: watchdog, local mode, interlocks, trip latch.

The inputs here are round numbers, not a consistent plant state, so these tests switch the rate limit
and the pressure overrides off (``running_plcs``); tests/test_plc_defences.py tests those on real states.
"""

from __future__ import annotations

import pytest

from oilline.config import ConfigError, PlantConfig
from oilline.hydraulics.line import Line
from oilline.hydraulics.steady import feasible_flow_range, steady_flow, steady_point_for_flow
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
)

CFG = PlantConfig()
DT = 2.0
P_MAX = CFG.limits.pressure_max_bar  # 40 bar
SUCTION_MIN = CFG.pipeline.stations[1].suction_pressure_min_bar  # 8 bar


def inputs(n1=0.8, n2=0.5, s2=10.0, d1=28.0, d2=17.0) -> tuple[StationInputs, StationInputs]:
    return (StationInputs(n1, 1.0, d1), StationInputs(n2, s2, d2))


def cmds(hb, sp=(0.8, 0.5), run=(True, True), reset=(False, False), remote=(True, True)) -> SupervisorCommands:
    return SupervisorCommands(
        hb, tuple(StationCommand(r, z, s, m) for r, z, s, m in zip(run, reset, sp, remote, strict=True))
    )


def running_plcs(**kw) -> StationPlcs:
    kw = {"speed_rate_max_per_s": 10.0, "pressure_overrides": False} | kw
    return StationPlcs(PlcConfig(**kw), CFG, (True, True), (0.8, 0.5))


def test_remote_follows_the_setpoint_and_clamps_to_speed_max():
    plcs = running_plcs()
    drive = plcs.scan_commands(0.0, DT, cmds(1, sp=(0.9, 1.3)), inputs())
    assert drive.speed_targets == (0.9, CFG.pipeline.stations[1].speed_max)
    assert drive.running == (True, True)
    drive = plcs.scan_commands(DT, DT, cmds(2, sp=(0.9, 0.6), run=(True, False)), inputs())
    assert drive.running == (True, False) and drive.speed_targets == (0.9, 0.0)


def test_watchdog_goes_local_after_exactly_watchdog_cycles_and_comes_back():
    plcs = running_plcs(watchdog_cycles=3, local_hold_s=4.0, local_ramp_per_s=0.01)
    t = 0.0
    plcs.scan_commands(t, DT, cmds(7), inputs())  # heartbeat changes 0 -> 7
    for age in (1, 2):
        t += DT
        plcs.scan_commands(t, DT, cmds(7, sp=(1.0, 0.9)), inputs())
        assert plcs.heartbeat_age_cycles == age
        assert not any(s.local_mode for s in plcs.status()), f"local too early at age {age}"
    t += DT
    drive = plcs.scan_commands(t, DT, cmds(7, sp=(1.0, 0.9)), inputs(n1=0.83, n2=0.52))
    assert all(s.local_mode for s in plcs.status())
    assert drive.speed_targets == (0.83, 0.52), "local mode holds the last actual speed"
    assert plcs.take_write_backs() == [WriteBack(0, "remote_request", False), WriteBack(1, "remote_request", False)]
    # Hold for local_hold_s, then ramp toward the safe speed at local_ramp_per_s.
    t += DT
    drive = plcs.scan_commands(t, DT, cmds(7, remote=(False, False)), inputs())
    assert drive.speed_targets == (0.83, 0.52)
    t += DT
    drive = plcs.scan_commands(t, DT, cmds(7, remote=(False, False)), inputs())
    assert drive.speed_targets == pytest.approx((0.85, 0.50))  # 0.83 + 0.02 (capped), 0.52 - 0.02
    # The heartbeat alone does not bring the station back; the request alone does not either.
    t += DT
    plcs.scan_commands(t, DT, cmds(8, remote=(False, False)), inputs())
    assert all(s.local_mode for s in plcs.status())
    t += DT
    plcs.scan_commands(t, DT, cmds(8, remote=(True, True)), inputs())
    assert all(s.local_mode for s in plcs.status()), "remote request with a stale heartbeat"
    t += DT
    drive = plcs.scan_commands(t, DT, cmds(9, sp=(0.7, 0.55)), inputs())
    assert not any(s.local_mode for s in plcs.status())
    assert drive.speed_targets == (0.7, 0.55)


def test_local_mode_ignores_supervisor_run_and_setpoint():
    plcs = running_plcs(start_mode="local")
    drive = plcs.scan_commands(0.0, DT, cmds(0, sp=(1.0, 1.0), run=(False, False), remote=(False, False)), inputs())
    assert drive.running == (True, True) and drive.speed_targets == (0.8, 0.5)


def test_supervisor_release_goes_local_without_write_back():
    plcs = running_plcs()
    plcs.scan_commands(0.0, DT, cmds(1, remote=(True, False)), inputs())
    assert [s.local_mode for s in plcs.status()] == [False, True]
    assert plcs.take_write_backs() == []


def test_discharge_above_pmax_cuts_back_and_releases_with_hysteresis():
    plcs = running_plcs(cutback_step=0.02, cutback_release_per_cycle=0.01, cutback_hysteresis_bar=0.5)
    hb = 0
    t = 0.0

    def scan(d1, n1):
        nonlocal hb, t
        hb += 1
        t += DT
        drive = plcs.scan_commands(t, DT, cmds(hb, sp=(1.1, 0.5)), inputs(n1=n1, d1=d1))
        plcs.scan_interlocks(t, DT, inputs(n1=n1, d1=d1))
        return drive

    assert scan(39.9, 1.0).speed_targets[0] == 1.1
    assert not plcs.status()[0].cutback_active
    scan(41.0, 1.0)
    assert plcs.status()[0].cutback_active
    assert scan(40.5, 0.98).speed_targets[0] == pytest.approx(0.98)  # limit 1.0 - 0.02, then 0.98 - 0.02
    assert scan(39.7, 0.96).speed_targets[0] == pytest.approx(0.96)  # inside the hysteresis band: held
    assert scan(39.4, 0.96).speed_targets[0] == pytest.approx(0.96)  # released after this scan
    assert scan(39.4, 0.96).speed_targets[0] == pytest.approx(0.97)
    assert plcs.status()[0].cutback_active
    for _ in range(20):
        scan(39.0, 1.0)
    assert not plcs.status()[0].cutback_active
    assert scan(39.0, 1.0).speed_targets[0] == 1.1


def test_suction_trip_needs_the_delay_and_latches_until_reset():
    plcs = running_plcs(suction_trip_delay_s=4.0)
    hb = 0
    t = 0.0

    def cycle(s2, **kw):
        nonlocal hb, t
        hb += 1
        drive = plcs.scan_commands(t, DT, cmds(hb, **kw), inputs(s2=s2))
        t += DT
        plcs.scan_interlocks(t, DT, inputs(s2=s2))
        return drive

    cycle(SUCTION_MIN - 3.0)  # one spike: low at one sample only
    cycle(SUCTION_MIN + 1.0)
    assert not plcs.status()[1].tripped
    cycle(SUCTION_MIN - 0.1)  # low at t = 6, 8: 2 s < 4 s
    cycle(SUCTION_MIN - 0.1)
    assert not plcs.status()[1].tripped
    cycle(SUCTION_MIN - 0.1)  # t = 10: low for 4 s
    st = plcs.status()[1]
    assert st.tripped and not st.running and st.trip_cause is TripCause.SUCTION_LOW
    assert plcs.take_write_backs() == [WriteBack(1, "run", False)]
    # Latched: suction recovers and the supervisor keeps asking for run; still tripped, coil cleared again.
    drive = cycle(SUCTION_MIN + 2.0)
    assert plcs.status()[1].tripped and drive.running == (True, False)
    assert plcs.take_write_backs() == [WriteBack(1, "run", False)]
    # Reset clears the latch (the PLC clears the reset coil); the station starts on the next run command.
    drive = cycle(SUCTION_MIN + 2.0, run=(True, False), reset=(False, True))
    assert not plcs.status()[1].tripped and plcs.status()[1].trip_cause is TripCause.NONE
    assert drive.running == (True, False)
    assert plcs.take_write_backs() == [WriteBack(1, "trip_reset", False)]
    assert cycle(SUCTION_MIN + 2.0).running == (True, True)


def test_no_suction_trip_while_stopped_nps1_has_no_limit():
    plcs = StationPlcs(PlcConfig(pressure_overrides=False), CFG, (False, False), (0.0, 0.0))
    t = 0.0
    for hb in range(10):
        plcs.scan_commands(t, DT, cmds(hb, run=(True, False)), (StationInputs(0.3, 1.0, 5.0), StationInputs(0, 1.0, 1.0)))
        t += DT
        plcs.scan_interlocks(t, DT, (StationInputs(0.3, 1.0, 5.0), StationInputs(0, 1.0, 1.0)))
    assert not any(s.tripped for s in plcs.status())


def test_external_trip_and_reset_in_any_mode():
    plcs = running_plcs()
    plcs.trip(0)
    assert plcs.status()[0].trip_cause is TripCause.EXTERNAL and not plcs.status()[0].running
    drive = plcs.scan_commands(0.0, DT, cmds(1, reset=(True, False), run=(False, True)), inputs())
    assert not plcs.status()[0].tripped and drive.running == (False, True)


def test_config_errors_name_the_field(tmp_path):
    bad = tmp_path / "plc.toml"
    bad.write_text("[plc]\nwatchdog_cycles = 0\n")
    with pytest.raises(ConfigError, match=r"plc\.watchdog_cycles = 0.*ge 1"):
        load_plc_config(bad)
    bad.write_text("[plc]\nwatchdog_cycle = 3\n")
    with pytest.raises(ConfigError, match=r"plc\.watchdog_cycle"):
        load_plc_config(bad)
    with pytest.raises(ConfigError, match=r"plc\.local_safe_speed: \['NPS9'\] are not stations of the pipeline"):
        StationPlcs(PlcConfig(local_safe_speed={"NPS1": 0.8, "NPS9": 0.8}), CFG, (True, True), (0.8, 0.5))
    with pytest.raises(ConfigError, match=r"plc\.local_safe_speed\.NPS2 = 0\.3: outside"):
        StationPlcs(PlcConfig(local_safe_speed={"NPS1": 0.8, "NPS2": 0.3}), CFG, (True, True), (0.8, 0.5))
    assert load_plc_config() == PlcConfig()  # config/plc.toml states the defaults


def test_local_safe_speeds_come_from_the_plc_the_station_or_the_line():
    assert local_safe_speeds(PlcConfig(), CFG) == (0.85, 0.5)  # the stations' own (config/pipeline.toml)
    assert local_safe_speeds(PlcConfig(local_safe_speed={"NPS2": 0.6}), CFG) == (0.85, 0.6)
    # A station without one: the centre split in the middle of the feasible range, inside every limit.
    data = CFG.model_dump()
    for st in data["pipeline"]["stations"]:
        st["local_safe_speed"] = None
    bare = PlantConfig.model_validate(data)
    line = Line.from_config(bare)
    nu = bare.pipeline.viscosity_m2_s
    lo, hi = feasible_flow_range(line, nu)
    speeds = local_safe_speeds(PlcConfig(local_safe_speed={"NPS1": 0.86}), bare)
    assert speeds[0] == 0.86
    assert speeds[1] == pytest.approx(steady_point_for_flow(line, 0.5 * (lo + hi), nu, "centre").speeds[1])
    q = steady_flow(line, local_safe_speeds(PlcConfig(), bare), nu)
    point = steady_point_for_flow(line, q, nu, "centre", suction_margin_bar=0.0)
    assert lo < q < hi and point.feasible
