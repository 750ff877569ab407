"""``oilpipe historian``: the controller historian's data out, without SQL by hand.

    oilpipe historian info   [--historian FILE] [--json]
    oilpipe historian export [--historian FILE] [--from T] [--to T] [--run N] [--tags a,b]
                             [--events] --format csv|parquet [--out FILE]

``--from``/``--to``: an ISO 8601 time (wall clock; UTC when it has no offset), or a number of
seconds of the controller's clock ``t_s`` (a run's own time, from 0 at its take-over). The
window is ``[from, to)``. The default file is the service config's ``historian.path``
(``config/service.toml``: ``var/historian.sqlite``). Parquet needs pyarrow (``pip install
'oilpipe[parquet]'``). The file is opened read-only: a running service keeps writing.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from oilline.config import ConfigError

__all__ = ["add_arguments", "run", "parse_time"]

PARQUET_HINT = "pip install 'oilpipe[parquet]' (or pyarrow)"


def parse_time(text: str, option: str) -> tuple[str, float]:
    """``("wall", unix seconds)`` for an ISO 8601 time, ``("t_s", seconds)`` for a number."""
    try:
        v = float(text)
    except ValueError:
        pass
    else:
        if not math.isfinite(v):
            raise ConfigError(f"{option} {text}: not a finite number of seconds")
        return "t_s", v
    try:
        dt = datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise ConfigError(f"{option} {text!r}: neither an ISO 8601 time (2026-12-15T10:00:00Z) nor seconds "
                          "of the controller's clock (t_s)") from None
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=UTC)
    return "wall", dt.timestamp()


def _default_historian() -> Path:
    from controller.service.config import load_service_config
    from oilline.config import default_config_dir

    cfg = default_config_dir() / "service.toml"
    return Path(load_service_config(cfg if cfg.exists() else None).historian.path)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="historian_command", required=True)
    for name, help_text in (("info", "runs, time spans, row counts, missing cycles and gaps"),
                            ("export", "cycles (or events) in a time window as CSV or Parquet")):
        p = sub.add_parser(name, help=help_text)
        p.add_argument("--historian", default=None, metavar="FILE",
                       help="historian SQLite file (default: historian.path of config/service.toml)")
        if name == "info":
            p.add_argument("--json", action="store_true", help="the summary as JSON")
        else:
            p.add_argument("--from", dest="t_from", default=None, metavar="T",
                           help="start (inclusive): ISO 8601 wall time, or seconds of the controller's t_s")
            p.add_argument("--to", dest="t_to", default=None, metavar="T", help="end (exclusive), as --from")
            p.add_argument("--run", type=int, default=None, help="one run (run_id, see `historian info`)")
            p.add_argument("--tags", default=None,
                           help="comma-separated measurement tags (default: all); each gives value, quality, verdict")
            p.add_argument("--events", action="store_true", help="export the events instead of the cycles")
            p.add_argument("--format", choices=("csv", "parquet"), required=True)
            p.add_argument("--out", default=None, metavar="FILE", help="output file (default: stdout for csv)")


def _open_check(path: Path) -> None:
    import sqlite3

    if not path.is_file():
        raise ConfigError(f"historian {path}: no such file")
    try:
        from controller.service.historian import historian_tags

        historian_tags(path)
    except sqlite3.Error as exc:
        raise ConfigError(f"historian {path}: cannot be read as the controller's historian ({exc})") from None


def _iso(ts: float | None) -> str:
    if ts is None:
        return "-"
    return datetime.fromtimestamp(ts, UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


def _info(path: Path, as_json: bool) -> int:
    from controller.service.historian import historian_info

    info = historian_info(path)
    if as_json:
        print(json.dumps(info, indent=2))
        return 0
    rows = info["rows"]
    print(f"{info['path']}: {info['size_bytes'] / 1e6:.1f} MB; {rows['runs']} runs, {rows['cycles']} cycles, "
          f"{rows['measurements']} measurements ({len(info['tags'])} tags), {rows['events']} events")
    for r in info["runs"]:
        t0, t1 = r["t_s"]
        span = "-" if t0 is None else f"t_s {t0:.0f}..{t1:.0f} s"
        w0, w1 = r["wall_time"]
        gaps = "; ".join(f"cycles {g['first_cycle']}..{g['last_cycle']} ({g['cycles']} rows)" for g in r["gap_events"])
        events = ", ".join(f"{k} {n}" for k, n in r["events"].items()) or "none"
        print(f"run {r['run_id']}: started {_iso(r['started_wall'])}, pid {r['pid']}, {r['io']}"
              f"{' lockstep' if r['lockstep'] else ''}, {r['controller']}; {r['cycles']} cycles "
              f"({r['first_cycle']}..{r['last_cycle']}), {span}, wall {_iso(w0)}..{_iso(w1)}")
        print(f"    missing cycles {r['missing_cycles']}, gap events {len(r['gap_events'])}"
              + (f" ({gaps})" if gaps else "") + f"; unhealthy {r['unhealthy_cycles']}, overruns {r['overruns']}, "
              f"fallback {r['fallback_cycles']}; events: {events}")
    return 0


def _export(args: argparse.Namespace, path: Path) -> int:
    from controller.service.historian import historian_tags, iter_export_cycles, iter_export_events
    from oilpipe.cliutil import check_out_dir

    window: dict[str, Any] = {"wall_from": None, "wall_to": None, "t_from": None, "t_to": None}
    for option, text, end in (("--from", args.t_from, "from"), ("--to", args.t_to, "to")):
        if text is not None:
            clock, value = parse_time(text, option)
            window[f"{'wall' if clock == 'wall' else 't'}_{end}"] = value
    tags = None
    if args.tags is not None:
        tags = [t.strip() for t in args.tags.split(",") if t.strip()]
        known = historian_tags(path)
        if unknown := [t for t in tags if t not in known]:
            raise ConfigError(f"--tags: {', '.join(unknown)} not in {path}; its tags: {', '.join(known)}")
    if args.format == "parquet":
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            raise ConfigError(f"--format parquet needs pyarrow: {PARQUET_HINT}") from None
        if args.out is None:
            raise ConfigError("--format parquet needs --out FILE (binary output)")
    out = Path(args.out) if args.out else None
    if out is not None:
        check_out_dir(out.parent if str(out.parent) else Path("."), "--out")
    rows = (iter_export_events(path, run_id=args.run, **window) if args.events
            else iter_export_cycles(path, tags, run_id=args.run, **window))
    n = _write_parquet(rows, out) if args.format == "parquet" and out is not None else _write_csv(rows, out)
    if out is not None:
        print(f"historian export: {n} {'events' if args.events else 'cycles'} to {out}", file=sys.stderr)
    return 0


def _write_csv(rows, out: Path | None) -> int:
    fh = open(out, "w", newline="") if out is not None else sys.stdout  # noqa: SIM115
    n = 0
    try:
        writer = None
        for row in rows:
            if writer is None:
                writer = csv.DictWriter(fh, fieldnames=list(row))
                writer.writeheader()
            writer.writerow({k: "" if v is None else v for k, v in row.items()})
            n += 1
    finally:
        if out is not None:
            fh.close()
    return n


TEXT_COLUMNS = {"mode", "fallback_kind", "status", "qp_status", "link", "kind", "source", "message", "user", "data"}
INT_COLUMNS = {"run_id", "cycle", "id", "cycle_id", "run_1", "run_2", "wrote", "heartbeat", "healthy", "overrun"}


def _arrow_type(pa, name: str):
    if name in TEXT_COLUMNS or name.endswith(("_quality", "_verdict")):
        return pa.string()
    if name in INT_COLUMNS:
        return pa.int64()
    return pa.float64()


def _write_parquet(rows, out: Path, batch: int = 5000) -> int:
    """Parquet in row groups of ``batch`` rows, typed from the historian's schema (REAL, INTEGER, TEXT)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    writer = None
    schema = None
    buf: list[dict] = []
    n = 0

    def flush() -> None:
        nonlocal writer, schema
        if not buf:
            return
        if schema is None:
            schema = pa.schema([(k, _arrow_type(pa, k)) for k in buf[0]])
            writer = pq.ParquetWriter(out, schema)
        writer.write_table(pa.Table.from_pylist(buf, schema=schema))
        buf.clear()

    try:
        for row in rows:
            buf.append(row)
            n += 1
            if len(buf) >= batch:
                flush()
        flush()
        if writer is None:  # nothing in the window: an empty file with no columns
            pq.write_table(pa.table({}), out)
    finally:
        if writer is not None:
            writer.close()
    return n


def run(args: argparse.Namespace) -> int:
    path = Path(args.historian) if args.historian else _default_historian()
    _open_check(path)
    if args.historian_command == "info":
        return _info(path, args.json)
    return _export(args, path)
