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

**At open** the file is checked: a directory, a file that is not SQLite, a
truncated or corrupt one (``PRAGMA quick_check``, bounded in time) or one
whose tables are not this historian's raises :class:`HistorianFileError`
(``bad_file``); with ``on_bad_file = "move_aside"`` such a file (and its
``-wal``/``-shm``) is renamed to ``<name>.<UTC stamp>.bad`` and a new one is
created, with a ``service`` event that says so. A file that cannot be
created or written (an unwritable directory, a full disk) raises it too,
without ``bad_file``: moving it would not help.

**During the run** :meth:`Historian.record` never raises. A cycle that
cannot be written (disk full, I/O error, read-only file system, the file
removed or replaced) stays in a bounded in-memory backlog
(``backlog_rows``); every later call retries, on a fresh connection, and
writes the backlog in order before the new row. When the backlog overflows
the oldest rows are dropped (their events are kept, up to a bound) and, once
writing works again, a ``gap`` event records the first and last cycle and
``t_s`` lost and their count. :attr:`Historian.ok`, ``error``,
``backlog``, ``write_errors`` and ``dropped_rows`` tell the cycle what to
alarm and publish.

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
import logging
import math
import os
import sqlite3
import time
from collections import deque
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

from controller.service.persist import move_aside

__all__ = [
    "CycleRow",
    "Event",
    "Historian",
    "verdicts",
    "HistorianFileError",
    "read_runs",
    "read_cycles",
    "read_measurements",
    "read_events",
    "historian_tags",
    "iter_export_cycles",
    "iter_export_events",
    "historian_info",
]

log = logging.getLogger("controller.service.historian")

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

COMPANIONS = ("-wal", "-shm", "-journal")
"""SQLite's files next to the database; they move with it."""
FLUSH_CHUNK = 100
"""Backlog rows per transaction when catching up."""
MAX_KEPT_EVENTS = 1000
"""Events of dropped rows kept for the gap's transaction; more are counted, not kept."""


def _medium_failure(exc: BaseException) -> bool:
    """A failure of the medium (disk full, I/O, read-only, locked, file gone or corrupt): the row waits.

    Anything else (a value SQLite cannot bind, a constraint) is the row's own
    fault: it could never be written and is dropped instead of blocking the backlog.
    """
    return isinstance(exc, sqlite3.OperationalError | OSError | HistorianFileError) or type(exc) is sqlite3.DatabaseError


def _expected_columns() -> dict[str, set[str]]:
    db = sqlite3.connect(":memory:")
    try:
        db.executescript(SCHEMA)
        return {t: {r[1] for r in db.execute(f"PRAGMA table_info({t})")}
                for t in ("runs", "cycles", "measurements", "events")}
    finally:
        db.close()


EXPECTED_COLUMNS = _expected_columns()


@dataclass(frozen=True)
class Event:
    """Something worth a line in the event log: a mode change, an operator write, an alarm."""

    kind: str
    """``mode_change``, ``operator_write``, ``alarm``, ``alarm_cleared``, ``service``, ``gap``."""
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


class HistorianFileError(Exception):
    """The historian file cannot be used; the message is one line naming the file and why.

    ``bad_file``: the file itself is not a usable historian (a directory, not
    SQLite, truncated or corrupt, other tables), so moving it aside helps;
    otherwise the medium is at fault (cannot create or write).
    """

    def __init__(self, path: Path, reason: str, bad_file: bool):
        super().__init__(f"historian {path}: {reason}")
        self.path, self.reason, self.bad_file = path, reason, bad_file


@dataclass
class _Lost:
    """Rows dropped from the backlog, not yet recorded as a gap."""

    cycles: int = 0
    first_cycle: int | None = None
    last_cycle: int | None = None
    first_t_s: float | None = None
    last_t_s: float | None = None
    events: list[Event] = field(default_factory=list)
    events_lost: int = 0

    def add(self, item: CycleRow | list[Event], events_kept_max: int) -> None:
        events = item if isinstance(item, list) else item.events
        if isinstance(item, CycleRow):
            c, t = item.values.get("cycle"), _finite(item.values.get("t_s"))
            self.cycles += 1
            if self.first_cycle is None:
                self.first_cycle, self.first_t_s = c, t
            self.last_cycle, self.last_t_s = c, t
        for e in events:
            if len(self.events) < events_kept_max:
                self.events.append(e)
            else:
                self.events_lost += 1

    def gap_event(self, backlog_rows: int) -> Event:
        msg = (f"historian gap: {self.cycles} cycle rows lost, cycles {self.first_cycle}..{self.last_cycle} "
               f"(t_s {self.first_t_s}..{self.last_t_s}): the backlog of {backlog_rows} rows overflowed "
               f"while the historian could not write")
        return Event("gap", msg, self.first_t_s, "historian", data={
            "first_cycle": self.first_cycle, "last_cycle": self.last_cycle, "first_t_s": self.first_t_s,
            "last_t_s": self.last_t_s, "cycles": self.cycles, "events_kept": len(self.events),
            "events_lost": self.events_lost})


def _finite(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _json(obj: Any) -> str:
    return json.dumps(obj, default=str, allow_nan=True, separators=(",", ":"))


def _describe(exc: BaseException) -> str:
    if isinstance(exc, HistorianFileError):
        return exc.reason
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    name = getattr(exc, "sqlite_errorname", None)
    return f"{exc} ({name})" if name else f"{type(exc).__name__}: {exc}"


class Historian:
    """Append-only store of one service's cycles and events (one ``run`` per start); see the module docstring."""

    def __init__(self, path: Path | str, synchronous: str = "normal", on_bad_file: str = "fail",
                 backlog_rows: int = 1800, quick_check_max_s: float = 5.0, flush_budget_s: float = 0.5):
        self.path = Path(path)
        self.synchronous = synchronous.upper()
        self.on_bad_file = on_bad_file
        self.backlog_rows = int(backlog_rows)
        self.quick_check_max_s = quick_check_max_s
        self.flush_budget_s = flush_budget_s
        self.run_id: int | None = None
        self.rows = 0
        """Cycle rows committed by this process."""
        self.ok = True
        """The last write succeeded and nothing waits in the backlog."""
        self.error = ""
        """Why the last write failed ("" after a success)."""
        self.write_errors = 0
        """Failed write attempts (each failed transaction or reconnect counts one)."""
        self.dropped_rows = 0
        """Cycle rows dropped because the backlog overflowed (each is inside a ``gap`` event once written)."""
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="historian")
        self._db: sqlite3.Connection | None = None
        self._ident: tuple[int, int] | None = None
        self._run_row: tuple | None = None
        self._backlog: deque[CycleRow | list[Event]] = deque()
        self._lost: _Lost | None = None
        self._notes: list[Event] = []
        self._chunk = FLUSH_CHUNK

    @property
    def backlog(self) -> int:
        """Rows (and between-cycle event batches) waiting to be written."""
        return len(self._backlog)

    # ---------------------------------------------------------------- worker-thread side: the file
    def _classify(self, exc: BaseException, doing: str) -> HistorianFileError:
        name = getattr(exc, "sqlite_errorname", "") or ""
        if name.startswith("SQLITE_NOTADB"):
            return HistorianFileError(self.path, f"not an SQLite database ({exc})", True)
        if name.startswith("SQLITE_CORRUPT"):
            return HistorianFileError(self.path, f"corrupt or truncated ({exc})", True)
        return HistorianFileError(self.path, f"cannot {doing} ({_describe(exc)})", False)

    def _integrity(self, db: sqlite3.Connection) -> None:
        """``PRAGMA quick_check``, stopped after ``quick_check_max_s`` (a huge file gets the other checks only).

        A truncated file does not get this far: SQLite compares the page count
        in its header with the file's size at the first read.
        """
        if self.quick_check_max_s <= 0:
            return
        deadline = time.monotonic() + self.quick_check_max_s
        db.set_progress_handler(lambda: int(time.monotonic() > deadline), 10000)
        try:
            rows = db.execute("PRAGMA quick_check(3)").fetchall()
        except sqlite3.OperationalError as exc:
            if getattr(exc, "sqlite_errorname", "") == "SQLITE_INTERRUPT":
                log.info("historian %s: quick_check stopped after %g s; SQLite's open checks and the schema "
                         "check only", self.path, self.quick_check_max_s)
                return
            raise
        finally:
            db.set_progress_handler(None, 0)
        if [r[0] for r in rows] != ["ok"]:
            found = " / ".join(" ".join(str(r[0]).split()) for r in rows)
            raise HistorianFileError(self.path, f"fails the integrity check: {found[:300]}", True)

    def _check_schema(self, db: sqlite3.Connection, present_only: bool = False) -> None:
        """Every table has this historian's columns (``present_only``: the tables that exist already)."""
        for table, expected in EXPECTED_COLUMNS.items():
            have = {r[1] for r in db.execute(f"PRAGMA table_info({table})")}
            if present_only and not have:
                continue
            missing = sorted(expected - have)
            if missing:
                shown = ", ".join(missing[:4]) + (", ..." if len(missing) > 4 else "")
                raise HistorianFileError(
                    self.path, f"table {table} lacks {len(missing)} of its columns ({shown}): not this service's "
                               "historian", True)

    def _connect(self, check: bool) -> sqlite3.Connection:
        """Open the file in WAL mode with the schema; ``check`` adds the integrity check. Raises HistorianFileError."""
        if os.path.isdir(self.path):
            raise HistorianFileError(self.path, "is a directory, not an SQLite file", True)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise HistorianFileError(self.path, f"cannot create its directory ({_describe(exc)})", False) from None
        db: sqlite3.Connection | None = None
        try:
            db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
            mode = db.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise HistorianFileError(self.path, f"cannot use WAL mode (journal_mode stays {mode})", False)
            db.execute(f"PRAGMA synchronous={self.synchronous}")
            if check:
                self._integrity(db)
            self._check_schema(db, present_only=True)
            db.executescript(SCHEMA)
            self._check_schema(db)
        except HistorianFileError:
            _close_quietly(db)
            raise
        except (sqlite3.Error, OSError) as exc:
            _close_quietly(db)
            raise self._classify(exc, "open or write it") from None
        return db

    def _stat(self) -> tuple[int, int] | None:
        try:
            st = os.stat(self.path)
        except OSError:
            return None
        return st.st_dev, st.st_ino

    def _open(self, meta: dict[str, Any]) -> int:
        try:
            db = self._connect(check=True)
        except HistorianFileError as exc:
            if not (exc.bad_file and self.on_bad_file == "move_aside"):
                raise
            try:
                dest = move_aside(self.path, COMPANIONS)
            except OSError as err:
                raise HistorianFileError(self.path, f"{exc.reason}; could not move it aside ({_describe(err)})",
                                         False) from None
            message = (f"historian file {self.path} was not usable ({exc.reason}): moved aside to {dest}; "
                       "recording in a new file")
            log.warning(message, extra={"historian": str(self.path), "moved_to": str(dest)})
            self._notes.append(Event("service", message, source="historian", data={
                "historian": "moved_aside", "reason": exc.reason, "moved_to": str(dest)}))
            db = self._connect(check=True)
        row = (time.time(), os.getpid(), meta.get("io"), int(bool(meta.get("lockstep"))), meta.get("controller"),
               _json(meta.get("config", {})))
        try:
            cur = db.execute(
                "INSERT INTO runs(started_wall, pid, io, lockstep, controller, config) VALUES (?,?,?,?,?,?)", row)
            assert cur.lastrowid is not None  # an INSERT's row
            self.run_id = int(cur.lastrowid)
            if self._notes:
                db.execute("BEGIN")
                self._write_events(db, None, self._notes)
                db.execute("COMMIT")
                self._notes = []
        except sqlite3.Error as exc:
            _close_quietly(db)
            raise self._classify(exc, "write it") from None
        self._run_row = (self.run_id, *row)
        self._db = db
        self._ident = self._stat()
        return self.run_id

    def _reconnect(self) -> None:
        """A fresh connection for the retry after a failure, in the same run (a new file gets the run's row)."""
        self._close_db()
        existed = os.path.lexists(self.path)
        if not existed:
            # SQLite leaves the -wal/-shm of a database unlinked while open; they would not fit a new file.
            for s in COMPANIONS:
                try:
                    os.unlink(f"{self.path}{s}")
                except FileNotFoundError:
                    pass
        db = self._connect(check=False)
        try:
            db.execute("INSERT OR IGNORE INTO runs(run_id, started_wall, pid, io, lockstep, controller, config)"
                       " VALUES (?,?,?,?,?,?,?)", cast(tuple, self._run_row))
        except BaseException:
            _close_quietly(db)
            raise
        self._db, self._ident = db, self._stat()
        if not existed:
            self._notes.append(Event("service", f"historian file {self.path} was created again: the rows before "
                                                "are in the file that was removed", source="historian",
                                     data={"historian": "recreated"}))

    def _ensure_db(self) -> sqlite3.Connection:
        if self._db is not None:
            ident = self._stat()
            if ident == self._ident:
                return self._db
            what = "removed" if ident is None else "replaced"
            log.warning("historian file %s was %s while open; reopening it", self.path, what)
            self._notes.append(Event("service", f"historian file {self.path} was {what} while in use",
                                     source="historian", data={"historian": what}))
            self._close_db()
        self._reconnect()
        assert self._db is not None
        return self._db

    def _close_db(self) -> None:
        db, self._db = self._db, None
        _close_quietly(db)

    # ---------------------------------------------------------------- worker-thread side: writing
    def _write_events(self, db: sqlite3.Connection, cycle_id: int | None, events: list[Event]) -> None:
        db.executemany(
            "INSERT INTO events(run_id, cycle_id, t_s, wall_time, kind, source, message, user, data)"
            " VALUES (?,?,?,?,?,?,?,?,?)",
            [(self.run_id, cycle_id, _finite(e.t_s), e.wall_time, e.kind, e.source, e.message, e.user, _json(e.data))
             for e in events],
        )

    def _insert_row(self, db: sqlite3.Connection, row: CycleRow) -> None:
        values = dict(row.values, run_id=self.run_id)
        values["diagnostics"] = _json(values.get("diagnostics") or {})
        cur = db.execute(
            f"INSERT INTO cycles({', '.join(CYCLE_COLUMNS)}) VALUES ({', '.join('?' * len(CYCLE_COLUMNS))})",
            [_finite(values.get(c)) for c in CYCLE_COLUMNS],
        )
        assert cur.lastrowid is not None  # an INSERT's row
        cycle_id = int(cur.lastrowid)
        db.executemany(
            "INSERT INTO measurements(cycle_id, tag, value, quality, status, verdict) VALUES (?,?,?,?,?,?)",
            [(cycle_id, tag, _finite(v), q, s, verdict) for tag, (v, q, s, verdict) in row.measurements.items()],
        )
        if row.events:
            self._write_events(db, cycle_id, row.events)

    def _commit(self, db: sqlite3.Connection, items: list[CycleRow | list[Event]]) -> int:
        """One transaction: notes, the gap (and the events of its rows), then ``items`` in order; rows written."""
        rows = 0
        db.execute("BEGIN")
        try:
            if self._notes:
                self._write_events(db, None, self._notes)
            if self._lost is not None:
                self._write_events(db, None, [self._lost.gap_event(self.backlog_rows), *self._lost.events])
            for item in items:
                if isinstance(item, CycleRow):
                    self._insert_row(db, item)
                    rows += 1
                else:
                    self._write_events(db, None, item)
            db.execute("COMMIT")
        except BaseException:
            try:
                db.execute("ROLLBACK")
            except sqlite3.Error:
                pass  # SQLite already rolled back (disk full, I/O error)
            raise
        if self._lost is not None:
            log.warning("%s", self._lost.gap_event(self.backlog_rows).message)
        self._notes, self._lost = [], None
        return rows

    def _drop_oldest(self) -> None:
        item = self._backlog.popleft()
        if self._lost is None:
            self._lost = _Lost()
        self._lost.add(item, MAX_KEPT_EVENTS)
        if isinstance(item, CycleRow):
            self.dropped_rows += 1

    def _flush(self) -> bool:
        """Write the backlog in order, as far as the time budget goes; True when all of it is written."""
        start = time.monotonic()
        while self._backlog or self._lost is not None or self._notes:
            n = min(len(self._backlog), self._chunk)
            items = [self._backlog[i] for i in range(n)]
            try:
                db = self._ensure_db()
                self.rows += self._commit(db, items)
            except Exception as exc:
                self.write_errors += 1
                if _medium_failure(exc):
                    self.error = _describe(exc)
                    self._close_db()  # the retry starts from a fresh connection
                    return False
                # The data, not the medium: this row can never be written.
                if n > 1:
                    self._chunk = 1  # find the row, one at a time
                elif n == 1:
                    log.error("historian: a cycle row that cannot be written is dropped (%s)", _describe(exc))
                    self._drop_oldest()
                else:
                    log.error("historian: events that cannot be written are dropped (%s)", _describe(exc))
                    self._notes, self._lost = [], None
                continue
            for _ in range(n):
                self._backlog.popleft()
            self._chunk = FLUSH_CHUNK
            self.error = ""
            if time.monotonic() - start > self.flush_budget_s:
                break
        return not self._backlog

    def _submit(self, item: CycleRow | list[Event]) -> bool:
        """Queue ``item`` behind the backlog and write what can be written; never raises."""
        try:
            self._backlog.append(item)
            if self.run_id is None:  # not open (or open failed): the rows wait
                self.error = self.error or "historian not open"
                done = False
            else:
                done = self._flush()
            while len(self._backlog) > self.backlog_rows:  # only rows that could not be written count
                self._drop_oldest()
            self.ok = done and not self.error
            return done
        except Exception as exc:  # nothing from the historian reaches the cycle
            log.exception("historian: unexpected failure")
            self.ok, self.error = False, _describe(exc)
            self.write_errors += 1
            return False

    def _close(self) -> None:
        if self._backlog and self.run_id is not None:
            self.flush_budget_s = math.inf
            self._flush()
        if self._backlog:
            log.error("historian %s: %d rows could not be written before shutdown (%s)", self.path,
                      len(self._backlog), self.error or "not open")
        self._close_db()

    # ---------------------------------------------------------------- event-loop side
    async def open(self, meta: dict[str, Any]) -> int:
        """Open (check, create) the file and add this start's ``runs`` row. Raises :class:`HistorianFileError`."""
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(self._executor, self._open, meta)
        assert self.run_id is not None
        return self.run_id

    async def record(self, row: CycleRow) -> bool:
        """Commit one cycle (behind any backlog); True when it is durable now. Never raises."""
        loop = asyncio.get_running_loop()
        try:
            return await loop.run_in_executor(self._executor, self._submit, row)
        except Exception as exc:  # the executor itself failed (shut down): the cycle goes on
            self.ok, self.error = False, _describe(exc)
            self.write_errors += 1
            return False

    def event_now(self, event: Event) -> None:
        """Commit an event that belongs to no cycle (an operator write), without waiting for it."""
        try:
            self._executor.submit(self._submit, [event])
        except RuntimeError:  # shut down
            log.warning("historian closed; event not recorded: %s", event.message)

    async def run_in_worker(self, fn, *args):
        """Run other slow file work (the warm-restart state) on the historian's thread, in order."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._executor, fn, *args)

    async def close(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            await loop.run_in_executor(self._executor, self._close)
        finally:
            self._executor.shutdown(wait=True)


def _close_quietly(db: sqlite3.Connection | None) -> None:
    if db is not None:
        try:
            db.close()
        except sqlite3.Error:
            pass


# ---------------------------------------------------------------- reading (analysis, tests)


def _connect_ro(path: Path | str) -> sqlite3.Connection:
    db = sqlite3.connect(f"file:{Path(path)}?mode=ro", uri=True)
    db.row_factory = sqlite3.Row
    return db


def verdicts(measurements: Mapping[str, Mapping[str, Any]]) -> dict[str, str]:
    """The validator's reasons of one cycle's measurement rows (``read_measurements``): tag -> why not taken."""
    return {tag: str(m["verdict"]) for tag, m in measurements.items()
            if m.get("verdict") not in (None, "ok", "not_checked")}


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


# ---------------------------------------------------------------- reading: export and summary (oilpipe historian)

EXPORT_CYCLE_COLUMNS = (
    "run_id", "cycle", "t_s", "plant_time_s", "wall_time", "mode", "fallback_kind", "status", "qp_status",
    "fallback_rung", "setpoint_m3_s", "speed_cmd_1", "speed_cmd_2", "run_1", "run_2", "wrote", "heartbeat",
    "healthy", "link", "overrun", "start_lag_ms", "read_ms", "compute_ms", "core_ms", "write_ms", "publish_ms",
    "record_ms", "flow_estimate_m3_s", "disturbance_estimate_m3_s", "a_hat",
)
"""The cycle columns of an export, in order (``diagnostics`` stays in the file: it is a JSON blob)."""
EXPORT_EVENT_COLUMNS = ("id", "run_id", "cycle_id", "t_s", "wall_time", "kind", "source", "message", "user", "data")
EXPORT_CHUNK = 2000


def historian_tags(path: Path | str) -> list[str]:
    """The measurement tags the file holds, sorted."""
    with _connect_ro(path) as db:
        return [r[0] for r in db.execute("SELECT DISTINCT tag FROM measurements ORDER BY tag")]


def _window(time_column: str, wall_from: float | None, wall_to: float | None, t_from: float | None,
            t_to: float | None, run_id: int | None) -> tuple[str, list]:
    where, params = [], []
    for col, lo, hi in (("wall_time", wall_from, wall_to), (time_column, t_from, t_to)):
        if lo is not None:
            where.append(f"{col} >= ?")
            params.append(lo)
        if hi is not None:
            where.append(f"{col} < ?")
            params.append(hi)
    if run_id is not None:
        where.append("run_id = ?")
        params.append(run_id)
    return (" WHERE " + " AND ".join(where)) if where else "", params


def iter_export_cycles(path: Path | str, tags: list[str] | None = None, wall_from: float | None = None,
                       wall_to: float | None = None, t_from: float | None = None, t_to: float | None = None,
                       run_id: int | None = None):
    """The cycles in a window, one dict a cycle: ``EXPORT_CYCLE_COLUMNS`` then, per tag, its value, quality
    and verdict (``<tag>``, ``<tag>_quality``, ``<tag>_verdict``).

    The window: wall time (UNIX seconds, ``[wall_from, wall_to)``), the controller's time ``t_s``
    (``[t_from, t_to)``) and a run; any may be None. ``tags``: None for every tag in the file.
    Reads in chunks of ``EXPORT_CHUNK`` cycles (a file of any size, read-only, while the service writes).
    """
    tags = historian_tags(path) if tags is None else list(tags)
    where, params = _window("t_s", wall_from, wall_to, t_from, t_to, run_id)
    cols = ", ".join(("id", *EXPORT_CYCLE_COLUMNS))
    with _connect_ro(path) as db:
        last_id = -1
        while True:
            cond = (where + " AND id > ?") if where else " WHERE id > ?"
            rows = db.execute(f"SELECT {cols} FROM cycles{cond} ORDER BY id LIMIT {EXPORT_CHUNK}",
                              [*params, last_id]).fetchall()
            if not rows:
                return
            lo, hi = rows[0]["id"], rows[-1]["id"]
            meas: dict[int, dict[str, tuple]] = {}
            if tags:
                marks = ",".join("?" * len(tags))
                for m in db.execute(f"SELECT cycle_id, tag, value, quality, verdict FROM measurements "
                                    f"WHERE cycle_id BETWEEN ? AND ? AND tag IN ({marks})", [lo, hi, *tags]):
                    meas.setdefault(m[0], {})[m[1]] = (m[2], m[3], m[4])
            for r in rows:
                out = {c: r[c] for c in EXPORT_CYCLE_COLUMNS}
                got = meas.get(r["id"], {})
                for tag in tags:
                    v, q, verdict = got.get(tag, (None, None, None))
                    out[tag], out[f"{tag}_quality"], out[f"{tag}_verdict"] = v, q, verdict
                yield out
            last_id = hi


def iter_export_events(path: Path | str, wall_from: float | None = None, wall_to: float | None = None,
                       t_from: float | None = None, t_to: float | None = None, run_id: int | None = None,
                       kinds: list[str] | None = None):
    """The events in a window (as :func:`iter_export_cycles`), one dict an event, ``data`` as JSON text."""
    where, params = _window("t_s", wall_from, wall_to, t_from, t_to, run_id)
    if kinds:
        where += (" AND " if where else " WHERE ") + f"kind IN ({','.join('?' * len(kinds))})"
        params += list(kinds)
    with _connect_ro(path) as db:
        for r in db.execute(f"SELECT {', '.join(EXPORT_EVENT_COLUMNS)} FROM events{where} ORDER BY id", params):
            yield dict(r)


def historian_info(path: Path | str) -> dict[str, Any]:
    """What a historian file holds: per run its start, cycles, time spans, missing cycles and gaps; row counts.

    ``missing_cycles``: cycle numbers absent between a run's first and last row (rows never written);
    ``gap_events``: the historian's own ``gap`` events (rows it dropped after a long write failure).
    """
    path = Path(path)
    with _connect_ro(path) as db:
        counts = {t: db.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0]
                  for t in ("runs", "cycles", "measurements", "events")}
        runs = []
        for run in db.execute("SELECT * FROM runs ORDER BY run_id").fetchall():
            rid = run["run_id"]
            s = db.execute(
                "SELECT COUNT(*) n, MIN(cycle) c0, MAX(cycle) c1, MIN(t_s) t0, MAX(t_s) t1, MIN(plant_time_s) p0, "
                "MAX(plant_time_s) p1, MIN(wall_time) w0, MAX(wall_time) w1, SUM(healthy = 0) unhealthy, "
                "SUM(overrun) overruns, SUM(mode = 'Fallback') fallback FROM cycles WHERE run_id = ?",
                (rid,)).fetchone()
            kinds = dict(db.execute("SELECT kind, COUNT(*) FROM events WHERE run_id = ? GROUP BY kind ORDER BY kind",
                                    (rid,)).fetchall())
            gaps = [json.loads(r[0] or "{}") for r in
                    db.execute("SELECT data FROM events WHERE run_id = ? AND kind = 'gap' ORDER BY id", (rid,))]
            expected = (s["c1"] - s["c0"] + 1) if s["n"] else 0
            runs.append({
                "run_id": rid, "started_wall": run["started_wall"], "pid": run["pid"], "io": run["io"],
                "lockstep": bool(run["lockstep"]), "controller": run["controller"], "cycles": s["n"],
                "first_cycle": s["c0"], "last_cycle": s["c1"], "missing_cycles": expected - s["n"],
                "t_s": [s["t0"], s["t1"]], "plant_time_s": [s["p0"], s["p1"]], "wall_time": [s["w0"], s["w1"]],
                "unhealthy_cycles": s["unhealthy"] or 0, "overruns": s["overruns"] or 0,
                "fallback_cycles": s["fallback"] or 0, "events": kinds,
                "gap_events": [{k: g.get(k) for k in ("first_cycle", "last_cycle", "first_t_s", "last_t_s", "cycles")}
                               for g in gaps],
            })
        tags = [r[0] for r in db.execute("SELECT DISTINCT tag FROM measurements ORDER BY tag")]
    return {"path": str(path), "size_bytes": path.stat().st_size, "rows": counts, "tags": tags, "runs": runs}
