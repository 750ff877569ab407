"""Benchmarks of the dispatch OPC UA server: publish cost and capacity, attacks on the real service.

``jitter`` and ``capacity`` measure the dispatch server's own cost: the
server runs in this process as in the dispatch process, with a control core
on the lumped plant stepped on a monotonic 2 s deadline at real time on the
same event loop, each cycle ``desk.publish`` and ``await
server.publish(snapshot)``; the clients run in a separate process (asyncua,
Basic256Sha256 SignAndEncrypt, signed in as a viewer), each with one
subscription at a 1 s publishing interval. In the service the cycle is in
another process and never waits for this cost.

``attack`` and ``restart`` run the real processes (the plant at real time,
``oilpipe controller`` with its dispatch process) and read the controller's
historian and the plant's event log::

    .venv/bin/python bench/bench_dispatch.py jitter --clients 10 --duration 120
    .venv/bin/python bench/bench_dispatch.py capacity --levels 0,1000,2000,5000,10000,20000
    .venv/bin/python bench/bench_dispatch.py attack      # every attack at once: jitter, memory, operator sign-in
    .venv/bin/python bench/bench_dispatch.py restart     # SIGKILL of the dispatch process: time until it is back
    .venv/bin/python bench/bench_dispatch.py             # jitter and capacity, shorter (about 5 minutes)

Figures: cycle start lag behind its deadline and cycle duration, p50/p99/max;
event-loop lag (a 20 ms sleeper's overshoot); notifications per second; for
``attack``: overruns, start jitter, station watchdog trips, the cycle and
dispatch processes' resident memory, the operator's sign-in-and-write time
during the attack; for ``restart``: the time from SIGKILL until the dispatch
server is up again and until an operator's write is accepted. Each prints a
JSON document and writes it to ``out/bench-dispatch/<name>.json``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout without installing

from asyncua import Client, ua  # noqa: E402
from asyncua.crypto import cert_gen, security_policies  # noqa: E402
from cryptography import x509  # noqa: E402
from cryptography.hazmat.primitives.serialization import Encoding  # noqa: E402
from cryptography.x509.oid import ExtendedKeyUsageOID  # noqa: E402

from controller.core import ControlCore  # noqa: E402
from controller.modes import Mode  # noqa: E402
from controller.service.dispatch.config import NAMESPACE_URI, load_dispatch_config  # noqa: E402
from controller.service.dispatch.desk import OperatorDesk  # noqa: E402
from controller.service.dispatch.server import DispatchServer  # noqa: E402
from controller.service.dispatch.users import UserRecord, hash_password, write_users  # noqa: E402
from controller.service.handle import ControllerHandle  # noqa: E402
from controller.settings import ControllerSettings  # noqa: E402
from oilline.config import PlantConfig  # noqa: E402
from oilline.hydraulics.line import Line  # noqa: E402
from oilline.hydraulics.steady import steady_flow, steady_point_for_flow  # noqa: E402
from oilline.scenarios import NoiseConfig  # noqa: E402
from oilline.signals import measurement_names  # noqa: E402
from oilpipe.study import station_states  # noqa: E402
from plant_sim.plants import make_plant  # noqa: E402
from plant_sim.plc import (  # noqa: E402
    StationCommand,
    StationPlcs,
    SupervisorCommands,
    load_plc_config,
    station_inputs,
    step_with_plcs,
)
from plant_sim.sensors import Sensors, true_signals  # noqa: E402

OUT = ROOT / "out" / "bench-dispatch"
CLIENT_URI = "urn:oilpipe:bench:client"
PASSWORD = "bench-viewer-password"
BUDGET_MS = 100.0
# Variables written every cycle (values that move with the noise or the clock): what a SCADA trends.
CHANGING = [
    "Flow", "CycleCount", "ControllerTime", "LastCycleMs",
    *(f"Stations/{s}/{v}" for s in ("NPS1", "NPS2")
      for v in ("SpeedCommand", "ManualSpeed", "ActualSpeed", "SuctionPressure", "DischargePressure")),
]


def pct(a) -> dict:
    a = np.asarray(a, dtype=float)
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "p50": round(float(np.percentile(a, 50)), 3),
            "p99": round(float(np.percentile(a, 99)), 3), "max": round(float(a.max()), 3)}


def machine() -> dict:
    return {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()}


# ---------------------------------------------------------------------------- the server side
class Bench:
    def __init__(self, tmp: Path, controller: str):
        self.tmp = tmp
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        pki = tmp / "pki"
        (pki / "trusted").mkdir(parents=True)
        key = cert_gen.generate_private_key()
        cert = cert_gen.generate_self_signed_app_certificate(
            key, "bench-client", {}, [x509.UniformResourceIdentifier(CLIENT_URI), x509.DNSName("localhost")],
            extended=[ExtendedKeyUsageOID.CLIENT_AUTH], days=2)
        (pki / "client.der").write_bytes(cert.public_bytes(Encoding.DER))
        (pki / "client.pem").write_bytes(cert_gen.dump_private_key_as_pem(key))
        (pki / "trusted" / "client.der").write_bytes(cert.public_bytes(Encoding.DER))
        write_users(pki / "users.toml", {"bench": UserRecord("bench", "viewer", hash_password(PASSWORD))})
        base = load_dispatch_config()
        sec = base.security.model_copy(update={
            "certificate": pki / "server.der", "private_key": pki / "server.pem", "trusted_dir": pki / "trusted",
            "crl_dir": pki / "crl", "rejected_dir": pki / "rejected", "users_file": pki / "users.toml"})
        hist = base.history.model_copy(update={"database": tmp / "history.sqlite"})
        limits = base.limits.model_copy(update={"max_sessions": 200, "max_connections": 300})
        self.config = base.model_copy(update={"endpoint": f"opc.tcp://127.0.0.1:{port}/oilpipe/controller",
                                              "security": sec, "history": hist, "limits": limits})
        self.pki = pki
        plant = PlantConfig()
        settings = ControllerSettings()
        self.cycle_s = 2.0
        self.core = ControlCore(plant, settings, self.cycle_s, 0.55, operating=controller)
        line, nu = Line.from_config(plant), plant.pipeline.viscosity_m2_s
        pt = steady_point_for_flow(line, 0.55, nu, settings.split.rule, settings.split.suction_margin_bar)
        self.plant = make_plant(plant, flow_m3_s=steady_flow(line, pt.speeds, nu), speeds=pt.speeds)
        self.plant.set_viscosity(nu)
        self.core.take_over(pt.speeds, (True, True), Mode.AUTO, 0.0)
        self.plant_cfg = plant
        self.nu = nu
        out = self.plant.outputs
        self.plcs = StationPlcs(load_plc_config(), plant, tuple(out.running), tuple(out.speeds))
        self.sensors = Sensors(NoiseConfig(seed=11), measurement_names(plant.pipeline))
        self.handle = ControllerHandle(self.core)
        self.t = 0.0
        self.events: list = []
        self.desk = OperatorDesk(self.core, self.handle, plant, self.config, lambda: self.t, self.events.append)

        async def request(doc: dict) -> dict:
            return self.desk.execute(doc)

        self.server = DispatchServer(request, plant, self.config, self.desk.static())
        self.out = self.plant.outputs

    async def step(self) -> float:
        t0 = time.perf_counter()
        self.handle.apply_pending(self.t, self.cycle_s)
        readings = self.sensors.read(true_signals(self.out, self.plant_cfg.pipeline), self.t)
        readings |= station_states(self.plcs, self.plant_cfg)
        res = self.core.step(readings, self.t)
        commands = SupervisorCommands(heartbeat=int(self.t / self.cycle_s) + 1, stations=tuple(
            StationCommand(run=r, speed_setpoint=v) for r, v in zip(res.run, res.speeds, strict=True)))
        self.out = step_with_plcs(self.plant, self.plcs, commands, self.cycle_s, self.nu)
        self.plcs.scan_interlocks(self.out.time_s, self.cycle_s, station_inputs(self.out))
        self.handle.publish(res, overrun=False)
        self.desk.publish(res, self.events)
        self.events.clear()
        await self.server.publish(self.desk.snapshot(self.handle.cycle_count, res))
        self.t += self.cycle_s
        return (time.perf_counter() - t0) * 1e3

    async def measure(self, duration_s: float, period_s: float = 2.0) -> dict:
        """Real-time cycles for ``duration_s``: start lag, duration, publish time, event-loop lag."""
        loop = asyncio.get_running_loop()
        probe_lag: list[float] = []
        stop = False

        async def probe() -> None:
            while not stop:
                t = loop.time()
                await asyncio.sleep(0.02)
                probe_lag.append((loop.time() - t - 0.02) * 1e3)

        task = asyncio.create_task(probe())
        lags, durations, publish = [], [], []
        deadline = loop.time()
        end = deadline + duration_s
        while deadline < end:
            await asyncio.sleep(max(0.0, deadline - loop.time()))
            lags.append((loop.time() - deadline) * 1e3)
            durations.append(await self.step())
            publish.append(self.server.publish_ms)
            deadline += period_s
            while deadline < loop.time():  # an overrun: skip the missed ticks, as the service does
                deadline += period_s
        stop = True
        await task
        return {"cycles": len(lags), "start_lag_ms": pct(lags), "cycle_ms": pct(durations),
                "publish_ms": pct(publish), "loop_lag_ms": pct(probe_lag)}


async def start_clients(bench: Bench, clients: int, items: int, interval_ms: float) -> subprocess.Popen:
    ns = await _namespace(bench)
    nodes = [f"ns={ns};s=Pipeline.{p.replace('/', '.')}" for p in CHANGING]
    spec = {"url": bench.server.endpoint_url, "cert": str(bench.pki / "client.der"),
            "key": str(bench.pki / "client.pem"), "server_cert": str(bench.pki / "server.der"),
            "clients": clients, "items": items, "interval_ms": interval_ms, "nodes": nodes}
    proc = subprocess.Popen([sys.executable, __file__, "_clients", json.dumps(spec)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    loop = asyncio.get_running_loop()
    # Keep cycling while the clients connect and subscribe (the server must answer them).
    waiter = loop.run_in_executor(None, proc.stdout.readline)
    while not waiter.done():
        await bench.step()
        await asyncio.sleep(0.05)
    line = await waiter
    if not line.startswith("{"):
        raise RuntimeError(f"clients did not start: {line!r}")
    return proc


async def stop_clients(proc: subprocess.Popen) -> dict:
    proc.stdin.close()
    out = await asyncio.get_running_loop().run_in_executor(None, proc.stdout.read)
    proc.wait(timeout=30)
    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
    return json.loads(lines[-1]) if lines else {}


async def _namespace(bench: Bench) -> int:
    return await bench.server.server.get_namespace_index(NAMESPACE_URI)


async def run_jitter(args) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        bench = Bench(Path(tmp), args.controller)
        await bench.server.start()
        try:
            base = await bench.measure(args.duration)
            proc = await start_clients(bench, args.clients, len(CHANGING), 1000.0)
            loaded = await bench.measure(args.duration)
            got = await stop_clients(proc)
        finally:
            await bench.server.stop()
    per_client_items = len(CHANGING)
    return {"machine": machine(), "controller": args.controller, "duration_s": args.duration,
            "clients": args.clients, "items_per_client": per_client_items, "publishing_interval_ms": 1000,
            "no_clients": base, "with_clients": loaded, "clients_report": got}


async def run_capacity(args) -> dict:
    levels = [int(x) for x in args.levels.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        bench = Bench(Path(tmp), args.controller)
        await bench.server.start()
        try:
            for n in levels:
                proc = await start_clients(bench, args.clients, n // args.clients, 1000.0) if n else None
                m = await bench.measure(args.duration)
                got = await stop_clients(proc) if proc else {}
                m.update({"monitored_items": n, "notifications_per_s": got.get("notifications_per_s", 0.0),
                          "suffers": max(m["start_lag_ms"]["p99"], m["cycle_ms"]["p99"]) > BUDGET_MS})
                rows.append(m)
                print(json.dumps({"monitored_items": n, "start_lag_ms": m["start_lag_ms"], "cycle_ms": m["cycle_ms"],
                                  "loop_lag_ms": m["loop_lag_ms"], "notifications_per_s": m["notifications_per_s"]}),
                      file=sys.stderr, flush=True)
                if m["suffers"] and not args.all_levels:
                    break
        finally:
            await bench.server.stop()
    ok = [r["monitored_items"] for r in rows if not r["suffers"]]
    return {"machine": machine(), "controller": args.controller, "clients": args.clients,
            "publishing_interval_ms": 1000, "duration_per_level_s": args.duration, "budget_ms": BUDGET_MS,
            "levels": rows, "largest_without_suffering": max(ok) if ok else 0}


# ---------------------------------------------------------------------------- the client side (child process)
async def _clients_main(spec: dict) -> None:
    counts = [0]

    class Handler:
        def datachange_notification(self, node, val, data):
            counts[0] += 1

    clients = []
    for _ in range(spec["clients"]):
        c = Client(spec["url"], timeout=30)
        c.application_uri = CLIENT_URI
        await c.set_security(security_policies.SecurityPolicyBasic256Sha256, spec["cert"], spec["key"],
                             server_certificate=spec["server_cert"], mode=ua.MessageSecurityMode.SignAndEncrypt)
        c.set_user("bench")
        c.set_password(PASSWORD)
        await c.connect()
        sub = await c.create_subscription(ua.CreateSubscriptionParameters(
            RequestedPublishingInterval=spec["interval_ms"], RequestedLifetimeCount=10000,
            RequestedMaxKeepAliveCount=10, MaxNotificationsPerPublish=0, PublishingEnabled=True), Handler())
        nodes = [c.get_node(spec["nodes"][i % len(spec["nodes"])]) for i in range(spec["items"])]
        for k in range(0, len(nodes), 1000):
            await sub.subscribe_data_change(nodes[k:k + 1000], sampling_interval=0, queuesize=1)
        clients.append((c, sub))
    print(json.dumps({"ready": True, "clients": len(clients)}), flush=True)
    t0, n0 = time.monotonic(), counts[0]
    await asyncio.get_running_loop().run_in_executor(None, sys.stdin.read)  # until the parent closes stdin
    elapsed = time.monotonic() - t0
    got = counts[0] - n0
    for c, _ in clients:
        try:
            await c.disconnect()
        except Exception:
            pass
    print(json.dumps({"notifications": got, "elapsed_s": round(elapsed, 1),
                      "notifications_per_s": round(got / max(elapsed, 1e-9), 1)}), flush=True)


# ---------------------------------------------------------------------------- real processes: attack, restart
def _service(tmp: Path, ps, dispatch_keys: str = ""):
    """Plant (real time) and ``oilpipe controller`` with the dispatch process, as in the isolation test."""
    sys.path.insert(0, str(ROOT / "tests"))
    from test_service_support import (
        dispatch_files,
        free_port,
        read_plant,
        service_toml,
        wait_until,
        write_scenario,
    )

    from controller.service.historian import read_events

    events = tmp / "plant-events.jsonl"
    plant = ps.plant(write_scenario(tmp / "steady.toml", "steady", 86400.0), lockstep=False, time_scale=1.0,
                     event_log=events)
    endpoint = f"opc.tcp://127.0.0.1:{free_port()}/oilpipe/controller"
    dispatch, pki = dispatch_files(tmp, endpoint)
    cfg = service_toml(tmp / "service.toml", tmp, plant.modbus_port, lockstep=False, time_scale=1.0,
                       timeout_s=0.25, retries=0, reconnect_max_s=0.8)
    cfg.write_text(cfg.read_text() + f'\n[dispatch]\nenabled = true\nconfig = "{dispatch}"\n{dispatch_keys}\n')
    ctl = ps.controller(cfg, "--controller", "mpc", "--log-level", "WARNING")
    db = tmp / "historian.sqlite"
    wait_until(lambda: [e for e in read_events(db, "dispatch") if e["data"].get("dispatch") == "up"], 120, 0.2,
               "the dispatch server up")
    wait_until(lambda: not (s := read_plant(plant.modbus_port))["nps1_local_mode"] and not s["nps2_local_mode"],
               120, 0.2, "the stations in remote")
    return plant, ctl, db, endpoint, pki, events


async def _operator_write(endpoint: str, pki, value: float) -> float:
    """Seconds from the first attempt until the operator (127.0.0.1) has signed in and written the setpoint."""
    sys.path.insert(0, str(ROOT / "tests"))
    from test_service_isolation import operator_writes

    t0 = time.monotonic()
    await operator_writes(endpoint, pki, value)
    return time.monotonic() - t0


def _window(db: Path, wall0: float, wall1: float) -> dict:
    from controller.service.historian import read_cycles

    rows = [r for r in read_cycles(db) if wall0 <= r["wall_time"] <= wall1]
    return {"cycles": len(rows), "overruns": int(sum(r["overrun"] for r in rows)),
            "unhealthy": int(sum(1 - r["healthy"] for r in rows)),
            "start_jitter_ms": pct([r["start_lag_ms"] for r in rows]),
            "cycle_stages_ms": {k: pct([r[k] for r in rows]) for k in ("read_ms", "compute_ms", "write_ms",
                                                                      "publish_ms", "record_ms")}}


def run_attack(args) -> dict:
    sys.path.insert(0, str(ROOT / "tests"))
    from test_service_support import (
        ProcessSet,
        attack_report,
        attack_spec,
        http_get,
        metric,
        plant_events,
        rss_bytes,
        start_attack,
    )

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        ps = ProcessSet(tmp)
        try:
            plant, ctl, db, endpoint, pki, events = _service(tmp, ps)
            pid, mport = ctl.popen.pid, ctl.info["metrics"]["port"]
            time.sleep(args.baseline)
            t_base = time.time()
            base = _window(db, t_base - args.baseline, t_base)
            local0 = len(plant_events(events, "local_mode"))
            rss0 = rss_bytes(pid)
            drss0 = metric(http_get(mport, "/metrics")[1], "oilpipe_dispatch_process_resident_memory_bytes")
            wall0 = time.time()
            attack = start_attack(attack_spec(endpoint, pki, login_s=args.login_s), tmp / "attack.err")
            signins = []
            while attack.poll() is None and len(signins) < args.operator_samples:
                time.sleep(args.operator_every)
                if attack.poll() is None:
                    signins.append(round(asyncio.run(_operator_write(endpoint, pki, 0.55 + 0.001 * len(signins))), 3))
            report = attack_report(attack, 900)
            wall1 = time.time()
            rss1 = rss_bytes(pid)
            code, text = http_get(mport, "/metrics")
            doc = {
                "machine": machine(), "controller": "mpc", "time_scale": 1.0, "attack": report,
                "attack_wall_s": round(wall1 - wall0, 1), "baseline": base, "during_attack": _window(db, wall0, wall1),
                "station_watchdog_trips": len(plant_events(events, "local_mode")) - local0,
                "cycle_process_rss_mib": {"before": round(rss0 / 2**20, 1), "after": round(rss1 / 2**20, 1),
                                          "growth": round((rss1 - rss0) / 2**20, 2)},
                "dispatch_process_rss_mib": {
                    "before": round(drss0 / 2**20, 1),
                    "after": round(metric(text, "oilpipe_dispatch_process_resident_memory_bytes") / 2**20, 1)},
                "operator_signin_and_write_s": {"samples": signins, "max": max(signins) if signins else None},
                "refused": {line.split("{")[1].split("}")[0]: float(line.split()[-1]) for line in text.splitlines()
                            if line.startswith("oilpipe_dispatch_connections_refused_total{")},
                "logins": {line.split("{")[1].split("}")[0]: float(line.split()[-1]) for line in text.splitlines()
                           if line.startswith("oilpipe_dispatch_logins_total{")},
            }
        finally:
            ps.close()
    return doc


def run_restart(args) -> dict:
    sys.path.insert(0, str(ROOT / "tests"))
    from test_service_support import ProcessSet, plant_events, wait_until

    from controller.service.historian import read_events

    samples = []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        ps = ProcessSet(tmp)
        try:
            # Kills further apart than stable_after_s: each restart after the first delay (restart_min_s).
            plant, ctl, db, endpoint, pki, events = _service(tmp, ps, f"stable_after_s = {args.pause / 2:g}")
            local0 = len(plant_events(events, "local_mode"))
            wall0 = time.time()
            def ups() -> list[dict]:
                return [e for e in read_events(db, "dispatch") if e["data"].get("dispatch") == "up"]

            for k in range(args.kills):
                n_before = len(ups())
                old = ups()[-1]["data"]["dispatch_pid"]
                t0 = time.monotonic()
                os.kill(old, signal.SIGKILL)
                wait_until(lambda n=n_before: len(ups()) > n, 120, 0.05, "the dispatch server back")
                up_s = time.monotonic() - t0
                asyncio.run(_operator_write(endpoint, pki, 0.55 + 0.001 * k))
                samples.append({"server_up_s": round(up_s, 2), "operator_write_s": round(time.monotonic() - t0, 2)})
                time.sleep(args.pause)
            doc = {"machine": machine(), "kills": samples, "max_server_up_s": max(s["server_up_s"] for s in samples),
                   "max_operator_write_s": max(s["operator_write_s"] for s in samples),
                   "station_watchdog_trips": len(plant_events(events, "local_mode")) - local0,
                   "cycles_meanwhile": _window(db, wall0, time.time())}
        finally:
            ps.close()
    return doc


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "_clients":
        asyncio.run(_clients_main(json.loads(argv[1])))
        return 0
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what")
    j = sub.add_parser("jitter", help="cycle jitter without and with subscribed clients, real time")
    j.add_argument("--clients", type=int, default=10)
    j.add_argument("--duration", type=float, default=120.0, help="per measurement [s]")
    c = sub.add_parser("capacity", help="monitored items at 1 s until the cycle suffers")
    c.add_argument("--clients", type=int, default=10)
    c.add_argument("--levels", default="0,1000,2000,5000,10000,20000,40000")
    c.add_argument("--duration", type=float, default=30.0, help="per level [s]")
    c.add_argument("--all-levels", action="store_true", help="go on past the first level that suffers")
    for q in (j, c):
        q.add_argument("--controller", choices=("pid", "mpc"), default="pid")
    a = sub.add_parser("attack", help="every attack of issue 13 at once on the real service, real time")
    a.add_argument("--baseline", type=float, default=30.0, help="cycles measured before the attack [s]")
    a.add_argument("--login-s", type=float, default=20.0, help="the 300 failed logins are spread over [s]")
    a.add_argument("--operator-every", type=float, default=3.0, help="an operator sign-in and write every [s]")
    a.add_argument("--operator-samples", type=int, default=6)
    r = sub.add_parser("restart", help="the dispatch process killed with SIGKILL: time until it is back")
    r.add_argument("--kills", type=int, default=5)
    r.add_argument("--pause", type=float, default=8.0, help="between a restart and the next kill [s]")
    args = p.parse_args(argv)
    OUT.mkdir(parents=True, exist_ok=True)
    todo = [args.what] if args.what else ["jitter", "capacity"]
    for what in todo:
        if args.what is None:  # the default run of `oilpipe bench dispatch`: shorter
            args = p.parse_args([what, "--duration", "40" if what == "jitter" else "20"])
        if what == "attack":
            doc = run_attack(args)
        elif what == "restart":
            doc = run_restart(args)
        else:
            doc = asyncio.run(run_jitter(args) if what == "jitter" else run_capacity(args))
        (OUT / f"{what}.json").write_text(json.dumps(doc, indent=2))
        print(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
