"""Bad files at start: a warm-restart state or a historian the controller cannot use.

Real plant (lockstep) and controller processes and real files. A bad state
file is reported in one log line, moved aside (``.bad``) and ignored: the
controller starts cold and runs clean. A bad historian file is one line on
stderr and exit code 2 before any cycle (``on_bad_file = "fail"``), or is
moved aside with a new file started (``"move_aside"``). Never a traceback.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_service_support import ROOT, ProcessSet, read_plant, service_toml, write_scenario

from controller.service.historian import read_cycles, read_events, read_runs
from controller.service.persist import load_state, move_aside
from oilline.config import PlantConfig

PLANT = PlantConfig()
CYCLES = 12


@pytest.fixture(scope="module")
def plant(tmp_path_factory):
    """One lockstep plant for the module; the controllers of the tests run against it one after the other."""
    tmp = tmp_path_factory.mktemp("plant")
    ps = ProcessSet(tmp)
    try:
        p = ps.plant(write_scenario(tmp / "long.toml", "long", 86400.0))
        yield p
    finally:
        ps.close()


def config(tmp: Path, port: int, historian: str = "") -> Path:
    """The tests' service config with extra ``[historian]`` keys."""
    cfg = service_toml(tmp / "service.toml", tmp, port)
    cfg.write_text(cfg.read_text().replace("[historian]\n", f"[historian]\n{historian}\n"))
    return cfg


def log_lines(stderr: str) -> list[dict]:
    """The JSON log records of a controller's stderr (library warnings are plain text and not counted)."""
    out = []
    for line in stderr.splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict) and "msg" in rec:
            out.append(rec)
    return out


def assert_no_traceback(stderr: str) -> None:
    assert "Traceback" not in stderr, stderr[-3000:]
    assert not [r for r in log_lines(stderr) if "exc" in r], stderr[-3000:]


def run_controller(procs: ProcessSet, cfg: Path, cycles: int = CYCLES):
    ctl = procs.controller(cfg, "--controller", "pid", "--max-cycles", str(cycles))
    assert ctl.wait(60) == 0, ctl.stderr()[-3000:]
    return ctl, ctl.stderr()


def good_state(**change) -> dict:
    state = {
        "version": 1, "saved_wall": time.time(), "t_s": 100.0, "plant_time_s": 100.0, "mode": "Auto",
        "fallback_kind": "", "fallback_by_operator": False, "reason": "", "setpoint_m3_s": 0.6,
        "manual_speeds": None, "applied": [0.82, 0.52], "run": [True, True], "heartbeat": 7, "operating": "pid",
        "operating_state": None,
    }
    state.update(change)
    return state


# ---------------------------------------------------------------- the warm-restart state


BAD_STATES = {
    "binary garbage": bytes(range(256)) * 4,
    "invalid UTF-8": b'{"version": 1, "mode": "Auto\xc3\x28"}',
    "truncated JSON": json.dumps(good_state()).encode()[:57],
    "a JSON list": b"[1, 2, 3]",
    "bad timestamp string": json.dumps(good_state(saved_wall="2024-05-01 12:00")).encode(),
    "NaN timestamp": json.dumps(good_state(saved_wall=math.nan)).encode(),  # Python writes the literal NaN
    "future timestamp": json.dumps(good_state(saved_wall=time.time() + 86400.0)).encode(),
    "wrong mode name": json.dumps(good_state(mode="Turbo")).encode(),
    "wrong-length speeds": json.dumps(good_state(applied=[0.82, 0.52, 0.4], run=[True, True, False])).encode(),
    "setpoint outside the flow limits": json.dumps(good_state(setpoint_m3_s=3.0)).encode(),
}


@pytest.mark.parametrize("case", list(BAD_STATES))
def test_bad_state_file_is_moved_aside_and_the_controller_starts_cold(case, plant, procs, tmp_path):
    content = BAD_STATES[case]
    state = tmp_path / "state.json"
    state.write_bytes(content)
    ctl, err = run_controller(procs, config(tmp_path, plant.modbus_port))
    assert_no_traceback(err)
    # One log line says what was wrong and where the file went.
    lines = [r for r in log_lines(err) if "warm-restart state" in r["msg"] and "ignored" in r["msg"]]
    assert len(lines) == 1 and lines[0]["level"] == "ERROR", lines
    bad = list(tmp_path.glob("state.json.*.bad"))
    assert len(bad) == 1 and bad[0].read_bytes() == content  # moved, not rewritten
    assert str(bad[0]) in lines[0]["msg"]
    # A cold start (the plant runs: Auto, nothing restored), then a clean run.
    db = tmp_path / "historian.sqlite"
    takeover = read_events(db, "service")[0]["data"]
    assert takeover["mode"] == "Auto" and takeover["restored"] is False and "moved aside" in takeover["state"]
    rows = read_cycles(db)
    assert len(rows) == CYCLES and all(r["healthy"] and r["mode"] == "Auto" for r in rows)
    assert rows[0]["setpoint_m3_s"] == pytest.approx(0.55)  # the config's setpoint, not the file's
    assert not read_events(db, "alarm")
    # The controller saved a good state of its own; the next start can use it.
    saved, why = load_state(state, 120.0, "pid", PLANT)
    assert saved is not None, why


@pytest.mark.parametrize("case", ["too old", "another controller"])
def test_a_state_only_too_old_or_for_another_controller_is_ignored_not_moved(case, plant, procs, tmp_path):
    state = tmp_path / "state.json"
    change = {"saved_wall": time.time() - 3600.0} if case == "too old" else {"operating": "mpc"}
    state.write_text(json.dumps(good_state(**change)))
    _, err = run_controller(procs, config(tmp_path, plant.modbus_port))
    assert_no_traceback(err)
    assert not list(tmp_path.glob("*.bad"))
    assert not [r for r in log_lines(err) if r["level"] == "ERROR"]
    takeover = read_events(tmp_path / "historian.sqlite", "service")[0]["data"]
    assert takeover["restored"] is False
    assert ("old (limit" if case == "too old" else "for controller 'mpc'") in takeover["state"]


def test_a_good_state_is_taken_over(plant, procs, tmp_path):
    (tmp_path / "state.json").write_text(json.dumps(good_state(extra_key_of_a_newer_version={"x": 1})))
    _, err = run_controller(procs, config(tmp_path, plant.modbus_port))
    assert_no_traceback(err)
    db = tmp_path / "historian.sqlite"
    takeover = read_events(db, "service")[0]["data"]
    assert "s old" in takeover["state"] and "moved" not in takeover["state"]
    assert read_cycles(db)[0]["setpoint_m3_s"] == pytest.approx(0.6)  # the saved setpoint


@pytest.mark.parametrize("mode", ["Manual", "Fallback", "Starting", "Stopping"])
def test_every_saved_mode_is_taken_over_without_an_error(mode, procs, tmp_path):
    """Valid states in each mode the take-over treats differently (own plant: Stopping stops its line)."""
    plant = procs.plant(write_scenario(tmp_path / "long.toml", "long", 86400.0))
    change = {"mode": mode, "fallback_kind": "hold" if mode == "Fallback" else ""}
    if mode == "Manual":
        change["manual_speeds"] = [0.8, 0.5]
    (tmp_path / "state.json").write_text(json.dumps(good_state(**change)))
    _, err = run_controller(procs, config(tmp_path, plant.modbus_port))
    assert_no_traceback(err)
    db = tmp_path / "historian.sqlite"
    takeover = read_events(db, "service")[0]["data"]
    assert "moved" not in takeover["state"] and takeover["mode"] == {
        "Manual": "Manual", "Fallback": "Fallback", "Starting": "Fallback", "Stopping": "Fallback"}[mode]
    rows = read_cycles(db)
    assert len(rows) == CYCLES and all(r["healthy"] for r in rows)
    if mode == "Manual":  # the saved manual speeds are the targets now
        assert all(r["mode"] == "Manual" for r in rows)
        for k, target in ((1, 0.8), (2, 0.5)):
            assert abs(rows[-1][f"speed_cmd_{k}"] - target) < abs(takeover["speeds"][k - 1] - target)
    if mode == "Stopping":  # the stop is issued again
        assert any(e["data"]["to"] == "Stopping" for e in read_events(db, "mode_change"))


def test_every_kind_of_bad_state_is_refused_in_one_place(tmp_path):
    """The checks themselves, on real files, without processes: each is bad, moved aside, never raises."""
    cases = dict(BAD_STATES)
    cases |= {
        "not an object": b'"state"',
        "missing key": json.dumps({k: v for k, v in good_state().items() if k != "run"}).encode(),
        "wrong types": json.dumps(good_state(run=[1, 0], heartbeat="7")).encode(),
        "infinite speed": json.dumps(good_state()).replace("0.82", "1e999").encode(),
        "negative speed": json.dumps(good_state(applied=[-0.1, 0.5])).encode(),
        "manual speed above the maximum": json.dumps(good_state(manual_speeds=[0.8, 2.0])).encode(),
        "unknown fallback kind": json.dumps(good_state(fallback_kind="panic")).encode(),
        "version not a number": json.dumps(good_state(version="1")).encode(),
        "empty file": b"",
    }
    for name, content in cases.items():
        d = tmp_path / name.replace(" ", "_")
        d.mkdir()
        path = d / "state.json"
        path.write_bytes(content)
        state, why = load_state(path, 120.0, "pid", PLANT)
        assert state is None, name
        assert "moved aside" in why, (name, why)
        assert "\n" not in why
        assert not path.exists() and len(list(d.glob("state.json.*.bad"))) == 1, name
    directory = tmp_path / "dir" / "state.json"
    directory.mkdir(parents=True)
    state, why = load_state(directory, 120.0, "pid", PLANT)
    assert state is None and "not a regular file" in why and not directory.exists()


def test_moving_aside_never_overwrites_an_earlier_bad_file(tmp_path):
    moved = []
    for k in range(3):
        path = tmp_path / "state.json"
        path.write_text(f"bad {k}")
        moved.append(move_aside(path))
    assert len(set(moved)) == 3
    assert [m.read_text() for m in moved] == ["bad 0", "bad 1", "bad 2"]
    assert all(m.name.startswith("state.json.") and m.suffix == ".bad" for m in moved)


# ---------------------------------------------------------------- the historian


@pytest.fixture(scope="module")
def real_historian(plant, tmp_path_factory):
    """A historian the real controller wrote (a few hundred cycles)."""
    tmp = tmp_path_factory.mktemp("real_historian")
    ps = ProcessSet(tmp)
    try:
        run_controller(ps, config(tmp, plant.modbus_port), cycles=300)
    finally:
        ps.close()
    db = tmp / "historian.sqlite"
    assert not Path(f"{db}-wal").exists()  # closed cleanly: everything is in the main file
    assert len(read_cycles(db)) == 300
    return db


def make_bad_historian(kind: str, path: Path, real: Path) -> bytes | None:
    """A bad historian at ``path``; its bytes (None for a directory)."""
    if kind == "garbage bytes":
        path.write_bytes(b"this is not a database\n" * 200)
    elif kind == "truncated SQLite file":
        shutil.copy(real, path)
        with open(path, "r+b") as fh:
            fh.truncate(path.stat().st_size * 2 // 3)
    elif kind == "a directory":
        path.mkdir()
        (path / "something").write_text("x")
        return None
    return path.read_bytes()


BAD_HISTORIANS = ["garbage bytes", "truncated SQLite file", "a directory"]


@pytest.mark.parametrize("kind", BAD_HISTORIANS)
def test_bad_historian_file_fails_the_start_with_one_line_and_exit_code_2(kind, plant, real_historian, tmp_path):
    db = tmp_path / "historian.sqlite"
    content = make_bad_historian(kind, db, real_historian)
    cfg = config(tmp_path, plant.modbus_port)
    steps = read_plant(plant.modbus_port)["step_ack"]
    proc = subprocess.run([sys.executable, "-m", "controller.service.main", "--config", str(cfg), "--controller",
                           "pid", "--max-cycles", str(CYCLES)], cwd=ROOT, capture_output=True, timeout=60)
    err = proc.stderr.decode()
    assert proc.returncode == 2, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"controller: cannot start: historian {db}: ")
    assert {"garbage bytes": "not an SQLite database", "truncated SQLite file": "corrupt or truncated",
            "a directory": "is a directory"}[kind] in lines[0]
    assert b'"ready"' not in proc.stdout  # it never got going
    assert read_plant(plant.modbus_port)["step_ack"] == steps  # no cycle ran
    # The file is left as it was, for the operator to look at.
    assert (db.is_dir() if content is None else db.read_bytes() == content)
    assert not list(tmp_path.glob("*.bad"))


@pytest.mark.parametrize("kind", BAD_HISTORIANS)
def test_bad_historian_file_is_moved_aside_when_configured(kind, plant, procs, real_historian, tmp_path):
    db = tmp_path / "historian.sqlite"
    content = make_bad_historian(kind, db, real_historian)
    ctl, err = run_controller(procs, config(tmp_path, plant.modbus_port, 'on_bad_file = "move_aside"'))
    assert_no_traceback(err)
    bad = sorted(tmp_path.glob("historian.sqlite.*.bad"))
    assert len(bad) == 1
    assert (bad[0].is_dir() if content is None else bad[0].read_bytes() == content)
    warnings = [r for r in log_lines(err) if r["level"] == "WARNING" and "moved aside" in r["msg"]]
    assert len(warnings) == 1 and str(bad[0]) in warnings[0]["msg"]
    # A new historian with this start's run, the event that says what happened, and a clean run.
    assert len(read_runs(db)) == 1
    moved = [e for e in read_events(db, "service") if e["data"].get("historian") == "moved_aside"]
    assert len(moved) == 1 and moved[0]["data"]["moved_to"] == str(bad[0])
    rows = read_cycles(db)
    assert [r["cycle"] for r in rows] == list(range(1, CYCLES + 1))
    assert all(r["healthy"] for r in rows)


def test_a_good_historian_is_appended_to(plant, procs, real_historian, tmp_path):
    db = tmp_path / "historian.sqlite"
    shutil.copy(real_historian, db)
    _, err = run_controller(procs, config(tmp_path, plant.modbus_port, 'on_bad_file = "move_aside"'))
    assert_no_traceback(err)
    assert not list(tmp_path.glob("*.bad"))
    assert len(read_runs(db)) == 2 and len(read_cycles(db, 2)) == CYCLES and len(read_cycles(db, 1)) == 300


def test_historian_file_removed_while_running(plant, procs, tmp_path):
    """The file deleted under the running controller: it notices, records on in a new file, control goes on."""
    from test_service_support import wait_until

    cfg = config(tmp_path, plant.modbus_port)
    ctl = procs.controller(cfg, "--controller", "pid", "--max-cycles", "400")
    db = tmp_path / "historian.sqlite"
    wait_until(lambda: db.exists() and len(read_cycles(db)) >= 20, 30, what="20 cycles")
    db.unlink()
    assert ctl.wait(60) == 0, ctl.stderr()[-3000:]
    err = ctl.stderr()
    assert_no_traceback(err)
    rows = read_cycles(db)
    cycles = [r["cycle"] for r in rows]
    assert cycles == list(range(cycles[0], 401))  # every cycle after the removal is in the new file
    assert [r["run_id"] for r in read_runs(db)] == [1]
    notes = [e["data"].get("historian") for e in read_events(db, "service")]
    assert "removed" in notes and "recreated" in notes
