"""Shared fixtures, and the tiers of the suite (docs/testing.md).

Every test gets its **kind**, one of two markers, from the table ``MODULES`` below (by its module):

- ``unit``: pure numerics and logic in this process: no child process, no socket, no server.
- ``integration``: real processes (the plant, the controller, the commands, external tools) or
  real servers and sockets over loopback.

and, where it applies, one or both of:

- ``realtime``: the outcome depends on real-time clocks: a plant or controller on a wall clock
  (``--time-scale``), a wall-time watchdog, latency or jitter, a real-time lockout. A loaded
  machine can make such a test slower to pass, so it is kept out of the fast tier.
- ``slow``: takes more than about 10 s on this project's 2-core machine, and every other test the fast
  tier cannot afford: the fast tier must run in under 60 s, and the tests under 10 s alone took 7.7
  min (measured, ``pytest --durations=0``). So a test is ``slow`` when one of its cases takes 1 s or
  more, or its cases together 3 s or more, and so is every test that shares a costly module fixture
  with one (else the fixture's cost moves to the next test). A module is ``slow`` as a whole when
  every test of it is. The measured figure is beside each entry.

A whole module is ``realtime`` or ``slow`` by ``MODULES``; single tests by ``TESTS`` (by test function:
every parameter case of it; a kind there replaces the module's). The tiers (markers registered in
pyproject.toml, ``--strict-markers``):

    pytest -m "not slow and not realtime"    # the fast tier: under 60 s
    pytest -m unit                           # in-process only
    pytest                                   # everything (the README's command)

A module missing from ``MODULES`` is marked ``integration`` and gets a warning naming it: add it.
"""

from __future__ import annotations

import pytest

from oilline.config import PlantConfig
from oilline.hydraulics.line import Line

UNIT, INTEG, RT, SLOW = "unit", "integration", "realtime", "slow"

# module -> its kind, then the markers every test of it gets. The figures: wall time of the module's
# tests on the 2-core machine (pytest --durations, call + setup + teardown), where it is slow as a whole.
MODULES: dict[str, tuple[str, ...]] = {
    # --- unit: pure numerics and logic, in-process
    "test_config": (UNIT,),                    # config and scenario files, validation messages
    "test_hydraulics": (UNIT,),                # friction, pumps, profiles against independent numbers
    "test_steady_n_stations": (UNIT,),         # steady states and load splits of 1-5 station lines
    "test_n_station_study": (UNIT, SLOW),      # the PID closed loop on 1, 3 and 5 station lines (offline study); 22 s
    "test_mpc_n_stations": (UNIT,),            # the MPC's pressure map against the profile on 1, 2, 3, 5 stations
    "test_trunk_line": (UNIT, SLOW),           # the 520 km line's scenarios, the energy of a run, a trip's surge
    "test_kalman": (UNIT,),                    # Kalman filter, NIS monitor
    "test_rls": (UNIT,),                       # recursive least squares
    "test_metrics": (UNIT,),                   # metric functions on synthetic signals
    "test_lineup": (UNIT,),                    # line-up decisions on the lumped plant
    "test_moc_core": (UNIT,),                  # MOC against closed-form solutions
    "test_moc_plant": (UNIT,),                 # MOC plant on the study line
    "test_moc_scenarios": (UNIT,),             # built-in transient scenarios
    "test_moc_closed_loop": (UNIT,),           # controllers against the MOC plant (offline loop)
    "test_mpc_qp": (UNIT,),                    # MPC formulation, real QPs
    "test_mpc_closed_loop": (UNIT,),           # MPC against the lumped plant (in-process harness)
    "test_mpc_diagnostics": (UNIT,),           # the MPC's typed cycle report and its mapping
    "test_mpc_fast_cycle": (UNIT,),            # condensed QP, persistent DAQP, row selection against their specs
    "test_mpc_warm_restart": (UNIT,),          # MPC state saved and restored
    "test_mpc_viscosity_seed": (UNIT,),        # the cold start's viscosity from the steady balance
    "test_noise_adaptation": (UNIT,),          # meter noise learned from the innovations
    "test_plc": (UNIT,),                       # station PLC logic
    "test_plc_defences": (UNIT,),              # PLC defences on real plant states
    "test_redundancy": (UNIT,),                # analytical redundancy, transmitter faults
    "test_safety_layer": (UNIT,),              # the safety layer against random controllers
    "test_safety_modes_validation": (UNIT,),   # clamp, mode machine, validation, start-up plans
    "test_tags": (UNIT,),                      # tag table and codec
    "test_operator_script": (UNIT,),           # a scenario's operator events on a real control core
    "test_dispatch_units": (UNIT,),            # users, alarm book, dispatch config (no network)
    "test_shipped_historian": (UNIT, SLOW),    # historian export/info through the command; 11 s (6 tests)
    "test_shipped_watchdog": (UNIT,),          # the watchdog timer with an injected clock (+ one real run)
    "test_service_config": (UNIT,),            # service config, metrics page (+ a command, a real tick)
    # --- integration: real processes, servers, sockets over loopback, external tools
    "test_architecture": (INTEG,),             # import-linter on the tree (a child process)
    "test_campaign": (INTEG,),                 # `oilpipe campaign` through the command
    "test_deploy": (INTEG,),                   # hadolint, check-jsonschema, kubectl kustomize
    "test_deploy_podman": (INTEG, SLOW),       # the manifests under podman kube play (root, podman); 204 s
    "test_dispatch_alarms": (INTEG, SLOW),     # OPC UA server and clients on loopback; 12 s (2 tests)
    "test_dispatch_commands": (INTEG, SLOW),   # 24 s (4 tests)
    "test_dispatch_e2e": (INTEG, SLOW),        # plant and controller processes, OPC UA operator; 8 s
    "test_dispatch_harness": (INTEG, SLOW),    # 4.5 s
    "test_dispatch_limits": (INTEG,),          # floods on 127.0.0.0/8; behaviour, not speed
    "test_dispatch_node": (INTEG, SLOW),       # node-opcua client (npm); 11 s
    "test_dispatch_nodeset": (INTEG, SLOW),    # nodeset export command, schema; 10 s
    "test_dispatch_security": (INTEG, SLOW),   # 10 s (2 tests)
    "test_fault_campaign": (INTEG, SLOW),      # plant and controller processes in lockstep; 91 s (11 tests)
    "test_hil": (INTEG, SLOW),                 # `oilpipe hil`: 17 s lockstep, 23 s at 20x real time
    "test_modbus_tls": (INTEG,),               # Modbus/TCP Security between processes
    "test_observability_rules": (INTEG,),      # promtool, a real service's /metrics
    "test_partition": (INTEG, RT, SLOW),       # network namespaces, nftables, plant at 2x real time; 83 s
    "test_pid_study": (INTEG,),                # `oilpipe study` through the command
    "test_plant_process": (INTEG,),            # the plant process over Modbus
    "test_plant_process_faults": (INTEG,),
    "test_plant_process_plc": (INTEG,),
    "test_plc_defences_process": (INTEG,),
    "test_report_browser": (INTEG, SLOW),      # headless Chromium; its HIL run 17 s, the study 12 s
    "test_service_channel": (INTEG,),          # the channel over a real socketpair
    "test_service_dispatch": (INTEG, SLOW),    # 15 s (2 tests)
    "test_service_faults": (INTEG, SLOW),      # 27 s (7 tests, 3 of them on one 4.4 s fixture)
    "test_service_files": (INTEG,),            # bad files at start (a shared plant process)
    "test_service_files_diskfull": (INTEG, SLOW),  # a small tmpfs (root); 9 s (2 tests)
    "test_service_isolation": (INTEG, RT, SLOW),   # attacks while the cycle runs at 10x real time; 40 s, 23 s
    "test_service_paper": (INTEG, SLOW),       # the paper scenario through the service (lockstep); 70 s, 14 s
    "test_service_realtime": (INTEG, RT, SLOW),    # link loss and a hung controller at 10x real time; 20 s, 13 s
    "test_shipped_cli": (INTEG, SLOW),         # the shipped commands' errors and signals; 1-5 s each, 27 s
    "test_shipped_wheel": (INTEG, SLOW),       # a wheel built and installed into a fresh venv; 55 s
}

# "module::test function" -> markers added to every case of that test (a kind replaces the module's).
TESTS: dict[str, tuple[str, ...]] = {
    # --- realtime: wall clocks, latencies, real-time lockouts
    "test_hil::test_timed_hil_applies_operator_events_through_opcua": (RT,),     # 20x real time
    "test_plant_process::test_real_time_clock_follows_the_time_scale_and_refuses_step_requests": (RT,),
    "test_plant_process::test_a_slow_model_step_does_not_stall_modbus_answers": (RT,),  # answer latency
    "test_plant_process_faults::test_no_answer_and_latency_from_the_admin_channel": (RT,),
    "test_plant_process_faults::test_scenario_events_reach_the_wire": (RT,),     # fault lengths in wall time
    "test_plant_process_plc::test_watchdog_in_real_time_within_the_configured_time": (RT,),
    "test_plc_defences_process::test_a_faulty_writer_commanding_full_speed_in_real_time_breaks_no_limit": (
        RT, SLOW),                                                                # 25x real time; 17 s
    "test_shipped_cli::test_controller_runs_at_ten_times_real_time_with_the_shipped_config": (RT,),
    "test_shipped_cli::test_sigterm_to_hil_stops_its_plant_and_controller": (RT,),  # hil at 10x
    "test_shipped_watchdog::test_a_hung_or_killed_controller_still_loses_the_stations": (INTEG, RT),  # processes
    # --- a kind of their own: a test of a unit module that starts real processes ...
    "test_service_config::test_controller_command_is_registered_and_rejects_a_bad_config": (INTEG, SLOW),  # 2.5 s
    # ... and the in-process tests of integration modules
    "test_campaign::test_sampling_is_reproducible_and_stays_in_the_declared_space": (UNIT,),
    "test_campaign::test_a_run_replays_from_the_scenario_file_it_writes": (UNIT,),
    "test_campaign::test_feasibility_from_the_model": (UNIT,),
    "test_campaign::test_judge_counts_the_band_outside_the_event_windows": (UNIT,),
    "test_modbus_tls::test_role_extension_is_read_from_the_certificate": (UNIT,),
    "test_pid_study::test_simc_tuning_from_the_model": (UNIT,),
    "test_shipped_cli::test_a_swallowed_interrupt_still_stops_a_long_computation": (UNIT,),
    "test_service_files::test_every_kind_of_bad_state_is_refused_in_one_place": (UNIT,),
    "test_service_files::test_moving_aside_never_overwrites_an_earlier_bad_file": (UNIT,),
    # --- slow (the rule above): one case 1 s or more, the cases together 3 s or more, or a shared fixture
    "test_campaign::test_a_reduced_campaign_through_the_command_meets_every_criterion": (SLOW,),  # 68 s
    "test_architecture::test_the_typed_packages_type_check_and_a_type_error_fails_them": (SLOW,),  # 2 mypy runs, 25 s
    "test_dispatch_limits::test_failed_logins_per_address_and_per_name_hashing_off_the_loop": (SLOW,),  # 4.5 s
    "test_dispatch_limits::test_junk_idle_sockets_and_connections_per_address": (SLOW,),  # 5.4 s
    "test_dispatch_limits::test_message_size_and_chunk_count": (SLOW,),  # 4.1 s
    "test_kalman::test_consistent_filter_has_mean_nis_one": (SLOW,),  # 1.1 s
    "test_lineup::test_a_commanded_stop_never_raises_pressure": (SLOW,),  # 2 cases, 5.3 s, up to 3.2 s
    "test_lineup::test_a_stop_after_a_trip_commands_only_the_station_left": (SLOW,),  # 3.2 s
    "test_lineup::test_a_trip_re_plans_onto_the_head_station": (SLOW,),  # 2 cases, 5.8 s, up to 3.5 s
    "test_lineup::test_advise_then_apply_the_advised_lineup": (SLOW,),  # 6.3 s
    "test_lineup::test_apply_is_refused_when_nothing_is_advised": (SLOW,),  # 1.4 s
    "test_lineup::test_an_unreachable_call_while_the_mpc_learns_the_line_starts_no_change": (SLOW,),  # 8 s
    "test_lineup::test_auto_changes_lineup_and_back": (SLOW,),  # 2 cases, 21 s, up to 13 s
    "test_lineup::test_start_from_rest_on_the_head_station_alone": (SLOW,),  # 4.1 s
    # its module fixture (the runs): 28 s, for four tests
    "test_moc_closed_loop::test_wave_mpc_holds_every_limit_and_comes_as_close_to_the_band_as_physics_allows": (SLOW,),
    "test_moc_closed_loop::test_retuned_pid_holds_the_limits_and_the_mpc_beats_it": (SLOW,),  # the same fixture
    "test_moc_closed_loop::test_designs_on_the_lumped_model_fall_short_on_the_moc_and_the_safety_layer_holds_them": (
        SLOW,),  # the same fixture
    "test_moc_closed_loop::test_removing_the_delay_model_from_the_mpc_breaks_it": (SLOW,),  # the same fixture
    "test_moc_closed_loop::test_start_up_from_rest_keeps_the_line_full": (SLOW,),  # 2.9 s
    "test_moc_plant::test_after_a_stop_the_sustaining_valve_keeps_the_line_from_draining": (SLOW,),  # 1.6 s
    "test_moc_plant::test_grid_convergence_of_line_packing": (SLOW,),  # its module fixture: 1.6 s
    "test_moc_plant::test_steady_state_holds_and_conserves_volume": (SLOW,),  # 1.5 s
    "test_moc_plant::test_volume_balance_of_line_packing_converges": (SLOW,),  # shares the 1.6 s fixture
    "test_modbus_tls::test_allowed_clients_and_roles": (SLOW,),  # 2.7 s
    "test_modbus_tls::test_client_certificate_from_another_ca_is_refused": (SLOW,),  # 2 cases, 2.2 s, up to 1.6 s
    "test_modbus_tls::test_client_without_a_certificate_is_refused": (SLOW,),  # 2 cases, 2.2 s, up to 1.6 s
    "test_modbus_tls::test_controller_runs_the_plant_over_tls": (SLOW,),  # 2.6 s
    "test_modbus_tls::test_controller_with_the_wrong_ca_logs_the_reason_once_and_retries": (SLOW,),  # 3.7 s
    "test_modbus_tls::test_driver_verifies_the_plant_and_names_the_failure": (SLOW,),  # 1.7 s
    "test_modbus_tls::test_missing_or_unusable_files_are_config_errors_naming_the_field": (SLOW,),  # 2.5 s
    "test_modbus_tls::test_plant_tls_options_are_checked": (SLOW,),  # 1.9 s
    "test_modbus_tls::test_refused_connections_leave_nothing_behind": (SLOW,),  # 7.1 s
    "test_mpc_closed_loop::test_unreachable_setpoint_delivers_the_largest_feasible_flow": (SLOW,),  # 1.7 s
    "test_mpc_closed_loop::test_viscosity_jump_stays_in_band_and_holds_every_limit": (SLOW,),  # 2.5 s
    "test_mpc_warm_restart::test_restored_state_brings_back_the_identified_viscosity_and_disturbance": (SLOW,),  # 1.7 s
    "test_noise_adaptation::test_a_real_fault_is_still_found_at_the_highest_noise": (SLOW,),  # 9.1 s
    "test_noise_adaptation::test_no_handover_at_any_meter_noise": (SLOW,),  # 5 cases, 27.2 s, up to 5.8 s
    "test_noise_adaptation::test_a_handover_moves_the_true_flow_less_than_the_meter_noise_band": (SLOW,),  # 3 cases, 22 s under load, up to 8 s
    "test_noise_adaptation::test_the_issue_case_the_mpc_at_or_below_the_pid": (SLOW,),  # 7.6 s
    "test_noise_adaptation::test_no_return_to_auto_while_the_mpc_filter_still_faults": (SLOW,),  # 6.5 s
    # its module fixture (a real service with its dispatch server): 5.2 s, for three tests
    "test_observability_rules::test_every_metric_of_the_rules_is_on_the_real_metrics_page": (SLOW,),
    "test_observability_rules::test_every_metric_of_the_dashboard_is_on_the_real_metrics_page": (SLOW,),
    "test_observability_rules::test_the_name_check_finds_a_wrong_name": (SLOW,),  # the same fixture
    "test_pid_study::test_cli_reports_bad_input_clearly": (SLOW,),  # 2.6 s
    "test_pid_study::test_pid_holds_the_band_and_every_limit_on_paper": (SLOW,),  # its module fixture: 10 s
    "test_pid_study::test_shutdown_reaches_rest_without_violations": (SLOW,),  # 4.6 s
    "test_pid_study::test_startup_reaches_the_operating_point_and_hands_over": (SLOW,),  # the same fixture
    "test_pid_study::test_study_cli_writes_metrics_timeseries_and_report": (SLOW,),  # 12 s
    "test_plant_process::test_lockstep_runs_are_identical_for_the_same_seed_and_match_the_twin": (SLOW,),  # 2.0 s
    "test_plant_process::test_plant_fault_command_line_reaches_the_admin_channel": (SLOW,),  # 1.5 s
    "test_plant_process_faults::test_opcua_serves_the_same_tags": (SLOW,),  # 3.7 s
    # 2 cases, 2.5 s, up to 1.3 s
    "test_plc_defences_process::test_a_faulty_writer_commanding_full_speed_in_lockstep_breaks_no_limit": (SLOW,),
    "test_plc_defences_process::test_allow_writer_option_replaces_the_config_and_holds_for_opcua_too": (SLOW,),  # 4.5 s
    # 3 cases, 11.3 s, up to 4.1 s
    "test_redundancy::test_a_clean_line_raises_no_alarm_in_three_hours_with_a_viscosity_jump": (SLOW,),
    "test_redundancy::test_each_transmitter_fault_is_found_named_and_kept_out": (SLOW,),  # 16 cases, 6.9 s, up to 0.5 s
    # 5 cases, 10.1 s, up to 2.3 s
    "test_safety_layer::test_a_controller_stuck_at_an_extreme_is_held_inside_every_limit": (SLOW,),
    "test_safety_layer::test_a_suction_transmitter_reading_high_does_not_hide_a_low_suction": (SLOW,),  # 2.4 s
    # 2 cases, 5.2 s, up to 2.6 s
    "test_safety_layer::test_random_speeds_every_cycle_never_break_a_true_limit": (SLOW,),
    "test_safety_layer::test_three_stations_random_speeds_never_break_a_true_limit": (SLOW,),  # 1.7 s
    # 1.4 s
    "test_safety_layer::test_with_every_pressure_transmitter_dead_the_model_and_a_wider_margin_hold_the_line": (SLOW,),
    "test_service_files::test_a_good_historian_is_appended_to": (SLOW,),  # 1.6 s
    "test_service_files::test_a_good_state_is_taken_over": (SLOW,),  # 1.7 s
    # 2 cases, 3.0 s, up to 1.5 s
    "test_service_files::test_a_state_only_too_old_or_for_another_controller_is_ignored_not_moved": (SLOW,),
    # 3 cases, 6.2 s, up to 4.1 s
    "test_service_files::test_bad_historian_file_fails_the_start_with_one_line_and_exit_code_2": (SLOW,),
    # 3 cases, 4.7 s, up to 1.7 s
    "test_service_files::test_bad_historian_file_is_moved_aside_when_configured": (SLOW,),
    # 10 cases, 16.1 s, up to 2.0 s
    "test_service_files::test_bad_state_file_is_moved_aside_and_the_controller_starts_cold": (SLOW,),
    "test_service_files::test_every_saved_mode_is_taken_over_without_an_error": (SLOW,),  # 4 cases, 8.0 s, up to 2.1 s
    "test_service_files::test_historian_file_removed_while_running": (SLOW,),  # 3.9 s
}

KINDS = (UNIT, INTEG)


def _markers_for(module: str, func: str) -> tuple[set[str], bool]:
    """The markers of a test, and whether its module is in ``MODULES``."""
    marks = set(MODULES.get(module, (INTEG,)))
    extra = TESTS.get(f"{module}::{func}", ())
    if any(m in KINDS for m in extra):  # a kind of its own replaces the module's
        marks -= set(KINDS)
    return marks | set(extra), module in MODULES


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    unknown: set[str] = set()
    modules = {}
    for item in items:
        module = item.path.stem
        modules[module] = getattr(item, "module", None)
        func = getattr(item, "originalname", None) or item.name.partition("[")[0]
        marks, known = _markers_for(module, func)
        if not known:
            unknown.add(module)
        for m in sorted(marks):
            item.add_marker(getattr(pytest.mark, m))
        if RT in marks:
            # One xdist group (--dist loadgroup in pyproject.toml): the realtime tests run one after the
            # other on one worker, never two real-time clocks competing for the two cores.
            item.add_marker(pytest.mark.xdist_group("realtime"))
    problems = [f"{m} is not in the tier table of tests/conftest.py (MODULES): marked integration; add it"
                for m in sorted(unknown)]
    for key in TESTS:  # an entry whose test was renamed or removed would mark nothing
        module, _, func = key.partition("::")
        if module in modules and modules[module] is not None and not hasattr(modules[module], func):
            problems.append(f"tests/conftest.py TESTS names {key}, which does not exist")
    for text in problems:
        config.issue_config_time_warning(pytest.PytestConfigWarning(text), stacklevel=2)


@pytest.fixture(scope="session")
def plant_config() -> PlantConfig:
    return PlantConfig()


@pytest.fixture(scope="session")
def line(plant_config) -> Line:
    return Line.from_config(plant_config)


@pytest.fixture
def procs(tmp_path):
    """The plant and controller processes a test starts (tests/test_service_support.py), stopped after it."""
    from test_service_support import ProcessSet

    ps = ProcessSet(tmp_path)
    try:
        yield ps
    finally:
        ps.close()
