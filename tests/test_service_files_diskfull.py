"""A full disk under the historian and the warm-restart state, on a real (small) tmpfs.

The controller runs in lockstep against the real plant; the test fills the
file system with a filler file until the historian cannot write, keeps it
full, then deletes the filler. Control never stops; while full there is an
alarm (event, log, the dispatch server's HistorianFault), the metrics say so
and ``/readyz`` answers 503 naming the historian; afterwards the backlog is
written and every cycle is either in the historian or inside a recorded gap.

Needs root to mount (the tests run as root here); otherwise skipped.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import json
import os
import signal
import subprocess
import sys
import threading

import pytest
from asyncua import Client, ua
from test_service_support import (
    ROOT,
    free_port,
    http_get,
    metric,
    read_plant,
    service_toml,
    wait_until,
    write_scenario,
)

from controller.service.dispatch.config import NAMESPACE_URI
from controller.service.dispatch.security import ensure_server_certificate
from controller.service.historian import read_cycles, read_events

BACKLOG_ROWS = 40


@contextlib.contextmanager
def tmpfs(path, size: str, read_only: bool = False):
    """A tmpfs of ``size`` mounted on ``path`` for the block; skips the test when it cannot be mounted."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    path.mkdir(parents=True, exist_ok=True)
    opts = f"size={size}" + (",ro" if read_only else "")
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {res.stderr.strip() or res.returncode}")
    try:
        yield path
    finally:
        if subprocess.run(["umount", str(path)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(path)], capture_output=True)


def fill(path) -> None:
    """Append to the filler until the file system refuses (ENOSPC)."""
    chunk = b"\0" * 65536
    with open(path, "ab", buffering=0) as fh:
        while True:
            try:
                fh.write(chunk)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC, exc
                break
    # The last pages: a smaller write may still fit.
    with open(path, "ab", buffering=0) as fh:
        for size in (4096, 512, 1):
            while True:
                try:
                    fh.write(b"\0" * size)
                except OSError:
                    break


def metrics(port: int) -> str:
    code, text = http_get(port, "/metrics")
    assert code == 200
    return text


async def read_alarm(endpoint: str, name: str) -> tuple[bool, str]:
    client = Client(endpoint, timeout=5)
    async with client:
        ns = await client.get_namespace_index(NAMESPACE_URI)
        cond = client.get_node(ua.NodeId(f"Pipeline.Alarms.{name}", ns))  # an AlarmConditionType instance
        active = await (await cond.get_child(["0:ActiveState", "0:Id"])).read_value()
        message = await (await cond.get_child("0:Message")).read_value()
        return active, message.Text if isinstance(message, ua.LocalizedText) else message


class HistorianFaultEvents:
    """The HistorianFault condition's events, on a subscription of its own thread for the test's span.

    The condition's Message is that of its last event, and the historian may fail for a cycle or a few
    only, so polling the Message can miss the event that named it on a loaded machine; a subscription
    receives every event.
    """

    def __init__(self, endpoint: str):
        self.events: list[tuple[bool, str]] = []
        self.error: BaseException | None = None
        self._ready, self._stop = threading.Event(), threading.Event()
        self._thread = threading.Thread(target=self._main, args=(endpoint,), daemon=True)

    def event_notification(self, event) -> None:
        if getattr(event, "ConditionName", None) == "HistorianFault":
            self.events.append((bool(getattr(event, "ActiveState/Id")), event.Message.Text))

    def _main(self, endpoint: str) -> None:
        try:
            asyncio.run(self._run(endpoint))
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            self.error = exc
            self._ready.set()

    async def _run(self, endpoint: str) -> None:
        async with Client(endpoint, timeout=10) as client:
            sub = await client.create_subscription(50, self)
            await sub.subscribe_events(client.nodes.server, ua.ObjectIds.OffNormalAlarmType)
            self._ready.set()
            await asyncio.to_thread(self._stop.wait)  # the subscription lives until the test leaves the block

    def __enter__(self):
        self._thread.start()
        assert self._ready.wait(60), "no event subscription within 60 s"
        if self.error is not None:
            raise AssertionError(f"event subscription failed: {self.error!r}")
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(30)


def dispatch_toml(tmp, endpoint: str):
    pki = tmp / "pki"
    ensure_server_certificate(pki / "trusted" / "client.der", tmp / "client_key.pem", "urn:test:client", "127.0.0.1")
    path = tmp / "dispatch.toml"
    path.write_text(
        f'endpoint = "{endpoint}"\n[security]\nallow_none_endpoint = true\nanonymous_viewer = true\n'
        f'certificate = "{pki / "cert.der"}"\nprivate_key = "{pki / "key.pem"}"\ntrusted_dir = "{pki / "trusted"}"\n'
        f'crl_dir = "{pki / "crl"}"\nrejected_dir = "{pki / "rejected"}"\nusers_file = "{pki / "users.toml"}"\n'
        f'[history]\ndatabase = "{tmp / "dispatch_history.sqlite"}"\n'
    )
    return path


def test_full_disk_never_stops_control_and_loses_rows_only_inside_a_gap(procs, tmp_path):
    with tmpfs(tmp_path / "mnt", "8m") as mnt:
        plant = procs.plant(write_scenario(tmp_path / "long.toml", "long", 86400.0))
        endpoint = f"opc.tcp://127.0.0.1:{free_port()}/oilpipe/controller"
        cfg = service_toml(tmp_path / "service.toml", mnt, plant.modbus_port)  # historian and state on the tmpfs
        cfg.write_text(cfg.read_text().replace("[historian]\n", f"[historian]\nbacklog_rows = {BACKLOG_ROWS}\n")
                       + f'\n[dispatch]\nenabled = true\nconfig = "{dispatch_toml(tmp_path, endpoint)}"\n')
        ctl = procs.controller(cfg, "--controller", "pid")
        port = ctl.info["metrics"]["port"]
        db = mnt / "historian.sqlite"
        wait_until(lambda: metric(metrics(port), "oilpipe_controller_historian_rows_total") >= 30, 60, 0.1,
                   "30 cycles recorded")
        assert http_get(port, "/readyz")[0] == 200
        assert asyncio.run(read_alarm(endpoint, "HistorianFault"))[0] is False

        # Fill the file system and keep it full (SQLite may free pages of its own when it closes).
        filler = mnt / "filler"

        def full(predicate):
            """Top the filler up, then ``predicate(metrics page)``; the page when it holds."""
            def check():
                fill(filler)
                text = metrics(port)
                return text if predicate(text) else None
            return check

        with HistorianFaultEvents(endpoint) as alarms:
            text = wait_until(full(lambda t: metric(t, "oilpipe_controller_historian_ok") == 0.0), 60, 0.05,
                              "the historian failing on the full disk")
            cycles_at_fault = metric(text, "oilpipe_controller_cycles_total")
            # The operators' alarm names the historian (with the state save, when that failed first): an
            # event of the HistorianFault condition, also when the historian failed for a cycle only.
            try:
                wait_until(full(lambda _: any(active and "historian cannot write" in message
                                              for active, message in alarms.events)), 60, 0.1,
                           "a HistorianFault event naming the historian")
            except AssertionError as exc:
                raise AssertionError(f"{exc}; events: {alarms.events[-5:]}") from None
        # Control goes on: cycles keep coming, the plant keeps being stepped, the backlog overflows.
        text = wait_until(full(lambda t: metric(t, "oilpipe_controller_historian_dropped_rows_total") >= 30
                               and metric(t, "oilpipe_controller_cycles_total") >= cycles_at_fault + 100
                               and metric(t, "oilpipe_controller_state_ok") == 0.0), 120, 0.05,
                          "100 cycles on the full disk")
        assert metric(text, "oilpipe_controller_historian_ok") == 0.0
        assert metric(text, "oilpipe_controller_historian_backlog_rows") == BACKLOG_ROWS
        assert metric(text, "oilpipe_controller_historian_write_errors_total") >= 1
        assert metric(text, "oilpipe_controller_state_save_errors_total") >= 1
        assert metric(text, "oilpipe_controller_healthy") == 1.0  # the cycles themselves are healthy
        assert asyncio.run(read_alarm(endpoint, "HistorianFault"))[0] is True  # the state save fails still
        code, body = http_get(port, "/readyz")
        assert code == 503
        ready = json.loads(body)
        assert ready["ready"] is False and "historian" in ready["degraded"] and ready["link_up"] is True
        assert http_get(port, "/healthz")[0] == 200  # alive and controlling
        assert ctl.alive
        alarm_logs = [json.loads(line) for line in ctl.stderr().splitlines()
                      if line.startswith("{") and '"alarm": "historian"' in line]
        assert alarm_logs and alarm_logs[0]["level"] == "WARNING"
        assert "historian cannot write" in alarm_logs[0]["msg"]

        # Free the space: the backlog is written, the alarm clears, ready again.
        filler.unlink()
        text = wait_until(lambda: (lambda t: t if metric(t, "oilpipe_controller_historian_ok") == 1.0
                                   and metric(t, "oilpipe_controller_historian_backlog_rows") == 0
                                   and metric(t, "oilpipe_controller_state_ok") == 1.0 else None)(metrics(port)),
                          60, 0.05, "the historian writing again")
        dropped = metric(text, "oilpipe_controller_historian_dropped_rows_total")
        wait_until(lambda: http_get(port, "/readyz")[0] == 200, 30, 0.05, "/readyz 200 again")
        assert json.loads(http_get(port, "/readyz")[1])["degraded"] == []
        wait_until(lambda: asyncio.run(read_alarm(endpoint, "HistorianFault"))[0] is False, 30, 0.2,
                   "HistorianFault cleared")
        cycles_free = metric(text, "oilpipe_controller_cycles_total")
        wait_until(lambda: metric(metrics(port), "oilpipe_controller_cycles_total") >= cycles_free + 30, 60, 0.1,
                   "30 cycles after the disk was freed")
        ctl.signal(signal.SIGTERM)
        assert ctl.wait(30) == 0, ctl.stderr()[-3000:]
        stopped = ctl.wait_record("stopped", 5)
        err = ctl.stderr()
        assert "Traceback" not in err

        # Every cycle is in the historian or inside a recorded gap, none in both, none missing.
        n = stopped["cycles"]
        assert read_plant(plant.modbus_port)["step_ack"] == n  # the plant was stepped by every cycle
        rows = read_cycles(db)
        recorded = [r["cycle"] for r in rows]
        assert len(set(recorded)) == len(recorded)
        gaps = read_events(db, "gap")
        assert gaps
        lost: list[int] = []
        for g in gaps:
            d = g["data"]
            span = list(range(d["first_cycle"], d["last_cycle"] + 1))
            assert d["cycles"] == len(span)
            assert [r["t_s"] for r in rows if r["cycle"] == d["first_cycle"] - 1][0] + 2.0 == d["first_t_s"]
            lost += span
        assert sum(g["data"]["cycles"] for g in gaps) == dropped
        assert not set(lost) & set(recorded)
        assert sorted(recorded + lost) == list(range(1, n + 1))
        assert recorded == sorted(recorded)  # flushed in order
        # The alarms and their clearing are in the event log (kept although their cycles' rows were dropped).
        events = read_events(db)
        kinds = {(e["kind"], e["data"].get("alarm")) for e in events}
        assert {("alarm", "historian"), ("alarm_cleared", "historian"), ("alarm", "state"),
                ("alarm_cleared", "state")} <= kinds


def test_unwritable_historian_directory_fails_the_start(tmp_path):
    """A read-only file system: the historian cannot be created; moving aside cannot help: exit 2 either way."""
    with tmpfs(tmp_path / "ro", "1m", read_only=True) as ro:
        for on_bad in ("fail", "move_aside"):
            cfg = service_toml(tmp_path / "service.toml", ro, free_port())
            cfg.write_text(cfg.read_text().replace("[historian]\n", f'[historian]\non_bad_file = "{on_bad}"\n'))
            proc = subprocess.run([sys.executable, "-m", "controller.service.main", "--config", str(cfg)],
                                  cwd=ROOT, capture_output=True, timeout=60)
            err = proc.stderr.decode()
            assert proc.returncode == 2, err
            assert "Traceback" not in err
            lines = err.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith(f"controller: cannot start: historian {ro}/historian.sqlite")
            assert "cannot open or write it" in lines[0]
