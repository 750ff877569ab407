"""End to end through the real processes: ``oilpipe plant`` (lockstep, Modbus) and ``oilpipe controller``
with its dispatch server on a secure endpoint; an operator's OPC UA client changes the setpoint and
the plant's own flow meter follows."""

from __future__ import annotations

import asyncio
import signal
import time

import pytest
from asyncua import Client, ua
from asyncua.crypto import security_policies
from test_dispatch_harness import CLIENT_URI, PASSWORDS, make_pki, write_test_users
from test_service_support import (
    free_port,
    read_plant,
    service_toml,
    wait_until,
    write_scenario,
)

from controller.service.dispatch.config import NAMESPACE_URI


def test_operator_setpoint_through_the_service_reaches_the_plant(procs, tmp_path):
    plant = procs.plant(write_scenario(tmp_path / "long.toml", "long", 86400.0))
    pki = make_pki(tmp_path / "pki")
    write_test_users(tmp_path / "pki" / "users.toml")
    endpoint = f"opc.tcp://127.0.0.1:{free_port()}/oilpipe/controller"
    dispatch = tmp_path / "dispatch.toml"
    p = tmp_path / "pki"
    dispatch.write_text(
        f'endpoint = "{endpoint}"\n[security]\n'
        f'certificate = "{p / "server_cert.der"}"\nprivate_key = "{p / "server_key.pem"}"\n'
        f'trusted_dir = "{p / "trusted"}"\ncrl_dir = "{p / "crl"}"\nrejected_dir = "{p / "rejected"}"\n'
        f'users_file = "{p / "users.toml"}"\n[history]\ndatabase = "{tmp_path / "dispatch_history.sqlite"}"\n')
    cfg = service_toml(tmp_path / "service.toml", tmp_path, plant.modbus_port)
    cfg.write_text(cfg.read_text() + f'\n[dispatch]\nenabled = true\nconfig = "{dispatch}"\n')
    ctl = procs.controller(cfg, "--controller", "pid")
    wait_until(lambda: (p / "server_cert.der").exists(), 30, 0.1, "the dispatch server's certificate")

    async def operate() -> dict:
        async def client(user: str | None) -> Client:
            c = Client(endpoint, timeout=10)
            c.application_uri = CLIENT_URI
            await c.set_security(security_policies.SecurityPolicyBasic256Sha256, str(pki.client_cert),
                                 str(pki.client_key), server_certificate=str(pki.server_cert),
                                 mode=ua.MessageSecurityMode.SignAndEncrypt)
            if user:
                c.set_user(user)
                c.set_password(PASSWORDS[user])
            await c.connect()
            return c

        deadline = time.monotonic() + 30
        while True:  # the server starts after the take-over
            try:
                op = await client("otto")
                break
            except (OSError, TimeoutError, ua.UaError):
                if time.monotonic() > deadline:
                    raise
                await asyncio.sleep(0.3)
        try:
            ns = await op.get_namespace_index(NAMESPACE_URI)
            node = lambda path: op.get_node(ua.NodeId(f"Pipeline.{path}", ns))  # noqa: E731
            t0 = time.monotonic()
            while await node("ControlState").read_value() != "Auto":
                assert time.monotonic() - t0 < 30, "no Auto"
                await asyncio.sleep(0.2)
            out = {"before": await node("CycleCount").read_value()}
            with pytest.raises(ua.UaStatusCodeError) as exc:  # a viewer may not
                v = await client("vera")
                try:
                    await v.get_node(node("FlowSetpoint").nodeid).write_value(ua.Variant(0.60, ua.VariantType.Double))
                finally:
                    await v.disconnect()
            out["viewer"] = exc.value.code
            await node("FlowSetpoint").write_value(ua.Variant(0.60, ua.VariantType.Double))
            t0 = time.monotonic()
            while abs(await node("FlowSetpointActive").read_value() - 0.60) > 1e-9:
                assert time.monotonic() - t0 < 60, "the active setpoint did not reach 0.60"
                await asyncio.sleep(0.2)
            out["count"] = await node("CycleCount").read_value()
            out["flow"] = await node("Flow").read_value()
            return out
        finally:
            await op.disconnect()

    out = asyncio.run(operate())
    assert out["viewer"] == ua.StatusCodes.BadUserAccessDenied
    assert out["count"] - out["before"] >= 30  # the 0.05 m3/s ramp takes 30 cycles at 0.05 m3/s per min
    # The plant's own flow meter follows (settling: some 150 more cycles).
    wait_until(lambda: abs(read_plant(plant.modbus_port)["flow_m3_s"] - 0.60) < 0.015, 60, 0.3,
               "the plant's flow at the new setpoint")
    assert ctl.alive
    ctl.signal(signal.SIGTERM)
    assert ctl.wait(20) == 0
