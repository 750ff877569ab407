"""Helpers of the controller-service tests: real plant and controller processes on loopback.

No tests here; the ``test_service_*`` modules import :class:`ProcessSet`.
Every process is started with ``sys.executable -m ...``, its stdout read
for the JSON ``ready`` record, its stderr kept in a file under the test's
``tmp_path``; :meth:`ProcessSet.close` terminates (then kills) all of them.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Mapping
from pathlib import Path

from pymodbus.client import ModbusTcpClient

from oilline.tagcodec import TagCodec
from oilline.tags import load_tag_table
from plant_sim.admin import admin_request

ROOT = Path(__file__).resolve().parents[1]
CODEC = TagCodec(load_tag_table())


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(predicate, timeout_s: float, interval_s: float = 0.05, what: str = "condition"):
    """Poll ``predicate`` until it returns a truthy value; that value. AssertionError on timeout."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(interval_s)


def write_scenario(path: Path, name: str, duration_s: float, body: str = "", start_from_rest: bool = False,
                   viscosity: str = "[{ t_s = 0.0, m2_s = 4.0e-6 }]", seed: int = 1) -> Path:
    path.write_text(
        f'name = "{name}"\nduration_s = {duration_s}\ncycle_s = 2.0\nstartup_s = 1800.0\n'
        f"start_from_rest = {'true' if start_from_rest else 'false'}\n"
        f"setpoint = [{{ t_s = 0.0, flow_m3_s = 0.55 }}]\nviscosity = {viscosity}\n"
        f"\n[noise]\nflow_sigma_m3_s = 0.005\npressure_sigma_bar = 0.02\nseed = {seed}\n\n{body}\n"
    )
    return path


def service_toml(path: Path, tmp: Path, port: int, lockstep: bool = True, extra: str = "", io: str = "modbus",
                 opcua_endpoint: str | None = None, time_scale: float = 1.0, reconnect_max_s: float = 1.0,
                 timeout_s: float = 0.5, retries: int = 1, budgets: str = "",
                 tls: Mapping[str, object] | None = None) -> Path:
    """A service config for one test; ``tls`` (``cert``, ``key``, ``ca``, optional ``server_name``) is ``[plant] tls``."""
    endpoint = f'opcua_endpoint = "{opcua_endpoint}"\n' if opcua_endpoint else ""
    if tls:
        endpoint += "tls = { " + ", ".join(f"{k} = {json.dumps(str(v))}" for k, v in tls.items()) + " }\n"
    path.write_text(
        f'io = "{io}"\n[plant]\nport = {port}\n{endpoint}reconnect_min_s = 0.2\nreconnect_max_s = {reconnect_max_s}\n'
        f"timeout_s = {timeout_s}\nretries = {retries}\n"
        f"[cycle]\nlockstep = {'true' if lockstep else 'false'}\ntime_scale = {time_scale}\n{budgets}\n"
        f'[historian]\npath = "{tmp / "historian.sqlite"}"\n'
        f'[state]\npath = "{tmp / "state.json"}"\n'
        f'[telemetry]\nport = 0\nlog_format = "json"\n{extra}\n'
    )
    return path


class Proc:
    """A child process whose stdout lines are collected by a reader thread."""

    def __init__(self, args: list[str], stderr_path: Path, ready_timeout_s: float = 30.0):
        self.args = args
        self.stderr_path = stderr_path
        self._err = open(stderr_path, "wb")
        self.popen = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=self._err,
                                      env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.lines: queue.Queue[str] = queue.Queue()
        self.records: list[dict] = []
        threading.Thread(target=self._read, daemon=True).start()
        self.info = self.wait_record("ready", ready_timeout_s)

    def _read(self) -> None:
        assert self.popen.stdout is not None
        for raw in self.popen.stdout:
            self.lines.put(raw.decode(errors="replace").strip())

    def wait_record(self, event: str, timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        for rec in self.records:
            if rec.get("event") == event:
                return rec
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or (self.popen.poll() is not None and self.lines.empty()):
                raise AssertionError(f"{self.args[2]}: no '{event}' record; stderr:\n{self.stderr()[-3000:]}")
            try:
                line = self.lines.get(timeout=min(left, 0.2))
            except queue.Empty:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            self.records.append(rec)
            if rec.get("event") == event:
                return rec

    def stderr(self) -> str:
        self._err.flush()
        return self.stderr_path.read_text(errors="replace")

    @property
    def alive(self) -> bool:
        return self.popen.poll() is None

    def signal(self, sig: int) -> None:
        self.popen.send_signal(sig)

    def wait(self, timeout_s: float) -> int:
        return self.popen.wait(timeout=timeout_s)

    def stop(self) -> None:
        if self.popen.poll() is None:
            try:
                self.popen.send_signal(signal.SIGCONT)
                self.popen.terminate()
                self.popen.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(timeout=10)
        self._err.close()


class ProcessSet:
    """The processes of one test; :meth:`close` ends every one of them."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.procs: list[Proc] = []

    def plant(self, scenario: Path, lockstep: bool = True, port: int = 0, opcua_endpoint: str | None = None,
              time_scale: float | None = None, name: str = "plant",
              tls: Mapping[str, object] | None = None, event_log: Path | None = None) -> Proc:
        """The plant process; ``tls`` (``cert``, ``key``, ``ca``, optional ``allowed_clients``,
        ``allowed_roles`` lists) turns on Modbus/TCP Security (``--tls-*``)."""
        args = [sys.executable, "-m", "plant_sim.process", "--scenario", str(scenario), "--port", str(port),
                "--admin-port", "0", "--log-level", "WARNING"]
        for key, value in (tls or {}).items():
            option = "--tls-" + {"allowed_clients": "allowed-client", "allowed_roles": "allowed-role"}.get(key, key)
            for v in [value] if isinstance(value, str | Path) else value:  # type: ignore[union-attr]
                args += [option, str(v)]
        if lockstep:
            args.append("--lockstep")
        if opcua_endpoint:
            args += ["--opcua", "--opcua-endpoint", opcua_endpoint]
        if time_scale is not None:
            args += ["--time-scale", str(time_scale)]
        if event_log is not None:
            args += ["--event-log", str(event_log)]
        p = Proc(args, self.tmp / f"{name}-{len(self.procs)}.err")
        p.modbus_port = p.info["modbus"]["port"]
        p.admin_port = p.info["admin"]["port"]
        self.procs.append(p)
        return p

    def controller(self, config: Path, *extra: str, name: str = "controller") -> Proc:
        args = [sys.executable, "-m", "controller.service.main", "--config", str(config), *extra]
        p = Proc(args, self.tmp / f"{name}-{len(self.procs)}.err")
        self.procs.append(p)
        return p

    def close(self) -> None:
        for p in reversed(self.procs):
            p.stop()


def admin(plant: Proc, **payload) -> dict:
    answer = admin_request(payload, "127.0.0.1", plant.admin_port)
    assert answer["ok"], answer
    return answer


def read_plant(port: int) -> dict:
    """The plant's input registers and commands, decoded, read by the test itself (pymodbus sync client)."""
    client = ModbusTcpClient("127.0.0.1", port=port, timeout=1.0, retries=0)
    try:
        assert client.connect(), f"cannot connect to the plant on port {port}"
        start, count = CODEC.block("input_register")
        rr = client.read_input_registers(start, count=count, device_id=1)
        assert not rr.isError(), rr
        values = {n: r.value for n, r in CODEC.decode_registers("input_register", start, rr.registers).items()}
        hstart, hcount = CODEC.block("holding_register")
        rh = client.read_holding_registers(hstart, count=hcount, device_id=1)
        assert not rh.isError(), rh
        values.update({n: r.value for n, r in CODEC.decode_registers("holding_register", hstart, rh.registers).items()})
        for st in ("nps1", "nps2"):
            values.update({f"{st}_{k}": v for k, v in CODEC.word_bits(f"{st}_status_word", values[f"{st}_status_word"]).items()})
        return values
    finally:
        client.close()


def http_get(port: int, path: str) -> tuple[int, str]:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=5) as resp:
            return resp.status, resp.read().decode()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read().decode()


def metric(text: str, name: str) -> float:
    """One sample of a Prometheus text page (first line starting with ``name`` followed by a space)."""
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    raise AssertionError(f"metric {name} not found")


def dispatch_files(tmp: Path, endpoint: str, extra: str = ""):
    """A dispatch config for a real service (users vera/otto/erik, a trusted client certificate); the pki."""
    from test_dispatch_harness import make_pki, write_test_users

    pki = make_pki(tmp / "pki")
    write_test_users(tmp / "pki" / "users.toml")
    p = tmp / "pki"
    path = tmp / "dispatch.toml"
    path.write_text(
        f'endpoint = "{endpoint}"\n[security]\n'
        f'certificate = "{p / "server_cert.der"}"\nprivate_key = "{p / "server_key.pem"}"\n'
        f'trusted_dir = "{p / "trusted"}"\ncrl_dir = "{p / "crl"}"\nrejected_dir = "{p / "rejected"}"\n'
        f'users_file = "{p / "users.toml"}"\n[history]\ndatabase = "{tmp / "dispatch_history.sqlite"}"\n{extra}')
    return path, pki


def rss_bytes(pid: int) -> int:
    """Resident memory of a process (VmRSS). [bytes]"""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError(f"no VmRSS for {pid}")


def plant_events(path: Path, kind: str | None = None) -> list[dict]:
    if not path.exists():
        return []
    out = [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()]
    return [e for e in out if kind is None or e.get("kind") == kind]


# ---------------------------------------------------------------- the attack on the dispatch process
# ``python tests/test_service_support.py attack SPEC`` runs every attack of issue 13 at once against a
# dispatch server, from many addresses of 127.0.0.0/8 (this machine only), bounded in count and time,
# and prints one JSON report. Run in its own process, at a lower priority (its CPU stands for the
# attackers' own machines), by tests/test_service_isolation.py and bench/bench_dispatch.py.

ATTACK = Path(__file__).resolve()


def attack_spec(url: str, pki, *, junk_connections: int = 4, junk_mib: int = 100, logins: int = 300,
                login_s: float = 20.0, subscribers: int = 30, aborted: int = 200, idle: int = 50,
                viewer: tuple[str, str] = ("vera", "viewer-password-1")) -> dict:
    return {"url": url, "cert": str(pki.client_cert), "key": str(pki.client_key),
            "server_cert": str(pki.server_cert), "junk_connections": junk_connections, "junk_mib": junk_mib,
            "logins": logins, "login_s": login_s, "subscribers": subscribers, "aborted": aborted, "idle": idle,
            "viewer": list(viewer)}


def start_attack(spec: dict, stderr_path: Path, nice: int = 10) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(ATTACK), "attack", json.dumps(spec)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=open(stderr_path, "wb"),
                            preexec_fn=lambda: os.nice(nice), env=dict(os.environ, PYTHONUNBUFFERED="1"))


def attack_report(proc: subprocess.Popen, timeout_s: float) -> dict:
    out, _ = proc.communicate(timeout=timeout_s)
    lines = [ln for ln in out.decode(errors="replace").splitlines() if ln.startswith("{")]
    assert lines, "the attack printed no report"
    return json.loads(lines[-1])


def _attack_main(spec: dict) -> dict:
    import asyncio
    import contextlib
    from urllib.parse import urlparse

    from asyncua import Client, ua
    from asyncua.crypto import security_policies

    u = urlparse(spec["url"])
    host, port = u.hostname, u.port
    report: dict = {"junk_bytes": 0, "junk_connections": 0, "login_attempts": 0, "logins_refused": 0,
                    "logins_accepted": 0, "subscribed": 0, "notifications": 0, "aborted": 0, "idle_opened": 0,
                    "idle_closed_by_server": 0, "errors": {}}
    stop = threading.Event()

    def err(kind: str) -> None:
        report["errors"][kind] = report["errors"].get(kind, 0) + 1

    def junk(k: int) -> None:
        block = os.urandom(1 << 20)
        sent = 0
        while sent < spec["junk_mib"] << 20 and not stop.is_set():
            s = socket.socket()
            try:
                s.bind((f"127.0.6.{k + 1}", 0))
                s.settimeout(10)
                s.connect((host, port))
                report["junk_connections"] += 1
                while sent < spec["junk_mib"] << 20:
                    s.sendall(block)
                    sent += len(block)
            except OSError:
                pass
            finally:
                s.close()
        report["junk_bytes"] += sent

    def idle_sockets() -> None:
        socks: list[socket.socket] = []
        while not stop.is_set():
            while len(socks) < spec["idle"]:
                s = socket.socket()
                try:
                    s.bind((f"127.0.10.{len(socks) % 4 + 1}", 0))
                    s.settimeout(5)
                    s.connect((host, port))
                    s.setblocking(False)
                    socks.append(s)
                    report["idle_opened"] += 1
                except OSError:
                    s.close()
                    break
            for s in list(socks):
                try:
                    if s.recv(1) == b"":
                        raise ConnectionResetError
                except BlockingIOError:
                    continue
                except OSError:
                    report["idle_closed_by_server"] += 1
                    socks.remove(s)
                    s.close()
            time.sleep(0.05)
        for s in socks:
            s.close()

    def client(source: str, timeout: float = 20.0) -> Client:
        from test_dispatch_harness import bind_source

        c = Client(spec["url"], timeout=timeout)
        c.application_uri = "urn:oilpipe:test:client"
        return bind_source(c, source)

    async def secure(c: Client) -> None:
        await c.set_security(security_policies.SecurityPolicyBasic256Sha256, spec["cert"], spec["key"],
                             server_certificate=spec["server_cert"], mode=ua.MessageSecurityMode.SignAndEncrypt)

    async def logins() -> None:
        names = ["erik", "admin", "operator", "root", None]  # None: a made-up name each time
        gate = asyncio.Semaphore(16)
        period = spec["login_s"] / max(spec["logins"], 1)

        async def one(i: int) -> None:
            async with gate:
                name = names[i % len(names)] or f"ghost{i}"
                c = client(f"127.0.7.{i % 8 + 1}")
                await secure(c)
                c.set_user(name)
                c.set_password(f"wrong-password-{i}")
                report["login_attempts"] += 1
                try:
                    await c.connect()
                    report["logins_accepted"] += 1
                    await c.disconnect()
                except Exception:
                    report["logins_refused"] += 1
                    with contextlib.suppress(Exception):
                        c.disconnect_socket()

        tasks = []
        t0 = time.monotonic()
        for i in range(spec["logins"]):
            await asyncio.sleep(max(0.0, t0 + i * period - time.monotonic()))
            tasks.append(asyncio.create_task(one(i)))
        await asyncio.gather(*tasks, return_exceptions=True)

    class Counter:
        def datachange_notification(self, node, val, data):
            report["notifications"] += 1

        def event_notification(self, event):
            report["notifications"] += 1

    async def subscribers(held: list) -> None:
        user, pw = spec["viewer"]

        async def one(i: int) -> None:
            # The whole sign-in and subscription again on any failure: under the flood (and a loaded
            # machine) a request may time out after the connect, and a subscriber is one once subscribed.
            for _attempt in range(20):
                c = client(f"127.0.8.{i % 3 + 1}", timeout=30)
                await secure(c)
                c.set_user(user)
                c.set_password(pw)
                try:
                    await c.connect()
                except Exception:
                    err("subscriber_connect")
                    await asyncio.sleep(0.5)
                    continue
                try:
                    ns = await c.get_namespace_index("urn:oilpipe:controller")
                    sub = await c.create_subscription(1000, Counter())
                    nodes = [c.get_node(ua.NodeId(f"Pipeline.{p}", ns)) for p in (
                        "Flow", "CycleCount", "ControllerTime", "LastCycleMs", "FlowSetpoint", "ControlState",
                        "Stations.NPS1.SpeedCommand", "Stations.NPS2.SpeedCommand",
                        "Stations.NPS1.DischargePressure", "Stations.NPS2.DischargePressure",
                        "Stations.NPS1.SuctionPressure", "Stations.NPS2.SuctionPressure")]
                    await sub.subscribe_data_change(nodes)
                    await sub.subscribe_events(c.nodes.server)
                except Exception:
                    err("subscriber_subscribe")
                    with contextlib.suppress(Exception):
                        await c.disconnect()
                    await asyncio.sleep(0.5)
                    continue
                report["subscribed"] += 1
                held.append(c)
                return

        await asyncio.gather(*(one(i) for i in range(spec["subscribers"])), return_exceptions=True)

    async def aborted() -> None:
        user, pw = spec["viewer"]
        gate = asyncio.Semaphore(8)

        async def one(i: int) -> None:
            async with gate:
                c = client(f"127.0.9.{i % 10 + 1}")
                await secure(c)
                try:
                    await c.connect_socket()
                    await c.send_hello()
                    await c.open_secure_channel()
                    await c.create_session()
                    await c.activate_session(username=user, password=pw)
                    if i % 4 == 0:  # a quarter leave a subscription behind
                        await c.uaclient.create_subscription(ua.CreateSubscriptionParameters(
                            RequestedPublishingInterval=1000, RequestedLifetimeCount=10000,
                            RequestedMaxKeepAliveCount=100, PublishingEnabled=True), lambda *a: None)
                except Exception:
                    err("aborted_setup")
                finally:
                    proto = getattr(c.uaclient, "protocol", None)
                    if proto is not None and proto.transport is not None:
                        proto.transport.abort()  # gone without CloseSession or CloseSecureChannel
                    report["aborted"] += 1

        await asyncio.gather(*(one(i) for i in range(spec["aborted"])), return_exceptions=True)

    async def main() -> None:
        threads = [threading.Thread(target=junk, args=(k,), daemon=True) for k in range(spec["junk_connections"])]
        threads.append(threading.Thread(target=idle_sockets, daemon=True))
        for t in threads:
            t.start()
        held: list = []
        await asyncio.gather(logins(), subscribers(held), aborted(), return_exceptions=True)
        for t in threads[:-1]:
            await asyncio.get_running_loop().run_in_executor(None, t.join, 120)
        stop.set()
        threads[-1].join(10)
        for c in held:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(c.disconnect(), 5)

    logging.getLogger("asyncua").setLevel(logging.CRITICAL)
    t0 = time.monotonic()
    asyncio.run(main())
    report["wall_s"] = round(time.monotonic() - t0, 1)
    return report


if __name__ == "__main__" and len(sys.argv) == 3 and sys.argv[1] == "attack":
    import logging

    sys.path.insert(0, str(ROOT))
    print(json.dumps(_attack_main(json.loads(sys.argv[2]))), flush=True)
