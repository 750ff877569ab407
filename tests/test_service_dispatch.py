"""The dispatch hook: the service runs the operators' OPC UA server on its handle and feeds it every cycle."""

from __future__ import annotations

import asyncio
import signal
import socket

from asyncua import Client, ua
from test_service_support import free_port, service_toml, wait_until, write_scenario

from controller.service.dispatch.config import NAMESPACE_URI
from controller.service.dispatch.security import ensure_server_certificate
from controller.service.historian import read_cycles, read_events


async def read_dispatch(endpoint: str) -> dict:
    client = Client(endpoint, timeout=5)
    deadline = asyncio.get_running_loop().time() + 60
    while True:  # the dispatch process builds its server while the service takes the plant over
        try:
            await client.connect()
            break
        except (OSError, TimeoutError):
            if asyncio.get_running_loop().time() > deadline:
                raise
            await asyncio.sleep(0.2)
    try:
        ns = await client.get_namespace_index(NAMESPACE_URI)
        out = {}
        for path in ("ControlState", "Flow", "Stations.NPS1.SpeedCommand"):
            out[path] = await client.get_node(ua.NodeId(f"Pipeline.{path}", ns)).read_value()
        return out
    finally:
        await client.disconnect()


def test_dispatch_server_runs_inside_the_service(procs, tmp_path):
    sc = write_scenario(tmp_path / "long.toml", "long", 86400.0)
    plant = procs.plant(sc)
    pki = tmp_path / "pki"
    # One trusted client certificate (the trust store refuses to be empty).
    ensure_server_certificate(pki / "trusted" / "client.der", tmp_path / "client_key.pem", "urn:test:client",
                              "127.0.0.1")
    endpoint = f"opc.tcp://127.0.0.1:{free_port()}/oilpipe/controller"
    dispatch = tmp_path / "dispatch.toml"
    dispatch.write_text(
        f'endpoint = "{endpoint}"\n[security]\nallow_none_endpoint = true\nanonymous_viewer = true\n'
        f'certificate = "{pki / "cert.der"}"\nprivate_key = "{pki / "key.pem"}"\ntrusted_dir = "{pki / "trusted"}"\n'
        f'crl_dir = "{pki / "crl"}"\nrejected_dir = "{pki / "rejected"}"\nusers_file = "{pki / "users.toml"}"\n'
        f'[history]\ndatabase = "{tmp_path / "dispatch_history.sqlite"}"\n'
    )
    cfg = service_toml(tmp_path / "service.toml", tmp_path, plant.modbus_port)
    cfg.write_text(cfg.read_text() + f'\n[dispatch]\nenabled = true\nconfig = "{dispatch}"\n')
    ctl = procs.controller(cfg, "--controller", "pid")
    db = tmp_path / "historian.sqlite"
    wait_until(lambda: db.exists() and len(read_cycles(db)) >= 20, 60, 0.2, "20 cycles with the dispatch server")
    values = asyncio.run(read_dispatch(endpoint))
    assert values["ControlState"] == "Auto"
    assert 0.5 < values["Flow"] < 0.6
    assert 0.5 <= values["Stations.NPS1.SpeedCommand"] <= 1.1
    assert ctl.alive
    assert not [e for e in read_events(db, "alarm") if e["data"].get("alarm") == "dispatch"]
    ctl.signal(signal.SIGTERM)
    assert ctl.wait(20) == 0


def test_a_dispatch_server_that_cannot_start_does_not_stop_control(procs, tmp_path):
    sc = write_scenario(tmp_path / "long.toml", "long", 86400.0)
    plant = procs.plant(sc)
    dispatch = tmp_path / "dispatch.toml"
    # The dispatch port is taken by another listener: the server cannot bind it.
    squatter = socket.socket()
    squatter.bind(("127.0.0.1", 0))
    squatter.listen()
    taken = squatter.getsockname()[1]
    dispatch.write_text(f'endpoint = "opc.tcp://127.0.0.1:{taken}/x"\n[security]\nallow_none_endpoint = true\n'
                        f'trusted_dir = "{tmp_path / "empty"}"\ncertificate = "{tmp_path / "c.der"}"\n'
                        f'private_key = "{tmp_path / "k.pem"}"\nusers_file = "{tmp_path / "u.toml"}"\n'
                        f'[history]\nenabled = false\n')
    cfg = service_toml(tmp_path / "service.toml", tmp_path, plant.modbus_port)
    cfg.write_text(cfg.read_text() + f'\n[dispatch]\nenabled = true\nconfig = "{dispatch}"\n')
    ctl = procs.controller(cfg, "--controller", "pid")
    db = tmp_path / "historian.sqlite"
    wait_until(lambda: db.exists() and len(read_cycles(db)) >= 20, 60, 0.2, "20 cycles without the dispatch server")
    alarms = wait_until(lambda: [e for e in read_events(db, "alarm") if e["data"].get("alarm") == "dispatch"], 60,
                        0.2, "the dispatch alarm")
    assert ctl.alive
    assert alarms[0]["message"].startswith("dispatch server did not start")
    assert all(r["healthy"] for r in read_cycles(db))
    squatter.close()
