"""The historian: every cycle and every event, appended to SQLite in WAL mode.

One transaction per cycle holds the cycle's row (mode, commands, solver
status, estimates, timings), its measurements (raw value, link quality and
the validator's verdict, one row per tag) and the events raised in it. A
commit in WAL mode is on disk (in the OS's hands) before the next cycle
starts, so a process killed at any moment loses at most the cycle in flight;
``synchronous = "full"`` also survives a power loss, at a few ms a commit.
Events that arrive between cycles (operator writes from the dispatch
server) are committed at once, in their own transaction.

All SQLite work runs on one worker thread owned by the historian; the
cycle awaits the commit, the event loop never blocks on the disk.

Tables::

    runs(run_id, started_wall, pid, io, lockstep, controller, config)
    cycles(id, run_id, cycle, t_s, plant_time_s, step, wall_time, mode, fallback_kind,
           reason, status, qp_status, fallback_rung, setpoint_m3_s, speed_cmd_1,
           speed_cmd_2, run_1, run_2, wrote, wrote_coils, heartbeat, healthy, link,
           overrun, start_lag_ms, read_ms, compute_ms, core_ms, write_ms, publish_ms,
           record_ms, flow_estimate_m3_s, disturbance_estimate_m3_s, a_hat, diagnostics)
    measurements(cycle_id, tag, value, quality, status, verdict)
    events(id, run_id, cycle_id, t_s, wall_time, kind, source, message, user, data)

``record_ms`` of a row is the previous cycle's record time (a row cannot
hold the time of its own commit).
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import sqlite3
import time
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["CycleRow", "Event", "Historian", "read_runs", "read_cycles", "read_measurements", "read_events"]

SCHEMA = """
CREATE TABLE IF NOT EXISTS runs(
    run_id INTEGER PRIMARY KEY, started_wall REAL, pid INTEGER, io TEXT, lockstep INTEGER,
    controller TEXT, config TEXT);
CREATE TABLE IF NOT EXISTS cycles(
    id INTEGER PRIMARY KEY, run_id INTEGER NOT NULL, cycle INTEGER NOT NULL, t_s REAL, plant_time_s REAL,
    step INTEGER, wall_time REAL, mode TEXT, fallback_kind TEXT, reason TEXT, status TEXT, qp_status TEXT,
    fallback_rung REAL, setpoint_m3_s REAL, speed_cmd_1 REAL, speed_cmd_2 REAL, run_1 INTEGER,
    run_2 INTEGER, wrote INTEGER, wrote_coils INTEGER, heartbeat INTEGER, healthy INTEGER, link TEXT,
    overrun INTEGER, start_lag_ms REAL, read_ms REAL, compute_ms REAL, core_ms REAL, write_ms REAL,
    publish_ms REAL, record_ms REAL, flow_estimate_m3_s REAL, disturbance_estimate_m3_s REAL,
    a_hat REAL, diagnostics TEXT);
CREATE INDEX IF NOT EXISTS cycles_run ON cycles(run_id, cycle);
CREATE TABLE IF NOT EXISTS measurements(
    cycle_id INTEGER NOT NULL, tag TEXT NOT NULL, value REAL, quality TEXT, status TEXT, verdict TEXT,
    PRIMARY KEY(cycle_id, tag)) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS events(
    id INTEGER PRIMARY KEY, run_id INTEGER, cycle_id INTEGER, t_s REAL, wall_time REAL, kind TEXT,
    source TEXT, message TEXT, user TEXT, data TEXT);
"""

CYCLE_COLUMNS = (
    "run_id", "cycle", "t_s", "plant_time_s", "step", "wall_time", "mode", "fallback_kind", "reason",
    "status", "qp_status", "fallback_rung", "setpoint_m3_s", "speed_cmd_1", "speed_cmd_2", "run_1", "run_2",
    "wrote", "wrote_coils", "heartbeat", "healthy", "link", "overrun", "start_lag_ms", "read_ms",
    "compute_ms", "core_ms", "write_ms", "publish_ms", "record_ms", "flow_estimate_m3_s",
    "disturbance_estimate_m3_s", "a_hat", "diagnostics",
)


@dataclass(frozen=True)
class Event:
    """Something worth a line in the event log: a mode change, an operator write, an alarm."""

    kind: str
    """``mode_change``, ``operator_write``, ``alarm``, ``alarm_cleared``, ``service``."""
    message: str
    t_s: float | None = None
    source: str = "controller"
    user: str | None = None
    data: dict[str, Any] = field(default_factory=dict)
    wall_time: float = field(default_factory=time.time)


@dataclass
class CycleRow:
    values: dict[str, Any]
    measurements: Mapping[str, tuple[float | None, str, str, str]]
    """tag -> (value, link quality, reading status, validator verdict)."""
    events: list[Event] = field(default_factory=list)


def _finite(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _json(obj: Any) -> str:
    return json.dumps(obj, default=str, allow_nan=True, separators=(",", ":"))


class Historian:
    """Append-only store of one service's cycles and events (one ``run`` per start)."""

    def __init__(self, path: Path | str, synchronous: str = "normal"):
        self.path = Path(path)
        self.synchronous = synchronous.upper()
        self.run_id: int | None = None
        self.rows = 0
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="historian")
        self._db: sqlite3.Connection | None = None

    # ---------------------------------------------------------------- worker-thread side
    def _open(self, meta: dict[str, Any]) -> int:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        db.execute("PRAGMA journal_mode=WAL")
        db.execute(f"PRAGMA synchronous={self.synchronous}")
        db.executescript(SCHEMA)
        cur = db.execute(
            "INSERT INTO runs(started_wall, pid, io, lockstep, controller, config) VALUES (?,?,?,?,?,?)",
            (time.time(), os.getpid(), meta.get("io"), int(bool(meta.get("lockstep"))), meta.get("controller"),
             _json(meta.get("config", {}))),
        )
        self._db = db
        return int(cur.lastrowid)

    def _write_events(self, db: sqlite3.Connection, cycle_id: int | None, events: list[Event]) -> None:
        db.executemany(
            "INSERT INTO events(run_id, cycle_id, t_s, wall_time, kind, source, message, user, data)"
            " VALUES (?,?,?,?,?,?,?,?,?)",
            [(self.run_id, cycle_id, _finite(e.t_s), e.wall_time, e.kind, e.source, e.message, e.user, _json(e.data))
             for e in events],
        )

    def _record(self, row: CycleRow) -> int:
        db = self._db
        assert db is not None, "historian not open"
        values = dict(row.values, run_id=self.run_id)
        values["diagnostics"] = _json(values.get("diagnostics") or {})
        db.execute("BEGIN")
        try:
            cur = db.execute(
                f"INSERT INTO cycles({', '.join(CYCLE_COLUMNS)}) VALUES ({', '.join('?' * len(CYCLE_COLUMNS))})",
                [_finite(values.get(c)) for c in CYCLE_COLUMNS],
            )
            cycle_id = int(cur.lastrowid)
            db.executemany(
                "INSERT INTO measurements(cycle_id, tag, value, quality, status, verdict) VALUES (?,?,?,?,?,?)",
                [(cycle_id, tag, _finite(v), q, s, verdict) for tag, (v, q, s, verdict) in row.measurements.items()],
            )
            if row.events:
                self._write_events(db, cycle_id, row.events)
            db.execute("COMMIT")
        except BaseException:
            db.execute("ROLLBACK")
            raise
        return cycle_id

    def _event(self, events: list[Event]) -> None:
        db = self._db
        if db is None:
            return
        db.execute("BEGIN")
        self._write_events(db, None, events)
        db.execute("COMMIT")

    def _close(self) -> None:
        if self._db is not None:
            self._db.close()
            self._db = None

    # ---------------------------------------------------------------- event-loop side
    async def open(self, meta: dict[str, Any]) -> int:
        loop = asyncio.get_running_loop()
        self.run_id = await loop.run_in_executor(self._executor, self._open, meta)
        return self.run_id

    async def record(self, row: CycleRow) -> int:
        """Commit one cycle; returns its row id once it is durable."""
        loop = asyncio.get_running_loop()
        cycle_id = await loop.run_in_executor(self._executor, self._record, row)
        self.rows += 1
        return cycle_id

    def event_now(self, event: Event) -> None:
        """Commit an event that belongs to no cycle (an operator write), without waiting for it."""
        self._executor.submit(self._event, [event])

    async def run_in_worker(self, fn, *args):
        """Run other slow file work (the warm-restart state) on the historian's thread, in order."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._executor, fn, *args)

    async def close(self) -> None:
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(self._executor, self._close)
        self._executor.shutdown(wait=True)


# ---------------------------------------------------------------- reading (analysis, tests)


def _connect_ro(path: Path | str) -> sqlite3.Connection:
    db = sqlite3.connect(f"file:{Path(path)}?mode=ro", uri=True)
    db.row_factory = sqlite3.Row
    return db


def read_runs(path: Path | str) -> list[dict[str, Any]]:
    with _connect_ro(path) as db:
        return [dict(r) for r in db.execute("SELECT * FROM runs ORDER BY run_id")]


def read_cycles(path: Path | str, run_id: int | None = None) -> list[dict[str, Any]]:
    """Cycle rows in commit order; NULL floats come back as NaN, ``diagnostics`` as a dict."""
    sql = "SELECT * FROM cycles" + (" WHERE run_id = ?" if run_id is not None else "") + " ORDER BY id"
    with _connect_ro(path) as db:
        rows = [dict(r) for r in db.execute(sql, () if run_id is None else (run_id,))]
    for r in rows:
        r["diagnostics"] = json.loads(r["diagnostics"] or "{}")
        for k, v in r.items():
            if v is None and k not in ("qp_status", "reason", "fallback_kind", "status", "link"):
                r[k] = math.nan
    return rows


def read_measurements(path: Path | str) -> dict[int, dict[str, dict[str, Any]]]:
    """``{cycle_id: {tag: {value, quality, status, verdict}}}``."""
    out: dict[int, dict[str, dict[str, Any]]] = {}
    with _connect_ro(path) as db:
        for r in db.execute("SELECT * FROM measurements"):
            v = r["value"]
            out.setdefault(r["cycle_id"], {})[r["tag"]] = {
                "value": math.nan if v is None else v, "quality": r["quality"], "status": r["status"],
                "verdict": r["verdict"],
            }
    return out


def read_events(path: Path | str, kind: str | None = None) -> list[dict[str, Any]]:
    sql = "SELECT * FROM events" + (" WHERE kind = ?" if kind else "") + " ORDER BY id"
    with _connect_ro(path) as db:
        rows = [dict(r) for r in db.execute(sql, (kind,) if kind else ())]
    for r in rows:
        r["data"] = json.loads(r["data"] or "{}")
    return rows


# ---------------------------------------------------------------- analysis: the study's metrics from a HIL run


def replay_study_record(
    path: Path | str,
    scenario,
    plant_config,
    controller: str,
    run_id: int | None = None,
    tags_path: Path | str | None = None,
    plc_path: Path | str | None = None,
):
    """The offline study's :class:`~oilpipe.study.RunRecord` of a lockstep HIL run, from its historian.

    The plant process exposes only measured tags, so the true values the
    study's metrics need are recovered by replay: a lockstep plant is
    deterministic, and the historian holds every command the service wrote
    (speeds as the plant decoded them: float32). The recorded commands are
    fed, cycle by cycle, to the plant process's own core
    (:class:`plant_sim.process.PlantCore`, built from the same scenario and
    configs); the replay is checked against the historian, every measured
    value bit for bit. Returns ``(record, check)`` with ``check`` counting
    the cycles and the measurement mismatches (0 when the replay is exact).

    Analysis only (tests, benchmarks): the control path never imports the plant.
    """
    from oilpipe.signals import station_tag
    from oilpipe.study import RunRecord, record_row
    from oilpipe.tagcodec import float32_to_registers, registers_to_float32
    from oilpipe.tags import load_tag_table
    from plant_sim.plc import load_plc_config
    from plant_sim.process import PlantCore

    def f32(x: float) -> float:
        return registers_to_float32(float32_to_registers(x))

    cycles = read_cycles(path, run_id)
    meas = read_measurements(path)
    table = load_tag_table(tags_path)
    plant = PlantCore(plant_config, scenario, load_plc_config(plc_path), table, lockstep=True)
    names = [s.name for s in plant_config.pipeline.stations]
    commands = dict(plant.initial_commands)
    image = plant.initial.input_image
    rec = RunRecord(controller=controller, scenario=scenario, plant=plant_config)
    mismatches = 0
    time_mismatches = 0
    ir0, _ = plant.codec.block("input_register")
    for row in cycles:
        out = plant.outputs
        if abs(out.time_s - row["plant_time_s"]) > 1e-6:
            time_mismatches += 1
        published = plant.codec.decode_registers("input_register", ir0, image)
        for tag, m in meas.get(row["id"], {}).items():
            r = published[tag]
            same = (r.good == (m["quality"] in ("good", "stale"))) and (
                not r.good or float(r.value) == float(m["value"]))
            mismatches += int(not same)
        d = dict(row["diagnostics"])
        for key in ("flow_estimate_m3_s", "disturbance_estimate_m3_s", "a_hat", "fallback_rung"):
            d[key] = row[key]
        rec.rows.append(record_row(
            row["t_s"], out, meas.get(row["id"], {}).get("flow_m3_s", {}).get("value"), row["setpoint_m3_s"],
            (row["speed_cmd_1"], row["speed_cmd_2"]), d, row["mode"], row["status"], row["core_ms"],
        ))
        if row["wrote"]:
            for k, n in enumerate(names):
                commands[station_tag(n, "speed_setpoint")] = f32(row[f"speed_cmd_{k + 1}"])
                commands[station_tag(n, "mode_request")] = 1
                if row["wrote_coils"]:
                    commands[station_tag(n, "run")] = bool(row[f"run_{k + 1}"])
            commands["heartbeat"] = int(row["heartbeat"])
        result = plant.step(commands)
        commands.update(result.write_backs)
        image = result.input_image
    check = {"cycles": len(cycles), "measurement_mismatches": mismatches, "time_mismatches": time_mismatches}
    return rec, check
