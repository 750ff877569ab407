"""`oilpipe historian export` and `oilpipe historian info` on a historian written by the service's own
Historian: two runs, a missing cycle, a gap event, events between cycles."""

from __future__ import annotations

import asyncio
import csv
import io
import json
from datetime import UTC, datetime

import pytest
from shipped_support import oilpipe, one_error_line

from controller.service.historian import CycleRow, Event, Historian, historian_info

WALL0 = datetime(2026, 12, 1, 12, 0, 0, tzinfo=UTC).timestamp()
TAGS = ("flow_m3_s", "nps1_discharge_pressure_bar")


def _row(cycle: int, wall: float) -> CycleRow:
    values = {"cycle": cycle, "t_s": 2.0 * cycle, "plant_time_s": 100.0 + 2.0 * cycle, "wall_time": wall,
              "mode": "Auto" if cycle < 8 else "Fallback", "status": "ok", "setpoint_m3_s": 0.55,
              "speed_cmd_1": 0.8, "speed_cmd_2": 0.5, "healthy": 1, "link": "up", "core_ms": 2.0,
              "diagnostics": {"x": 1}}
    meas = {"flow_m3_s": (0.55 + 0.001 * cycle, "good", "ok", "ok"),
            "nps1_discharge_pressure_bar": (30.0, "good", "ok", "bias" if cycle == 5 else "ok")}
    events = [Event("mode_change", "Auto -> Fallback: test", 2.0 * cycle, data={"from": "Auto", "to": "Fallback"})
              ] if cycle == 8 else []
    return CycleRow(values, meas, events)


@pytest.fixture(scope="module")
def historian(tmp_path_factory):
    path = tmp_path_factory.mktemp("historian") / "historian.sqlite"

    async def write():
        for run in range(2):
            h = Historian(path)
            await h.open({"io": "modbus", "lockstep": False, "controller": "mpc", "config": {}})
            for cycle in range(1, 11):
                if run == 0 and cycle == 4:
                    continue  # never written: a missing cycle
                row = _row(cycle, WALL0 + run * 3600 + 2.0 * cycle)
                if run == 1 and cycle == 6:
                    row.events.append(Event("gap", "historian gap: 3 cycle rows lost", 12.0, "historian",
                                            data={"first_cycle": 3, "last_cycle": 5, "first_t_s": 6.0,
                                                  "last_t_s": 10.0, "cycles": 3}))
                assert await h.record(row)
            h.event_now(Event("operator_write", "setpoint = 0.58 accepted", None, "dispatch", "alice"))
            await h.close()

    asyncio.run(write())
    return path


def test_info_tells_runs_spans_counts_and_gaps(historian):
    info = historian_info(historian)
    assert info["rows"] == {"runs": 2, "cycles": 19, "measurements": 38, "events": 5}
    r1, r2 = info["runs"]
    assert (r1["cycles"], r1["first_cycle"], r1["last_cycle"], r1["missing_cycles"]) == (9, 1, 10, 1)
    assert r1["t_s"] == [2.0, 20.0] and r1["fallback_cycles"] == 3
    assert r2["gap_events"] == [{"first_cycle": 3, "last_cycle": 5, "first_t_s": 6.0, "last_t_s": 10.0, "cycles": 3}]
    assert r1["events"] == {"mode_change": 1, "operator_write": 1}
    proc = oilpipe("historian", "info", "--historian", str(historian))
    assert proc.returncode == 0, proc.stderr
    assert "2 runs, 19 cycles, 38 measurements (2 tags), 5 events" in proc.stdout
    assert "missing cycles 1, gap events 0" in proc.stdout
    assert "gap events 1 (cycles 3..5 (3 rows))" in proc.stdout
    as_json = json.loads(oilpipe("historian", "info", "--historian", str(historian), "--json").stdout)
    assert as_json["rows"]["cycles"] == 19


def test_export_csv_window_by_wall_time_and_tags(historian):
    start = datetime.fromtimestamp(WALL0 + 3600 + 4.0, UTC).isoformat().replace("+00:00", "Z")
    end = datetime.fromtimestamp(WALL0 + 3600 + 10.0, UTC).isoformat()
    proc = oilpipe("historian", "export", "--historian", str(historian), "--from", start, "--to", end,
                   "--tags", "flow_m3_s", "--format", "csv")
    assert proc.returncode == 0, proc.stderr
    rows = list(csv.DictReader(io.StringIO(proc.stdout)))
    assert [int(r["cycle"]) for r in rows] == [2, 3, 4]  # [from, to)
    assert {r["run_id"] for r in rows} == {"2"}
    assert float(rows[0]["flow_m3_s"]) == pytest.approx(0.552) and rows[0]["flow_m3_s_quality"] == "good"
    assert "nps1_discharge_pressure_bar" not in rows[0]


def test_export_by_the_controllers_clock_and_run(historian, tmp_path):
    out = tmp_path / "x.csv"
    proc = oilpipe("historian", "export", "--historian", str(historian), "--from", "10", "--to", "12",
                   "--run", "1", "--format", "csv", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 1 and rows[0]["cycle"] == "5" and rows[0]["nps1_discharge_pressure_bar_verdict"] == "bias"
    assert "1 cycles" in proc.stderr


def test_export_events(historian):
    proc = oilpipe("historian", "export", "--historian", str(historian), "--events", "--format", "csv")
    rows = list(csv.DictReader(io.StringIO(proc.stdout)))
    assert [r["kind"] for r in rows].count("operator_write") == 2 and any(r["kind"] == "gap" for r in rows)


def test_export_parquet(historian, tmp_path):
    import pyarrow.parquet as pq  # a test dependency ([test] in pyproject.toml): the test runs, never skips
    out = tmp_path / "cycles.parquet"
    proc = oilpipe("historian", "export", "--historian", str(historian), "--format", "parquet", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    table = pq.read_table(out)
    assert table.num_rows == 19
    assert str(table.schema.field("flow_m3_s").type) == "double"
    assert str(table.schema.field("cycle").type) == "int64" and str(table.schema.field("mode").type) == "string"


def test_export_errors_are_one_line(historian, tmp_path):
    base = ("historian", "export", "--historian", str(historian))
    assert "not in" in one_error_line(oilpipe(*base, "--tags", "nope", "--format", "csv"))
    assert "ISO 8601" in one_error_line(oilpipe(*base, "--from", "yesterday", "--format", "csv"))
    assert "--out FILE" in one_error_line(oilpipe(*base, "--format", "parquet"))
    assert "no such file" in one_error_line(oilpipe("historian", "info", "--historian", str(tmp_path / "none")))
    junk = tmp_path / "junk.sqlite"
    junk.write_text("not a database")
    assert "cannot be read" in one_error_line(oilpipe("historian", "info", "--historian", str(junk)))
