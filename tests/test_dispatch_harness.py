"""Test rig of the dispatch server: a real control core on the lumped plant, stepped in-process.

Imported by the other ``test_dispatch_*`` modules (pytest puts ``tests/`` on
the path); its own tests check the rig itself. The cycle is the service's:
``handle.apply_pending``, sensors and station PLC states, ``core.step``, the PLCs' command
scan and the plant step (as ``oilpipe.study``),
``handle.publish``, the operator desk's alarms and snapshot, ``server.publish``,
on a simulated clock (2 s a cycle) that runs as fast as asked. In the service
the desk and the server are in two processes joined by the channel; here the
server's commands reach the desk directly (``Rig.request``). Clients are real
asyncua clients over 127.0.0.1 with certificates made here, in ``tmp_path``.
"""

from __future__ import annotations

import asyncio
import socket
from dataclasses import dataclass
from pathlib import Path

from asyncua import Client, ua
from asyncua.crypto import cert_gen, security_policies
from asyncua.ua.uaerrors import UaError, UaStatusCodeError
from cryptography import x509
from cryptography.hazmat.primitives.serialization import Encoding
from cryptography.x509.oid import ExtendedKeyUsageOID

from controller.core import ControlCore, CycleResult
from controller.modes import Mode
from controller.service.dispatch.config import DispatchConfig, load_dispatch_config
from controller.service.dispatch.desk import OperatorDesk
from controller.service.dispatch.server import DispatchServer
from controller.service.dispatch.users import UserRecord, hash_password, write_users
from controller.service.handle import ControllerHandle
from controller.settings import ControllerSettings
from oilline.config import PlantConfig
from oilline.hydraulics.line import Line
from oilline.hydraulics.steady import steady_flow, steady_point_for_flow
from oilline.scenarios import NoiseConfig
from oilline.signals import measurement_names
from oilpipe.study import station_states
from plant_sim.plants import make_plant
from plant_sim.plc import (
    StationCommand,
    StationPlcs,
    SupervisorCommands,
    load_plc_config,
    station_inputs,
    step_with_plcs,
)
from plant_sim.sensors import Sensors, true_signals

PASSWORDS = {"vera": "viewer-password-1", "otto": "operator-password-1", "erik": "engineer-password-1"}
ROLES = {"vera": "viewer", "otto": "operator", "erik": "engineer"}
CLIENT_URI = "urn:oilpipe:test:client"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_client_certificate(directory: Path, name: str, uri: str = CLIENT_URI, days: int = 30) -> tuple[Path, Path]:
    """A self-signed client application certificate (DER) and key (PEM)."""
    directory.mkdir(parents=True, exist_ok=True)
    key = cert_gen.generate_private_key()
    cert = cert_gen.generate_self_signed_app_certificate(
        key, name, {}, [x509.UniformResourceIdentifier(uri), x509.DNSName(socket.gethostname())],
        extended=[ExtendedKeyUsageOID.CLIENT_AUTH], days=days)
    cert_path, key_path = directory / f"{name}.der", directory / f"{name}.pem"
    cert_path.write_bytes(cert.public_bytes(Encoding.DER))
    key_path.write_bytes(cert_gen.dump_private_key_as_pem(key))
    return cert_path, key_path


@dataclass
class Pki:
    root: Path
    client_cert: Path
    client_key: Path
    rogue_cert: Path
    rogue_key: Path

    @property
    def server_cert(self) -> Path:
        return self.root / "server_cert.der"


def make_pki(root: Path) -> Pki:
    """Trusted client certificate in ``trusted/``; a second one, never trusted."""
    cert, key = make_client_certificate(root / "clients", "dispatch-client")
    rogue_cert, rogue_key = make_client_certificate(root / "clients", "rogue-client")
    (root / "trusted").mkdir(parents=True, exist_ok=True)
    (root / "trusted" / "dispatch-client.der").write_bytes(cert.read_bytes())
    return Pki(root, cert, key, rogue_cert, rogue_key)


def write_test_users(path: Path) -> None:
    write_users(path, {n: UserRecord(n, ROLES[n], hash_password(pw)) for n, pw in PASSWORDS.items()})


def rig_config(tmp: Path, port: int, **overrides) -> DispatchConfig:
    """The repository's config/dispatch.toml with paths in ``tmp`` and a loopback port."""
    base = load_dispatch_config()
    sec = base.security.model_copy(update={
        "certificate": tmp / "pki" / "server_cert.der", "private_key": tmp / "pki" / "server_key.pem",
        "trusted_dir": tmp / "pki" / "trusted", "crl_dir": tmp / "pki" / "crl",
        "rejected_dir": tmp / "pki" / "rejected", "users_file": tmp / "pki" / "users.toml",
        **overrides.pop("security", {}),
    })
    hist = base.history.model_copy(update={"database": tmp / "data" / "history.sqlite", **overrides.pop("history", {})})
    cmds = base.commands.model_copy(update=overrides.pop("commands", {}))
    alarms = base.alarms.model_copy(update=overrides.pop("alarms", {}))
    limits = base.limits.model_copy(update=overrides.pop("limits", {}))
    return base.model_copy(update={"endpoint": f"opc.tcp://127.0.0.1:{port}/oilpipe/controller",
                                   "security": sec, "history": hist, "commands": cmds, "alarms": alarms,
                                   "limits": limits, **overrides})


class Rig:
    """Plant, instruments, core, handle and dispatch server: the service's cycle, stepped on demand."""

    def __init__(self, tmp: Path, *, setpoint: float = 0.55, running: bool = True, startup_s: float = 120.0,
                 cycle_s: float = 2.0, operating: str = "pid", config: DispatchConfig | None = None,
                 noise: NoiseConfig | None = None, **cfg):
        self.tmp = tmp
        self.plant_cfg = PlantConfig()
        self.cycle_s = cycle_s
        self.pki = make_pki(tmp / "pki")
        write_test_users(tmp / "pki" / "users.toml")
        self.port = free_port()
        self.config = config or rig_config(tmp, self.port, **cfg)
        settings = ControllerSettings()
        self.core = ControlCore(self.plant_cfg, settings, cycle_s, setpoint, startup_s, operating=operating)
        line = Line.from_config(self.plant_cfg)
        nu = self.plant_cfg.pipeline.viscosity_m2_s
        if running:
            point = steady_point_for_flow(line, setpoint, nu, settings.split.rule, settings.split.suction_margin_bar)
            self.plant = make_plant(self.plant_cfg, flow_m3_s=steady_flow(line, point.speeds, nu), speeds=point.speeds)
            self.core.take_over(point.speeds, (True, True), Mode.AUTO, 0.0)
        else:
            self.plant = make_plant(self.plant_cfg)
        self.plant.set_viscosity(nu)
        self.nu = nu
        out = self.plant.outputs
        # The station PLCs stand between the core and the drives, as in the study and the plant process.
        self.plcs = StationPlcs(load_plc_config(), self.plant_cfg, tuple(out.running), tuple(out.speeds))
        self.heartbeat = 0
        self.sensors = Sensors(noise or NoiseConfig(seed=7), measurement_names(self.plant_cfg.pipeline))
        self.handle = ControllerHandle(self.core)
        self.t = 0.0
        self.events: list = []
        """The historian events the desk raised (alarm changes, acknowledgements)."""
        self.desk = OperatorDesk(self.core, self.handle, self.plant_cfg, self.config, lambda: self.t,
                                 self.events.append)
        self.server = DispatchServer(self.request, self.plant_cfg, self.config, self.desk.static())
        self.handle.add_audit_listener(self.server.audit.append)
        self.out = self.plant.outputs
        self.results: list[CycleResult] = []
        self._loop_task: asyncio.Task | None = None

    @property
    def url(self) -> str:
        return self.server.endpoint_url

    async def start(self) -> Rig:
        await self.server.start()
        await self.step()
        return self

    async def step(self, n: int = 1) -> CycleResult:
        res = None
        for _ in range(n):
            self.handle.apply_pending(self.t, self.cycle_s)
            readings = self.sensors.read(true_signals(self.out, self.plant_cfg.pipeline), self.t)
            readings |= station_states(self.plcs, self.plant_cfg)
            res = self.core.step(readings, self.t)
            self.heartbeat += 1
            commands = SupervisorCommands(heartbeat=self.heartbeat, stations=tuple(
                StationCommand(run=r, speed_setpoint=v) for r, v in zip(res.run, res.speeds, strict=True)))
            self.out = step_with_plcs(self.plant, self.plcs, commands, self.cycle_s, self.nu)
            self.plcs.scan_interlocks(self.out.time_s, self.cycle_s, station_inputs(self.out))
            self.handle.publish(res, overrun=False)
            self.desk.publish(res, self.events)
            await self.server.publish(self.desk.snapshot(self.handle.cycle_count, res))
            self.results.append(res)
            self.t += self.cycle_s
        assert res is not None
        return res

    async def run_until(self, predicate, max_cycles: int, yield_every: int = 10) -> CycleResult:
        """Step until ``predicate(result)``; yields to the loop so clients get their notifications."""
        for k in range(max_cycles):
            res = await self.step()
            if predicate(res):
                return res
            if k % yield_every == 0:
                await asyncio.sleep(0)
        raise AssertionError(f"condition not reached in {max_cycles} cycles (mode {self.core.modes.mode})")

    async def request(self, doc: dict) -> dict:
        """What the channel does in the service: the command to the desk, its answer back."""
        return self.desk.execute(doc)

    async def publish_again(self, link_up: bool) -> None:
        """What the service does without a fresh result: the last one again, with its view of the link."""
        self.desk.set_plant_link(link_up)
        self.desk.publish(None, self.events)
        snap = self.desk.snapshot(self.handle.cycle_count, None)
        await self.server.publish(snap)

    def run_in_background(self, period_s: float) -> None:
        """Cycle every ``period_s`` of wall time (the simulated clock still advances cycle_s a cycle)."""
        async def loop() -> None:
            loop_ = asyncio.get_running_loop()
            deadline = loop_.time()
            while True:
                await self.step()
                deadline += period_s
                await asyncio.sleep(max(0.0, deadline - loop_.time()))
        self._loop_task = asyncio.create_task(loop())

    async def stop(self) -> None:
        if self._loop_task is not None:
            self._loop_task.cancel()
            try:
                await self._loop_task
            except asyncio.CancelledError:
                pass
        await self.server.stop()


def bind_source(client: Client, source: str) -> Client:
    """Make the client connect from ``source`` (any 127.x.y.z is this machine): one client address of many."""
    from asyncua.client.ua_client import UaClientState

    uac = client.uaclient

    async def connect_socket(host: str, port: int) -> None:
        uac._set_state(UaClientState.CONNECTING)
        try:
            await asyncio.wait_for(asyncio.get_running_loop().create_connection(
                uac._make_protocol, host, port, local_addr=(source, 0)), uac._timeout)
        except BaseException:
            uac._set_state(UaClientState.DISCONNECTED)
            raise
        uac._set_state(UaClientState.SOCKET_OPEN)

    uac.connect_socket = connect_socket
    return client


async def connect(rig: Rig, user: str | None, password: str | None = None, *,
                  cert: Path | None = None, key: Path | None = None,
                  policy=security_policies.SecurityPolicyBasic256Sha256,
                  mode: ua.MessageSecurityMode = ua.MessageSecurityMode.SignAndEncrypt,
                  timeout: float = 10.0, source: str | None = None) -> Client:
    client = Client(rig.url, timeout=timeout)
    if source is not None:
        bind_source(client, source)
    client.application_uri = CLIENT_URI
    await client.set_security(policy, str(cert or rig.pki.client_cert), str(key or rig.pki.client_key),
                              server_certificate=str(rig.pki.server_cert), mode=mode)
    if user is not None:
        client.set_user(user)
        client.set_password(password if password is not None else PASSWORDS[user])
    await client.connect()
    return client


async def sign_in_outcome(coro) -> int | str:
    """The status code (or error text) a refused connection ends with, or "signed in" (then disconnected)."""
    try:
        client = await coro
    except UaStatusCodeError as exc:
        return exc.code
    except (TimeoutError, UaError, OSError) as exc:
        return type(exc).__name__
    await client.disconnect()
    return "signed in"


async def pipeline_node(client: Client, path: str):
    ns = await client.get_namespace_index("urn:oilpipe:controller")
    parts = ["0:Objects", f"{ns}:Pipeline"] + [f"{ns}:{p}" for p in path.split("/") if p]
    return await client.nodes.root.get_child(parts)


# The rig's own check --------------------------------------------------------------------------
def test_rig_holds_the_operating_point_and_publishes(tmp_path):
    async def main():
        rig = await Rig(tmp_path).start()
        try:
            res = await rig.step(30)
            assert res.mode == Mode.AUTO
            assert abs(rig.out.flow_m3_s - 0.55) < 0.01
            assert rig.handle.cycle_count == 31
            c = await connect(rig, "vera")
            try:
                flow = await (await pipeline_node(c, "Flow")).read_value()
                assert abs(flow - res.pv.flow_m3_s) < 1e-12
                assert await (await pipeline_node(c, "CycleCount")).read_value() == 31
            finally:
                await c.disconnect()
        finally:
            await rig.stop()
    asyncio.run(main())
