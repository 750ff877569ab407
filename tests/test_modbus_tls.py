"""Modbus/TCP Security between the controller and the plant: real processes, real certificates, loopback.

The PKI is made here with ``cryptography`` (EC P-256, in a temporary
directory): a plant CA, the plant's server certificate (SAN 127.0.0.1 and
localhost), client certificates (the controller's with the Modbus role
extension, an HMI's without one, a "viewer" with the controller's name), and a
second CA with a client certificate of its own. The plant runs as its real
process with ``--tls-*``, the controller as its real process with
``[plant] tls``; other clients are pymodbus' own clients, raw sockets and the
controller's ``ModbusDriver``. Waits are on events (``wait_until``), never on
fixed sleeps; nothing asserts a duration.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import ipaddress
import json
import os
import socket
import ssl
import subprocess
import sys
import threading
from pathlib import Path
from types import SimpleNamespace

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from pymodbus.client import AsyncModbusTlsClient, ModbusTcpClient
from pymodbus.exceptions import ModbusException
from test_service_support import (
    CODEC,
    ROOT,
    Proc,
    ProcessSet,
    admin,
    service_toml,
    wait_until,
    write_scenario,
)

from controller.service.config import load_service_config
from controller.service.historian import read_cycles
from controller.service.io_modbus import ModbusDriver, client_ssl_context
from controller.service.tagio import LinkError
from oilline.config import ConfigError
from plant_sim.eventlog import EventLog
from plant_sim.guard import WriteGuard
from plant_sim.modbus_server import (
    ROLE_OID,
    CommFaults,
    ModbusPlcServer,
    TlsServerConfig,
    certificate_role,
)

UNIT = CODEC.table.modbus.unit_id
ILLEGAL_FUNCTION = 1


# ---------------------------------------------------------------- the PKI


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _save(directory: Path, stem: str, cert: x509.Certificate, key, password: bytes | None = None) -> None:
    (directory / f"{stem}.crt").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    encryption = (serialization.BestAvailableEncryption(password) if password
                  else serialization.NoEncryption())
    (directory / f"{stem}.key").write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, encryption))


def _ca(directory: Path, cn: str):
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(_name(cn)).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(hours=1)).not_valid_after(now + dt.timedelta(days=2))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                     content_commitment=False, key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    _save(directory, cn, cert, key)
    return cert, key


def _issue(directory: Path, ca, stem: str, cn: str, server: bool = False, role: str | None = None,
           password: bytes | None = None) -> dict[str, Path]:
    ca_cert, ca_key = ca
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    usage = ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH
    builder = (
        x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca_cert.subject).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(hours=1)).not_valid_after(now + dt.timedelta(days=2))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
    )
    if server:
        builder = builder.add_extension(x509.SubjectAlternativeName(
            [x509.IPAddress(ipaddress.ip_address("127.0.0.1")), x509.DNSName("localhost")]), critical=False)
    if role is not None:  # the Modbus/TCP Security role: an ASN.1 UTF8String
        raw = role.encode()
        builder = builder.add_extension(
            x509.UnrecognizedExtension(x509.ObjectIdentifier(ROLE_OID), bytes([0x0C, len(raw)]) + raw),
            critical=False)
    _save(directory, stem, builder.sign(ca_key, hashes.SHA256()), key, password)
    return {"cert": directory / f"{stem}.crt", "key": directory / f"{stem}.key"}


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> SimpleNamespace:
    d = tmp_path_factory.mktemp("pki")
    plant_ca, other_ca = _ca(d, "plant-ca"), _ca(d, "other-ca")
    ca, other = d / "plant-ca.crt", d / "other-ca.crt"
    return SimpleNamespace(
        dir=d,
        ca=ca,
        other_ca=other,
        plant={**_issue(d, plant_ca, "plant", "plant-1", server=True), "ca": ca},
        controller={**_issue(d, plant_ca, "controller", "controller-1", role="operator"), "ca": ca},
        hmi={**_issue(d, plant_ca, "hmi", "hmi-1"), "ca": ca},
        viewer={**_issue(d, plant_ca, "viewer", "controller-1", role="viewer"), "ca": ca},
        intruder={**_issue(d, other_ca, "intruder", "controller-1", role="operator"), "ca": ca},
        encrypted={**_issue(d, plant_ca, "encrypted", "controller-1", password=b"secret"), "ca": ca},
    )


def client_context(files: dict[str, Path] | None, ca: Path, version: ssl.TLSVersion | None = None) -> ssl.SSLContext:
    """A test client's context: the plant's certificate verified against ``ca``; ``files``' certificate shown."""
    ctx = ssl.create_default_context(cafile=str(ca))
    if files is not None:
        ctx.load_cert_chain(files["cert"], files["key"])
    if version is not None:
        ctx.minimum_version = ctx.maximum_version = version
    return ctx


# ---------------------------------------------------------------- helpers


@pytest.fixture(scope="module")
def scenario(tmp_path_factory) -> Path:
    return write_scenario(tmp_path_factory.mktemp("scenario") / "tls.toml", "tls", 60.0)


def tls_plant(procs: ProcessSet, pki, scenario: Path, **extra) -> Proc:
    plant = procs.plant(scenario, tls={**pki.plant, **extra})
    assert plant.info["modbus"]["tls"]["client_certificates"] == "required"
    return plant


def status(plant: Proc) -> dict:
    return admin(plant, cmd="status")


def tls_events(plant: Proc) -> list[dict]:
    return [e for e in status(plant)["events"] if e["kind"] == "tls_refused"]


def refusal(plant: Proc, what: str) -> dict:
    """The plant's first ``tls_refused`` event, waited for; it must name ``what``."""
    events = wait_until(lambda: tls_events(plant), 20.0, what="the plant's tls_refused event")
    assert what in events[0]["detail"]["reason"], events
    assert events[0]["peer"].startswith("modbus 127.0.0.1:")
    return events[0]


def read_over_tls(port: int, ctx: ssl.SSLContext) -> list[int] | str:
    """Input registers 0-3 read by pymodbus' TLS client; a string saying why there are none."""

    async def go():
        client = AsyncModbusTlsClient("127.0.0.1", port=port, sslctx=ctx, timeout=1.0, retries=0,
                                      reconnect_delay=0, reconnect_delay_max=0)
        try:
            if not await client.connect():
                return "no connection"
            try:
                rr = await client.read_input_registers(0, count=4, device_id=UNIT)
            except ModbusException as exc:
                return f"no answer: {exc}"
            return "exception answer" if rr.isError() else list(rr.registers)
        finally:
            client.close()

    return asyncio.run(go())


def driver(port: int, files: dict[str, Path], ca: Path | None = None, server_name: str | None = None,
           timeout_s: float = 2.0) -> ModbusDriver:
    ctx = client_ssl_context(files["cert"], files["key"], ca or files["ca"])
    return ModbusDriver(CODEC, "127.0.0.1", port, UNIT, timeout_s, 1, ctx, server_name)


async def driver_inputs(drv: ModbusDriver) -> dict:
    await drv.connect()
    try:
        return {n: r.value for n, r in (await drv.read_inputs()).items()}
    finally:
        await drv.close()


def no_traceback(proc: Proc) -> None:
    err = proc.stderr()
    assert "Traceback" not in err, err[-3000:]


# ---------------------------------------------------------------- controller and plant over TLS


def test_controller_runs_the_plant_over_tls(procs, pki, scenario, tmp_path):
    plant = tls_plant(procs, pki, scenario)
    cfg = service_toml(tmp_path / "service.toml", tmp_path, plant.modbus_port, tls=pki.controller)
    ctl = procs.controller(cfg, "--scenario", str(scenario))
    assert ctl.wait(120) == 0, ctl.stderr()[-3000:]

    rows = read_cycles(tmp_path / "historian.sqlite")
    assert len(rows) == 30  # 60 s of 2 s cycles
    assert all(r["healthy"] and r["wrote"] and r["link"] == "up" for r in rows), rows[-1]
    st = status(plant)
    assert st["step"] == 30 and st["sim_time_s"] == pytest.approx(60.0)
    assert st["refused_writes"] == 0 and st["heartbeat_accepted"] == rows[-1]["heartbeat"]
    # The write guard saw the TLS connection's peer address: it made it the active controller.
    active = [e for e in st["events"] if e["kind"] == "active_controller" and e["peer"]]
    assert active and active[0]["peer"].startswith("modbus 127.0.0.1:")
    assert "tls_refused" not in st["event_counts"]
    # The step counter read back over TLS, by another verified client (the HMI's certificate).
    values = asyncio.run(driver_inputs(driver(plant.modbus_port, pki.hmi)))
    assert values["step_ack"] == 30 and values["sim_time_s"] == pytest.approx(60.0)
    no_traceback(ctl)
    no_traceback(plant)


def test_tls_writes_keep_the_allowed_writer_rule(procs, pki, scenario, tmp_path):
    """A verified TLS client from outside the allowed writers may read, not write (exception 1, its address logged)."""
    args = [sys.executable, "-m", "plant_sim.process", "--scenario", str(scenario), "--port", "0",
            "--admin-port", "0", "--log-level", "WARNING", "--lockstep", "--allow-writer", "192.0.2.0/24",
            "--tls-cert", str(pki.plant["cert"]), "--tls-key", str(pki.plant["key"]), "--tls-ca", str(pki.ca)]
    plant = Proc(args, tmp_path / "plant.err")
    procs.procs.append(plant)
    plant.admin_port = plant.info["admin"]["port"]
    port = plant.info["modbus"]["port"]
    ctx = client_context(pki.controller, pki.ca)

    async def go():
        client = AsyncModbusTlsClient("127.0.0.1", port=port, sslctx=ctx, timeout=2.0, retries=0,
                                      reconnect_delay=0, reconnect_delay_max=0)
        assert await client.connect()
        try:
            rr = await client.read_input_registers(0, count=4, device_id=UNIT)
            (address, regs), = CODEC.encode_tags("holding_register", {"heartbeat": 7})
            rw = await client.write_registers(address, regs, device_id=UNIT)
            return rr, rw
        finally:
            client.close()

    rr, rw = asyncio.run(go())
    assert not rr.isError() and len(rr.registers) == 4
    assert rw.isError() and rw.exception_code == ILLEGAL_FUNCTION
    st = status(plant)
    assert st["refused_by_reason"]["writer_not_allowed"] == 1 and st["heartbeat_accepted"] is None
    refused = [e for e in st["events"] if e["kind"] == "write_refused"]
    assert refused[0]["peer"].startswith("modbus 127.0.0.1:")  # the peer is known on the TLS connection


# ---------------------------------------------------------------- clients the plant refuses


def test_plain_tcp_client_gets_no_data(procs, pki, scenario):
    plant = tls_plant(procs, pki, scenario)
    # pymodbus' plain Modbus TCP client: the TCP connection opens, no answer ever comes.
    client = ModbusTcpClient("127.0.0.1", port=plant.modbus_port, timeout=1.0, retries=0)
    try:
        assert client.connect()
        try:
            rr = client.read_input_registers(0, count=4, device_id=UNIT)
            got = "exception answer" if rr.isError() else rr.registers
        except ModbusException as exc:
            got = f"no answer: {exc}"
    finally:
        client.close()
    assert isinstance(got, str), got
    refusal(plant, "not a TLS client")
    # A raw Modbus request on a socket: the plant closes it; nothing that comes back is a Modbus answer.
    with socket.create_connection(("127.0.0.1", plant.modbus_port), timeout=10.0) as sock:
        sock.sendall(bytes.fromhex("1234 0000 0006 01 04 0000 0004".replace(" ", "")))
        got = b""
        try:
            while chunk := sock.recv(4096):
                got += chunk
        except ConnectionResetError:
            pass
    assert not got.startswith(bytes.fromhex("12340000")), got
    assert got == b"" or got[0] == 0x15, got  # at most a TLS alert record
    assert status(plant)["modbus_connections"] == 0


@pytest.mark.parametrize("version", [ssl.TLSVersion.TLSv1_2, ssl.TLSVersion.TLSv1_3], ids=["tls1.2", "tls1.3"])
def test_client_certificate_from_another_ca_is_refused(procs, pki, scenario, version):
    plant = tls_plant(procs, pki, scenario)
    got = read_over_tls(plant.modbus_port, client_context(pki.intruder, pki.ca, version))
    assert isinstance(got, str), got  # no registers
    refusal(plant, "client certificate verify failed")
    assert status(plant)["modbus_connections"] == 0


@pytest.mark.parametrize("version", [ssl.TLSVersion.TLSv1_2, ssl.TLSVersion.TLSv1_3], ids=["tls1.2", "tls1.3"])
def test_client_without_a_certificate_is_refused(procs, pki, scenario, version):
    plant = tls_plant(procs, pki, scenario)
    got = read_over_tls(plant.modbus_port, client_context(None, pki.ca, version))
    assert isinstance(got, str), got
    refusal(plant, "PEER_DID_NOT_RETURN_A_CERTIFICATE")
    assert status(plant)["modbus_connections"] == 0


def test_allowed_clients_and_roles(procs, pki, scenario):
    plant = tls_plant(procs, pki, scenario, allowed_clients=["controller-1"], allowed_roles=["operator"])
    assert plant.info["modbus"]["tls"]["allowed_clients"] == ["controller-1"]
    port = plant.modbus_port
    assert isinstance(read_over_tls(port, client_context(pki.controller, pki.ca)), list)
    assert isinstance(read_over_tls(port, client_context(pki.hmi, pki.ca)), str)
    event = refusal(plant, "subject CN 'hmi-1' is not among the allowed clients")
    assert event["detail"]["subject_cn"] == "hmi-1"
    assert isinstance(read_over_tls(port, client_context(pki.viewer, pki.ca)), str)
    events = wait_until(lambda: [e for e in tls_events(plant) if "role" in e["detail"]["reason"]], 20.0,
                        what="the role refusal")
    assert "role 'viewer' is not among the allowed roles" in events[0]["detail"]["reason"]
    assert events[0]["detail"]["role"] == "viewer"


def test_refused_connections_leave_nothing_behind(pki):
    """The real TLS face in-process: refused clients get no request handler, a silent one is dropped at the
    handshake timeout, refusals are counted each but logged once per host and reason; a good client still reads."""

    async def no_commands(changes, source):
        return None

    async def go():
        events = EventLog(None, lambda: 0.0)
        tls = TlsServerConfig(str(pki.plant["cert"]), str(pki.plant["key"]), str(pki.ca), handshake_timeout_s=2.0)
        server = ModbusPlcServer(CODEC, no_commands, {}, CommFaults(), WriteGuard(["127.0.0.1"], events),
                                 "127.0.0.1", 0, tls)
        _, port = await server.start()
        try:
            for _ in range(5):  # no client certificate
                got = await asyncio.to_thread(read_over_tls, port, client_context(None, pki.ca))
                assert isinstance(got, str), got
            silent = socket.create_connection(("127.0.0.1", port))  # connects, never says hello
            try:
                await wait_for(lambda: any("longer than" in e["detail"]["reason"] for e in events.recent()),
                               "the silent client's handshake timeout")
            finally:
                silent.close()
            got = await asyncio.to_thread(read_over_tls, port, client_context(pki.hmi, pki.ca))
            assert isinstance(got, list) and len(got) == 4, got
            await wait_for(lambda: not server._server.active_connections, "the good client's handler to go")
            assert server._server.pending == set()
            assert server.tls_refusals >= 6  # five without a certificate (pymodbus may retry), one silent
            kinds = [(e["kind"], e["detail"]["reason"].split(":")[0]) for e in events.recent()]
            assert kinds.count(("tls_refused", "TLS handshake failed")) == 2, kinds  # no certificate; timeout
        finally:
            await server.stop()

    asyncio.run(go())


async def wait_for(predicate, what: str, timeout_s: float = 20.0) -> None:
    """``wait_until`` for code on the event loop."""
    deadline = asyncio.get_running_loop().time() + timeout_s
    while not predicate():
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.02)


def test_role_extension_is_read_from_the_certificate(pki):
    der = x509.load_pem_x509_certificate(pki.controller["cert"].read_bytes()).public_bytes(serialization.Encoding.DER)
    assert certificate_role(der) == "operator"
    der = x509.load_pem_x509_certificate(pki.hmi["cert"].read_bytes()).public_bytes(serialization.Encoding.DER)
    assert certificate_role(der) is None


# ---------------------------------------------------------------- the controller's side


def test_driver_verifies_the_plant_and_names_the_failure(procs, pki, scenario):
    plant = tls_plant(procs, pki, scenario)
    port = plant.modbus_port
    values = asyncio.run(driver_inputs(driver(port, pki.controller, server_name="localhost")))
    assert values["step_ack"] == 0

    def failure(drv: ModbusDriver) -> LinkError:
        with pytest.raises(LinkError) as err:
            asyncio.run(driver_inputs(drv))
        assert err.value.category == "connection"
        return err.value

    # The plant's certificate is not signed by the configured CA.
    assert "certificate verify failed" in str(failure(driver(port, pki.controller, ca=pki.other_ca)))
    # It is, but not for this name.
    err = failure(driver(port, pki.controller, server_name="plant.example"))
    assert "certificate verify failed" in str(err) and "mismatch" in str(err)
    # The plant refuses the controller's certificate (signed by another CA): with TLS 1.3 only after the
    # client's side of the handshake, so the driver sees the connection closed before the first answer.
    assert "closed the TLS connection" in str(failure(driver(port, {**pki.intruder, "ca": pki.ca})))
    no_traceback(plant)
    # A plant without TLS does not answer the ClientHello.
    plain = procs.plant(scenario, name="plain-plant")
    assert "tls" not in plain.info["modbus"]
    assert "no TCP connection and TLS handshake" in str(failure(driver(plain.modbus_port, pki.controller,
                                                                       timeout_s=0.25)))


def test_abort_resets_a_tls_connection(pki):
    """``abort()`` on TLS: a TCP reset, no close_notify; ``close()`` is the graceful TLS close (for contrast)."""
    server_ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    server_ctx.load_cert_chain(pki.plant["cert"], pki.plant["key"])
    server_ctx.load_verify_locations(pki.ca)
    server_ctx.verify_mode = ssl.CERT_REQUIRED
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    seen: list[str] = []
    handshake_done = threading.Event()

    def serve(n: int) -> None:
        for _ in range(n):
            raw, _ = listener.accept()
            with server_ctx.wrap_socket(raw, server_side=True) as conn:
                handshake_done.set()  # the server's last handshake bytes (its session tickets) are sent
                # After the handshake, look at what comes first on the TCP level (a peek), then on the TLS level.
                plain = socket.socket(fileno=os.dup(conn.fileno()))
                try:
                    first = plain.recv(4096, socket.MSG_PEEK)
                except ConnectionResetError:
                    seen.append("reset")
                    continue
                finally:
                    plain.close()
                if not first:
                    seen.append("FIN without close_notify")
                    continue
                try:
                    seen.append("close_notify" if conn.recv(100) == b"" else "data")
                except ssl.SSLError as exc:
                    seen.append(f"TLS error {exc.reason}")

    thread = threading.Thread(target=serve, args=(2,), daemon=True)
    thread.start()

    async def go(abort: bool):
        drv = driver(port, pki.controller)
        await drv.connect()
        assert drv.connected
        assert await asyncio.to_thread(handshake_done.wait, 20.0)
        handshake_done.clear()
        await (drv.abort() if abort else drv.close())
        assert not drv.connected

    try:
        asyncio.run(go(abort=True))
        wait_until(lambda: len(seen) == 1, 20.0, what="the server to see the abort")
        asyncio.run(go(abort=False))
        thread.join(20.0)
    finally:
        listener.close()
    assert seen == ["reset", "close_notify"]


class Relay:
    """A TCP relay in front of the plant that counts the connections it forwards (real sockets, both ways)."""

    def __init__(self, target_port: int):
        self.target_port = target_port
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.accepted = 0
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                a, _ = self.listener.accept()
            except OSError:
                return
            self.accepted += 1
            b = socket.create_connection(("127.0.0.1", self.target_port))
            for src, dst in ((a, b), (b, a)):
                threading.Thread(target=self._pump, args=(src, dst), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def close(self) -> None:
        self.listener.close()


def test_controller_with_the_wrong_ca_logs_the_reason_once_and_retries(procs, pki, scenario, tmp_path):
    plant = tls_plant(procs, pki, scenario)
    relay = Relay(plant.modbus_port)  # counts the controller's attempts
    try:
        cfg = service_toml(tmp_path / "service.toml", tmp_path, relay.port, tls={**pki.controller, "ca": pki.other_ca})
        ctl = procs.controller(cfg)

        def tls_lines() -> list[dict]:
            lines = [json.loads(x) for x in ctl.stderr().splitlines() if x.startswith("{")]
            return [x for x in lines if "TLS handshake" in x.get("msg", "")]

        wait_until(tls_lines, 30.0, what="the controller's TLS error line")
        first = relay.accepted
        wait_until(lambda: relay.accepted >= first + 3, 60.0, what="three more connection attempts")
        assert ctl.alive
        lines = tls_lines()
        assert len(lines) == 1, lines  # once, however often it retries
        assert "certificate verify failed" in lines[0]["msg"] and lines[0]["level"] == "ERROR"
        assert "plant.tls.ca" in lines[0]["msg"]
        no_traceback(ctl)
        # Nothing reached the plant's Modbus side; the plant refused the handshakes too.
        assert status(plant)["step"] == 0 and status(plant)["modbus_connections"] == 0
        refusal(plant, "TLS handshake failed")
    finally:
        relay.close()


# ---------------------------------------------------------------- configuration errors


def test_missing_or_unusable_files_are_config_errors_naming_the_field(pki, tmp_path):
    missing = tmp_path / "nope.crt"
    good = {k: str(v) for k, v in pki.controller.items()}
    with pytest.raises(ConfigError, match=r"plant\.tls\.cert = '.*nope\.crt'.*does not exist"):
        load_service_config(None, {"plant.tls": {**good, "cert": str(missing)}})
    with pytest.raises(ConfigError, match=r"plant\.tls\.key.*Field required"):
        load_service_config(None, {"plant.tls": {"cert": good["cert"], "ca": good["ca"]}})
    with pytest.raises(ConfigError, match=r"plant\.tls\.ciphers"):
        load_service_config(None, {"plant.tls": {**good, "ciphers": "ALL"}})
    assert load_service_config(None, {"plant.tls": good}).plant.tls.server_name is None
    cfg = tmp_path / "service.toml"
    cfg.write_text(f'[plant]\ntls = {{ cert = "{missing}", key = "{pki.controller["key"]}", ca = "{pki.ca}" }}\n')
    out = subprocess.run([sys.executable, "-m", "controller.service.main", "--config", str(cfg)],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 2 and "plant.tls.cert" in out.stderr and str(missing) in out.stderr, out.stderr
    assert "Traceback" not in out.stderr
    # The same key from the command line, and an encrypted key, which the service could not read unattended.
    out = subprocess.run([sys.executable, "-m", "controller.service.main", "--plant-tls-cert",
                          str(pki.encrypted["cert"]), "--plant-tls-key", str(pki.encrypted["key"]),
                          "--plant-tls-ca", str(pki.ca), "--metrics-port", "0"],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 2 and "plant.tls.key" in out.stderr and "encrypted" in out.stderr, out.stderr
    assert "Traceback" not in out.stderr


def test_plant_tls_options_are_checked(pki, tmp_path):
    base = [sys.executable, "-m", "plant_sim.process", "--port", "0", "--admin-port", "0"]
    missing = tmp_path / "nope.key"
    cases = [
        (["--tls-cert", str(pki.plant["cert"]), "--tls-key", str(missing), "--tls-ca", str(pki.ca)],
         f"--tls-key {missing}: no such file"),
        (["--tls-cert", str(pki.plant["cert"]), "--tls-ca", str(pki.ca)], "given without --tls-key"),
        (["--tls-cert", str(pki.plant["cert"]), "--tls-key", str(pki.hmi["key"]), "--tls-ca", str(pki.ca)],
         "cannot load the certificate and its key"),
        (["--tls-allowed-client", "controller-1"], "need --tls-cert"),
    ]
    for extra, expected in cases:
        out = subprocess.run(base + extra, capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert out.returncode == 2 and expected in out.stderr, (extra, out.stderr)
        assert "Traceback" not in out.stderr
