"""A network partition between controller and plant, with packet loss before it: no stale frame gets in.

The plant runs in a network namespace of its own, joined to the test's by a
veth pair; nftables in the plant's namespace first drops a share of the
packets (a degrading link), then all of them (the partition), then none (the
link heals). The controller, in the test's namespace, times out, aborts its
connection with a reset and reconnects; the stations' watchdog takes them to
local mode meanwhile. What must hold, on the plant's truth and event logs:

* no true limit broken, no trip;
* the stations return to remote only after the controller's new connection
  has written a fresh heartbeat;
* nothing of the controller's old connection reaches the plant after the
  heal (its reset discarded the queue); a second client that closes
  gracefully during the partition shows what a kernel does otherwise: its
  old write arrives after the heal and the PLC refuses it as stale (a
  separate source address, so the plant's rate-limited event log records
  it on its own).

Needs root, ``ip`` (iproute2) and ``nft`` (nftables; ``.ci/run`` installs it).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import socket
import struct
import subprocess
import sys
import urllib.request
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from test_fault_campaign import _events, _truth_violations
from test_service_support import Proc, service_toml, wait_until, write_scenario

NS = f"oilpipe-part-{os.getpid()}"
VETH_TEST, VETH_PLANT = f"opt{os.getpid() % 100000}", f"opp{os.getpid() % 100000}"
TEST_IP, PLANT_IP, STRAGGLER_IP = "10.213.7.1", "10.213.7.2", "10.213.7.3"
"""A /29 between the namespaces: the controller at .1, the plant at .2, a second client at .3."""
PORT = 5020

pytestmark = pytest.mark.skipif(
    os.geteuid() != 0 or not shutil.which("ip") or not shutil.which("nft"),
    reason="needs root, ip and nft: apt-get install -y iproute2 nftables (as root)",
)


def sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True, timeout=30)


def in_ns(*args: str) -> None:
    sh("ip", "netns", "exec", NS, *args)


def nft(rules: str) -> None:
    subprocess.run(["ip", "netns", "exec", NS, "nft", "-f", "-"], input=rules.encode(), check=True,
                   capture_output=True, timeout=30)


def loss(percent: int) -> None:
    nft(f"flush table inet partition\n"
        f"add rule inet partition in iifname {VETH_PLANT} numgen random mod 100 < {percent} drop\n"
        f"add rule inet partition out oifname {VETH_PLANT} numgen random mod 100 < {percent} drop\n")


def partition() -> None:
    nft(f"flush table inet partition\nadd rule inet partition in iifname {VETH_PLANT} drop\n"
        f"add rule inet partition out oifname {VETH_PLANT} drop\n")


def heal() -> None:
    nft("flush table inet partition\n")


def _remove_stale_namespaces() -> None:
    """Namespaces of a run that was killed (its pid gone): their veth pair holds the same addresses, and
    the next run's controller could not reach its plant (found after a loaded series was stopped)."""
    listing = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    for line in listing.splitlines():
        name = line.split()[0] if line.split() else ""
        pid = name.rsplit("-", 1)[-1]
        if name.startswith("oilpipe-part-") and name != NS and pid.isdigit() and not os.path.exists(f"/proc/{pid}"):
            subprocess.run(["ip", "netns", "del", name], capture_output=True)


@pytest.fixture
def netns():
    _remove_stale_namespaces()
    subprocess.run(["ip", "netns", "del", NS], capture_output=True)
    sh("ip", "netns", "add", NS)
    try:
        sh("ip", "link", "add", VETH_TEST, "type", "veth", "peer", "name", VETH_PLANT)
        sh("ip", "link", "set", VETH_PLANT, "netns", NS)
        sh("ip", "addr", "add", f"{TEST_IP}/29", "dev", VETH_TEST)
        sh("ip", "addr", "add", f"{STRAGGLER_IP}/29", "dev", VETH_TEST)
        sh("ip", "link", "set", VETH_TEST, "up")
        in_ns("ip", "addr", "add", f"{PLANT_IP}/29", "dev", VETH_PLANT)
        in_ns("ip", "link", "set", VETH_PLANT, "up")
        in_ns("ip", "link", "set", "lo", "up")
        nft("add table inet partition\n"
            "add chain inet partition in { type filter hook input priority 0 ; policy accept ; }\n"
            "add chain inet partition out { type filter hook output priority 0 ; policy accept ; }\n")
        yield
    finally:
        subprocess.run(["ip", "netns", "del", NS], capture_output=True)
        subprocess.run(["ip", "link", "del", VETH_TEST], capture_output=True)


def _metric(port: int, name: str) -> float:
    """The sum of every sample of one metric of the controller's /metrics page; -inf if the page could not
    be read this time (a loaded run once had a read reset while the service started), so a wait polls on."""
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as resp:
            text = resp.read().decode()
    except OSError:
        return -math.inf
    return sum(float(line.split()[-1]) for line in text.splitlines()
               if line.startswith(name + " ") or line.startswith(name + "{"))


def _stale(log: list[dict], host: str) -> list[dict]:
    """The plant's refusals of a write with an old heartbeat from ``host``."""
    return [e for e in log if e["kind"] == "write_refused" and e["detail"].get("reason") == "stale_heartbeat"
            and (e["peer"] or "").startswith(f"modbus {host}:")]


def _wall(event: dict) -> datetime:
    return datetime.fromisoformat(event["wall_time"].replace("Z", "+00:00"))


def _heartbeat_write(heartbeat: int, transaction: int) -> bytes:
    """A Modbus/TCP frame writing the heartbeat register (FC 16, address 4, one register)."""
    pdu = struct.pack(">BHHBH", 16, 4, 1, 2, heartbeat)
    return struct.pack(">HHHB", transaction, 0, len(pdu) + 1, 1) + pdu


def test_a_partition_lets_no_stale_frame_through_and_control_resumes(netns, tmp_path):
    sc = write_scenario(tmp_path / "steady.toml", "partition", 36000.0)
    truth, events = tmp_path / "truth.jsonl", tmp_path / "plant-events.jsonl"
    plant = Proc(["ip", "netns", "exec", NS, sys.executable, "-m", "plant_sim.process", "--scenario", str(sc),
                  "--host", PLANT_IP, "--port", str(PORT), "--admin-port", "0", "--allow-writer", TEST_IP,
                  "--allow-writer", STRAGGLER_IP,
                  "--time-scale", "2", "--truth-log", str(truth), "--event-log", str(events),
                  "--log-level", "WARNING"], tmp_path / "plant.err")
    cfg = service_toml(tmp_path / "service.toml", tmp_path, PORT, lockstep=False, time_scale=2.0, timeout_s=0.2,
                       retries=0, reconnect_max_s=1.0,
                       budgets="read_budget_s = 0.2\ncompute_budget_s = 0.4\nwrite_budget_s = 0.2\n",
                       extra="")
    cfg.write_text(cfg.read_text().replace("[plant]\n", f'[plant]\nhost = "{PLANT_IP}"\n'))
    ctl = Proc([sys.executable, "-m", "controller.service.main", "--config", str(cfg), "--controller", "mpc"],
               tmp_path / "controller.err")
    mport = ctl.info["metrics"]["port"]
    try:
        cycles = "oilpipe_controller_cycles_total"
        wait_until(lambda: _metric(mport, cycles) >= 20, 60.0, what="20 controller cycles")
        # A second client on an allowed address, connected now, with a write it will send during the
        # partition and then close gracefully: the kernel keeps retransmitting it.
        straggler = socket.create_connection((PLANT_IP, PORT), timeout=5, source_address=(STRAGGLER_IP, 0))
        loss(30)
        wait_until(lambda: _metric(mport, "oilpipe_controller_link_failures_total") >= 1, 120.0,
                   what="a request lost on the lossy link")
        cycles_before = wait_until(lambda: v if (v := _metric(mport, cycles)) > 0 else None, 30.0,
                                   what="the cycle count")
        partition()
        old_heartbeat = 1  # older than anything the controller writes after the heal
        straggler.sendall(_heartbeat_write(old_heartbeat, 4242))
        straggler.close()  # graceful: FIN queued behind the unacknowledged write
        wait_until(lambda: any(e["kind"] == "local_mode" for e in _events(events)), 60.0,
                   what="the stations' watchdog taking them to local mode")
        heal()
        healed_at = datetime.now(UTC)
        wait_until(lambda: any(e["kind"] == "remote_mode" for e in _events(events)), 60.0,
                   what="the stations back in remote")
        # Long enough for the kernel's retransmission backoff (a few seconds to ~25 s) to deliver
        # whatever is still queued: 30 more cycles at 1 s each.
        wait_until(lambda: _metric(mport, cycles) >= cycles_before + 60, 180.0,
                   what="30 s of control after the heal")
        wait_until(lambda: _stale(_events(events), STRAGGLER_IP), 60.0, what="the straggler's stale write refused")
    finally:
        ctl.stop()
        plant.stop()
    log = _events(events)
    assert _truth_violations(truth) == []
    assert not [e for e in log if e["kind"] == "trip"]
    # The stations left local mode only after the controller's new connection took over.
    local = next(i for i, e in enumerate(log) if e["kind"] == "local_mode")
    remote = next(i for i, e in enumerate(log) if e["kind"] == "remote_mode" and i > local)
    takeovers = [i for i, e in enumerate(log) if e["kind"] == "active_controller" and e["peer"]]
    assert any(local < i < remote for i in takeovers), log[local:remote + 1]
    # Stale frames: the straggler's arrived after the heal and was refused. The controller's old
    # connections were reset: nothing of theirs was still queued to arrive after the heal. (While the
    # link was only lossy, a segment already in flight when the controller gave up may still land;
    # the PLC refuses that one for its old heartbeat.)
    assert _stale(log, STRAGGLER_IP)
    late = [e for e in _stale(log, TEST_IP) if _wall(e) > healed_at + timedelta(seconds=1)]
    assert late == [], late
    for proc in (ctl, plant):
        assert "Traceback" not in proc.stderr_path.read_text(errors="replace")
    assert json.loads(truth.read_text().splitlines()[-1])["running"] == [True, True]
    assert Path(tmp_path / "historian.sqlite").exists()
