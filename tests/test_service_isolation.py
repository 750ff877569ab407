"""The cycle isolated from every network surface (issue 13), with real processes on 127.0.0.0/8.

``oilpipe controller`` runs the cycle in its own process and the dispatch OPC UA server and the
telemetry HTTP server in a second one. Under every attack at once (junk floods, a storm of failed
logins with known and made-up names, subscribed sessions, aborted sessions, idle sockets), and with
the dispatch process killed or hung, control goes on.

The timing figures of the issue (jitter p99, sign-in and restart times) depend on the machine's load
and are measured by ``bench/bench_dispatch.py`` (docs/performance-dispatch.md); these tests assert
what does not: the cycle kept cycling and stayed healthy, no station watchdog tripped, the cycle
process's memory did not follow the flood, the operator eventually signs in and writes, the killed
dispatch process eventually comes back. Waiting is polling with generous timeouts.
"""

from __future__ import annotations

import asyncio
import os
import signal
import time

from asyncua import Client, ua
from asyncua.crypto import security_policies
from test_dispatch_harness import CLIENT_URI, PASSWORDS
from test_service_support import (
    ProcessSet,
    attack_report,
    attack_spec,
    dispatch_files,
    free_port,
    http_get,
    metric,
    plant_events,
    read_plant,
    rss_bytes,
    service_toml,
    start_attack,
    wait_until,
    write_scenario,
)

from controller.service.dispatch.config import NAMESPACE_URI
from controller.service.historian import read_cycles, read_events


async def operator_writes(endpoint: str, pki, value: float, deadline_s: float = 120.0) -> int:
    """Sign in as the operator (127.0.0.1) and write the setpoint, retrying until it is accepted;
    the number of attempts it took."""
    attempts = 0
    deadline = time.monotonic() + deadline_s
    while True:
        attempts += 1
        c = Client(endpoint, timeout=10)
        c.application_uri = CLIENT_URI
        try:
            await c.set_security(security_policies.SecurityPolicyBasic256Sha256, str(pki.client_cert),
                                 str(pki.client_key), server_certificate=str(pki.server_cert),
                                 mode=ua.MessageSecurityMode.SignAndEncrypt)
            c.set_user("otto")
            c.set_password(PASSWORDS["otto"])
            await c.connect()
            try:
                ns = await c.get_namespace_index(NAMESPACE_URI)
                await c.get_node(ua.NodeId("Pipeline.FlowSetpoint", ns)).write_value(
                    ua.Variant(value, ua.VariantType.Double))
                return attempts
            finally:
                await c.disconnect()
        except (OSError, TimeoutError, ua.UaError, ConnectionError):
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.3)


def start_service(procs: ProcessSet, tmp, time_scale: float, extra: str = "", budgets: str = ""):
    events = tmp / "plant-events.jsonl"
    plant = procs.plant(write_scenario(tmp / "steady.toml", "steady", 86400.0), lockstep=False,
                        time_scale=time_scale, event_log=events)
    endpoint = f"opc.tcp://127.0.0.1:{free_port()}/oilpipe/controller"
    dispatch, pki = dispatch_files(tmp, endpoint)
    f = 1.0 / time_scale
    cfg = service_toml(tmp / "service.toml", tmp, plant.modbus_port, lockstep=False, time_scale=time_scale,
                       timeout_s=0.25 * f, retries=1, reconnect_max_s=0.8,  # the shipped link settings
                       budgets=budgets or f"read_budget_s = {0.3 * f:g}\ncompute_budget_s = {0.4 * f:g}\n"
                                          f"write_budget_s = {0.3 * f:g}\n")
    cfg.write_text(cfg.read_text() + f'\n[dispatch]\nenabled = true\nconfig = "{dispatch}"\n{extra}\n')
    ctl = procs.controller(cfg, "--controller", "pid")
    db = tmp / "historian.sqlite"
    wait_until(lambda: [e for e in read_events(db, "dispatch") if e["data"].get("dispatch") == "up"], 90, 0.2,
               "the dispatch server up")
    # The plant ran on its own before the controller came: its watchdog had the stations in local mode.
    wait_until(lambda: not (s := read_plant(plant.modbus_port))["nps1_local_mode"] and not s["nps2_local_mode"],
               90, 0.2, "the stations back in remote")
    return plant, ctl, db, endpoint, pki, events


def test_every_attack_at_once_leaves_the_cycle_alone(procs, tmp_path):
    plant, ctl, db, endpoint, pki, events = start_service(procs, tmp_path, time_scale=1.0)
    pid = ctl.popen.pid
    local_before = len(plant_events(events, "local_mode"))
    rss_before = rss_bytes(pid)
    n_before = len(read_cycles(db))
    attack = start_attack(attack_spec(endpoint, pki), tmp_path / "attack.err")
    try:
        # The legitimate operator, from its own address, during the attack.
        attempts = asyncio.run(operator_writes(endpoint, pki, 0.56))
    finally:
        report = attack_report(attack, 600)
    rows = read_cycles(db)[n_before:]
    rss_after = rss_bytes(pid)

    # The attack happened as specified.
    assert report["junk_bytes"] >= 4 * (100 << 20), report
    assert report["login_attempts"] == 300 and report["logins_accepted"] == 0, report
    assert report["subscribed"] == 30 and report["notifications"] > 0, report
    assert report["aborted"] == 200 and report["idle_opened"] >= 50, report
    # The cycle kept cycling through it, every cycle healthy (heartbeat written), in the same process.
    assert ctl.alive and len(rows) >= 3
    assert all(r["healthy"] == 1 and r["link"] == "up" for r in rows)
    assert [r["cycle"] for r in rows] == list(range(rows[0]["cycle"], rows[0]["cycle"] + len(rows)))
    # No station watchdog took a station: no local mode during the attack, none now.
    assert len(plant_events(events, "local_mode")) == local_before
    state = read_plant(plant.modbus_port)
    assert not state["nps1_local_mode"] and not state["nps2_local_mode"]
    # Its memory did not follow a flood of more than 400 MB (it never saw a byte of it).
    assert rss_after - rss_before < 20 << 20, (rss_before, rss_after)
    # The operator's write went through (eventually) and is in the historian with the operator.
    assert attempts >= 1
    writes = wait_until(lambda: [e for e in read_events(db, "operator_write") if e["user"] == "otto"
                                 and e["data"].get("action") == "setpoint" and e["data"].get("accepted")], 30,
                        0.2, "the operator's setpoint in the historian")
    assert writes[-1]["data"]["value"] == "0.56"
    # The dispatch process counted what it refused.
    _, text = http_get(ctl.info["metrics"]["port"], "/metrics")
    assert metric(text, 'oilpipe_dispatch_connections_refused_total{reason="junk"}') >= 1
    # Every refused sign-in counted by its outcome. Which outcome depends on the machine's load: a hash pool
    # that keeps up counts "failed" until the address locks out; a loaded one refuses "busy", which is no
    # failure of the password and locks nothing (the lockouts themselves: tests/test_dispatch_limits.py).
    logins = {line.split('"')[1]: float(line.split()[1]) for line in text.splitlines()
              if line.startswith('oilpipe_dispatch_logins_total{outcome="')}
    assert set(logins) <= {"ok", "failed", "user_locked", "address_locked", "busy"}, logins
    assert sum(v for k, v in logins.items() if k != "ok") >= 1, logins
    ctl.signal(signal.SIGTERM)
    assert ctl.wait(30) == 0


def test_dispatch_process_killed_or_hung_control_goes_on(procs, tmp_path):
    plant, ctl, db, endpoint, pki, events = start_service(procs, tmp_path, time_scale=1.0,
                                                          extra="hang_timeout_s = 3.0\nrestart_min_s = 0.5")
    port = ctl.info["metrics"]["port"]
    first = ctl.info["dispatch_pid"]
    local_before = len(plant_events(events, "local_mode"))

    def ups() -> list[dict]:
        return [e for e in read_events(db, "dispatch") if e["data"].get("dispatch") == "up"]

    assert ups()[-1]["data"]["dispatch_pid"] == first
    n0 = len(read_cycles(db))
    os.kill(first, signal.SIGKILL)
    # Control goes on; an alarm says why; a new dispatch process comes back on the same ports.
    back = wait_until(lambda: [e for e in ups() if e["data"]["dispatch_pid"] != first], 120, 0.2,
                      "the dispatch process back after SIGKILL")
    second = back[-1]["data"]["dispatch_pid"]
    alarms = [e for e in read_events(db) if e["data"].get("alarm") == "dispatch"]
    assert alarms[0]["kind"] == "alarm" and "killed by signal 9" in alarms[0]["message"]
    wait_until(lambda: any(e["kind"] == "alarm_cleared" and e["data"].get("alarm") == "dispatch"
                           for e in read_events(db)), 60, 0.2, "the dispatch alarm cleared")
    asyncio.run(operator_writes(endpoint, pki, 0.57))
    code, text = http_get(port, "/metrics")
    assert code == 200 and metric(text, "oilpipe_dispatch_restarts_total") >= 1

    # Hung (SIGSTOP): killed after hang_timeout_s and started again.
    os.kill(second, signal.SIGSTOP)
    third = wait_until(lambda: [e for e in ups() if e["data"]["dispatch_pid"] not in (first, second)], 120, 0.2,
                       "the dispatch process back after a hang")[-1]["data"]["dispatch_pid"]
    assert any("hung" in e["message"] for e in read_events(db, "alarm") if e["data"].get("alarm") == "dispatch")
    asyncio.run(operator_writes(endpoint, pki, 0.58))

    rows = read_cycles(db)[n0:]
    assert ctl.alive and all(r["healthy"] == 1 for r in rows)
    assert [r["cycle"] for r in rows] == list(range(rows[0]["cycle"], rows[0]["cycle"] + len(rows)))
    assert len(plant_events(events, "local_mode")) == local_before  # the stations never noticed
    assert third != second
    ctl.signal(signal.SIGTERM)
    assert ctl.wait(30) == 0
    # Both processes stopped cleanly: the last dispatch process is gone too.
    wait_until(lambda: not os.path.exists(f"/proc/{third}") or "Z" in open(f"/proc/{third}/stat").read().split()[2],
               30, 0.1, "the dispatch process gone")
