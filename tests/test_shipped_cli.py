"""The shipped commands' errors and signals: one line on stderr and exit code 2, found before any long
work; --version; SIGTERM handled as SIGINT, and `oilpipe hil` stops the processes it started.

Real processes throughout; every wait is for an event (a line, a file, a process gone), with a
generous deadline as a guard, never a fixed sleep before an assert.
"""

from __future__ import annotations

import json
import signal
import socket
import sys

import pytest
from shipped_support import (
    Proc,
    free_port,
    oilpipe,
    one_error_line,
    pid_alive,
    steady_scenario,
    wait_until,
)

from oilpipe import __version__


def test_version():
    proc = oilpipe("--version")
    assert proc.returncode == 0 and proc.stdout.strip() == f"oilpipe {__version__}", proc.stdout + proc.stderr


def test_a_bad_option_is_one_line():
    line = one_error_line(oilpipe("study", "--no-such-option"))
    assert "unrecognized arguments: --no-such-option" in line


def test_plant_on_a_modbus_port_in_use(tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        line = one_error_line(oilpipe("plant", "--port", str(port), "--admin-port", "0", timeout=60))
    assert line == f"plant: cannot listen on Modbus 127.0.0.1:{port}: Address already in use", line


def test_plant_on_an_admin_port_in_use(tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        line = one_error_line(oilpipe("plant", "--port", "0", "--admin-port", str(port), timeout=60))
    assert f"admin 127.0.0.1:{port}" in line and "in use" in line


def test_study_out_that_cannot_be_created_fails_before_the_run(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    proc = oilpipe("study", "--scenario", "paper", "--out", str(blocker / "out"))
    line = one_error_line(proc)
    assert line.startswith(f"oilpipe study: --out {blocker / 'out'}: cannot create it"), line
    assert proc.stdout == ""  # the run never started (it would print its figures)


def test_study_out_that_is_a_file(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    line = one_error_line(oilpipe("study", "--out", str(blocker)))
    assert "exists and is not a directory" in line


def test_hil_out_that_cannot_be_created_starts_no_process(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    proc = oilpipe("hil", "--out", str(blocker / "out"))
    line = one_error_line(proc)
    assert "cannot create it" in line and "hil: plant pid" not in proc.stdout


def test_missing_config_files(tmp_path):
    missing = tmp_path / "missing.toml"
    for argv in (("study", "--config", str(missing)), ("controller", "--config", str(missing)),
                 ("plant", "--config", str(missing), "--port", "0", "--admin-port", "0"),
                 ("study", "--scenario", str(missing))):
        line = one_error_line(oilpipe(*argv, timeout=60))
        assert str(missing) in line, (argv, line)


def test_an_invalid_config_is_one_line(tmp_path):
    bad = tmp_path / "pipeline.toml"
    bad.write_text("[pipeline]\nlength_km = -1\ndiameter_m = 99\n")
    line = one_error_line(oilpipe("study", "--config", str(bad)))
    assert "pipeline.length_km = -1" in line and "pipeline.diameter_m = 99" in line


def test_hil_time_scale_must_be_positive():
    for value in ("0", "-3", "nan", "fast"):
        line = one_error_line(oilpipe("hil", "--time-scale", value))
        assert line.startswith("oilpipe hil: error: argument --time-scale"), line


def test_controller_runs_at_ten_times_real_time_with_the_shipped_config(tmp_path):
    """config/service.toml holds real-time budgets (read + compute + write = 1.4 s); at 10x they are scaled."""
    port = free_port()
    plant = Proc([sys.executable, "-m", "oilpipe.cli", "plant", "--port", str(port), "--admin-port", "0",
                  "--scenario", str(steady_scenario(tmp_path / "steady.toml")), "--time-scale", "10"], cwd=tmp_path)
    try:
        plant.json_event("ready")
        db = tmp_path / "historian.sqlite"
        proc = oilpipe("controller", "--time-scale", "10", "--port", str(port), "--metrics-port", "0",
                       "--historian", str(db), "--state", str(tmp_path / "state.json"), "--max-cycles", "20",
                       "--controller", "pid", timeout=120, cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert "used divided by 10" in proc.stderr
        from controller.service.historian import read_cycles, read_runs

        rows = read_cycles(db)
        assert len(rows) == 20 and all(r["link"] == "up" for r in rows)
        cfg = json.loads(read_runs(db)[0]["config"])
        assert cfg["cycle"]["time_scale"] == 10.0 and cfg["cycle"]["compute_budget_s"] == 0.08
        assert cfg["plant"]["timeout_s"] == 0.025
    finally:
        plant.close()


def test_controller_budgets_written_for_a_fast_clock_are_not_scaled(tmp_path):
    """A config with a time_scale of its own holds figures for that clock: too long ones are its error."""
    cfg = tmp_path / "service.toml"
    cfg.write_text("[cycle]\ntime_scale = 10.0\ncompute_budget_s = 0.19\nread_budget_s = 0.05\n"
                   "write_budget_s = 0.05\n")
    for argv in (("--config", str(cfg)), ("--config", str(cfg), "--time-scale", "10")):
        line = one_error_line(oilpipe("controller", *argv))
        assert "budgets" in line and "wall period" in line, line


def test_sigterm_to_hil_stops_its_plant_and_controller(tmp_path):
    sc = steady_scenario(tmp_path / "long.toml", duration_s=86400.0)
    hil = Proc([sys.executable, "-m", "oilpipe.cli", "hil", "--scenario", str(sc), "--time-scale", "10",
                "--operator", "script", "--no-report", "--out", str(tmp_path / "out")], cwd=tmp_path)
    try:
        line = hil.read_line(120)
        assert line.startswith("hil: plant pid"), line + hil.stderr()[-2000:]
        words = line.split()
        plant_pid, ctl_pid = int(words[3].rstrip(",")), int(words[6])
        assert pid_alive(plant_pid) and pid_alive(ctl_pid)
        hil.signal(signal.SIGTERM)
        assert hil.wait(60) == 128 + signal.SIGTERM
        assert "terminated (SIGTERM)" in hil.stderr()
        wait_until(lambda: not pid_alive(plant_pid) and not pid_alive(ctl_pid), 30,
                   what="the plant and the controller gone")
    finally:
        hil.close()


def test_sigint_to_hil_stops_its_plant_and_controller(tmp_path):
    sc = steady_scenario(tmp_path / "long.toml", duration_s=86400.0)
    hil = Proc([sys.executable, "-m", "oilpipe.cli", "hil", "--scenario", str(sc), "--lockstep", "--no-report",
                "--out", str(tmp_path / "out")], cwd=tmp_path)
    try:
        words = hil.read_line(120).split()
        plant_pid, ctl_pid = int(words[3].rstrip(",")), int(words[6])
        hil.signal(signal.SIGINT)
        assert hil.wait(60) == 130, hil.stderr()[-3000:]
        wait_until(lambda: not pid_alive(plant_pid) and not pid_alive(ctl_pid), 30,
                   what="the plant and the controller gone")
    finally:
        hil.close()


def test_sigterm_to_plant_and_controller_is_a_clean_stop(tmp_path):
    port = free_port()
    plant = Proc([sys.executable, "-m", "oilpipe.cli", "plant", "--port", str(port), "--admin-port", "0",
                  "--scenario", str(steady_scenario(tmp_path / "steady.toml")), "--lockstep"], cwd=tmp_path)
    ctl = None
    try:
        plant.json_event("ready")
        ctl = Proc([sys.executable, "-m", "oilpipe.cli", "controller", "--lockstep", "--port", str(port),
                    "--metrics-port", "0", "--historian", str(tmp_path / "h.sqlite"),
                    "--state", str(tmp_path / "s.json"), "--controller", "pid"], cwd=tmp_path)
        ctl.json_event("ready")
        from controller.service.historian import read_cycles

        wait_until(lambda: (tmp_path / "h.sqlite").exists() and len(read_cycles(tmp_path / "h.sqlite")) >= 3, 60,
                   what="controller cycles")
        ctl.signal(signal.SIGTERM)
        assert ctl.wait(30) == 0
        assert ctl.json_event("stopped")["cycles"] >= 3
        plant.signal(signal.SIGTERM)
        assert plant.wait(30) == 0
        assert plant.json_event("stopped")["steps"] >= 3
    finally:
        if ctl is not None:
            ctl.close()
        plant.close()


def test_sigterm_to_study_ends_it_like_sigint(tmp_path):
    # -v: the debug log shows when the command has started (the handler is in place before it runs)
    study = Proc([sys.executable, "-m", "oilpipe.cli", "-v", "study", "--scenario", "paper", "--controllers",
                  "mpc", "--no-report", "--out", str(tmp_path / "out")], cwd=tmp_path)
    try:
        wait_until(lambda: "oilpipe study: started" in study.stderr(), 60, what="the study running")
        study.signal(signal.SIGTERM)
        code = study.wait(60)
        assert code == 128 + signal.SIGTERM, (code, study.stderr()[-3000:])
        assert "oilpipe study: terminated (SIGTERM)" in study.stderr()
        assert not (tmp_path / "out" / "metrics.json").exists()
    finally:
        study.close()


def test_a_swallowed_interrupt_still_stops_a_long_computation(monkeypatch):
    """A signal whose KeyboardInterrupt a ``__del__`` or a callback dropped still ends the run at the next
    cycle: the study's progress hook raises it again."""
    from oilpipe import cliutil

    monkeypatch.setattr(cliutil, "_terminated", [])
    monkeypatch.setattr(cliutil, "_interrupted", [])
    seen = []
    hook = cliutil.interruptible(lambda done, total: seen.append(done))
    hook(1, 10)
    try:
        cliutil._on_sigterm(signal.SIGTERM, None)
    except KeyboardInterrupt:
        pass  # dropped, as "Exception ignored in ..." would
    with pytest.raises(KeyboardInterrupt):
        hook(2, 10)
    assert seen == [1] and cliutil.terminated_by() == signal.SIGTERM


def test_steady_states_of_the_five_station_line(tmp_path):
    """`oilpipe steady` on the shipped longer line: every rule's points, and the energy split never worse."""
    out = tmp_path / "steady.json"
    proc = oilpipe("steady", "--line", "trunk-520", "--flows", "3", "--json", str(out), timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "line: 5 stations (HPS1 at 0 km, PS2 at 110 km" in proc.stdout
    assert "mean over the range:" in proc.stdout
    table = json.loads(out.read_text())
    assert [s["name"] for s in table["stations"]] == ["HPS1", "PS2", "PS3", "PS4", "PS5"]
    lo, hi = table["flow_range_m3_s"]
    assert lo < hi
    for pt in table["points"]:
        assert lo < pt["flow_m3_s"] < hi
        rules = pt["rules"]
        assert all(r["feasible"] for r in rules.values())
        assert rules["energy"]["total_power_kw"] <= min(r["total_power_kw"] for r in rules.values()) + 1e-6
        assert pt["energy_saving_kw"] == pytest.approx(
            rules["centre"]["total_power_kw"] - rules["energy"]["total_power_kw"])
    assert table["mean_energy_saving_kw"] > 0.0


def test_steady_names_a_bad_line_and_a_bad_option():
    assert "no such built-in line (choose from study, trunk-520)" in one_error_line(oilpipe("steady", "--line", "nope"))
    assert "--viscosity = 1.0: outside the allowed range" in one_error_line(oilpipe("steady", "--viscosity", "1.0"))


def test_a_line_the_tag_table_does_not_describe_is_refused_by_the_processes_not_by_the_study(tmp_path):
    """The trunk scenarios run offline; the plant process and the HIL run refuse them before starting anything,
    naming the stations the tag table lacks."""
    for argv in (("hil", "--scenario", "trunk-startup", "--lockstep", "--out", str(tmp_path / "hil")),
                 ("plant", "--scenario", "trunk-startup", "--lockstep"),
                 ("plant", "--config", "config/lines/trunk-520.toml", "--lockstep")):
        proc = oilpipe(*argv)
        assert proc.returncode == 2, argv
        line = one_error_line(proc)
        assert "the tag table has no signals for station(s) HPS1, PS2, PS3, PS4, PS5" in line, line
        assert "oilpipe study" in line
    assert not (tmp_path / "hil").exists()  # nothing started, nothing written
    short = tmp_path / "trunk-short.toml"  # a scenario of its own on the trunk: the study finds the line
    short.write_text('name = "trunk-short"\nplant_config = "lines/trunk-520.toml"\nduration_s = 300.0\n'
                     'start_from_rest = false\nsetpoint = [{ t_s = 0.0, flow_m3_s = 1.40 }]\n')
    proc = oilpipe("study", "--scenario", str(short), "--controllers", "pid", "--no-report",
                   "--out", str(tmp_path / "study"), timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "limit violations 0" in proc.stdout
