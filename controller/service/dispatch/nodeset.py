"""Export the dispatch server's information model as a NodeSet2 XML file an integrator can import.

``oilpipe dispatch nodeset [--out FILE] [--config config/dispatch.toml]
[--service-config config/service.toml] [--values]`` builds the address space
exactly as the dispatch process does (the same plant, tag table, controller
and dispatch configs), without a network, certificates or history, and
writes every node of the namespace ``urn:oilpipe:controller`` (Pipeline,
its variables with their EURange and EngineeringUnits, the methods, the
alarm conditions with their states) in the OPC UA NodeSet2 format
(``UANodeSet``, schema ``http://opcfoundation.org/UA/2011/03/UANodeSet.xsd``),
plus a ``Models`` entry naming the model and the package's version. The
file is valid against the published UANodeSet schema (checked in
``tests/test_dispatch_nodeset.py``).

This module offers ``add_arguments(parser)`` and ``run(args) -> int`` for
the command line (``oilpipe.cli`` wires ``oilpipe dispatch nodeset``), and
``python -m controller.service.dispatch.nodeset`` runs it too.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
import tempfile
import xml.etree.ElementTree as Et
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

__all__ = ["add_arguments", "run", "main", "export_nodeset", "NODESET_NS"]

log = logging.getLogger(__name__)

NODESET_NS = "http://opcfoundation.org/UA/2011/03/UANodeSet.xsd"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("oilpipe-dispatch.NodeSet2.xml"),
                        help="file to write (default: oilpipe-dispatch.NodeSet2.xml)")
    parser.add_argument("--config", type=Path, default=None,
                        help="dispatch config (default: the service config's dispatch.config, then config/dispatch.toml)")
    parser.add_argument("--service-config", type=Path, default=None,
                        help="service config for the plant, tag table and controller (default: config/service.toml)")
    parser.add_argument("--values", action="store_true",
                        help="also export the current values (initial ones: no cycle has run)")


def _static(service_config: Any) -> tuple[Any, dict[str, Any]]:
    """The plant config and the desk's static part, as the service would build them."""
    from controller.core import ControlCore
    from controller.service.dispatch.config import DispatchConfig
    from controller.service.dispatch.desk import OperatorDesk
    from controller.service.handle import ControllerHandle
    from controller.settings import load_controller_settings
    from oilline.config import load_plant_config
    from oilline.tagcodec import TagCodec
    from oilline.tags import load_tag_table

    ctl = service_config.control
    plant = load_plant_config(ctl.plant_config)
    settings = load_controller_settings(ctl.controller_config)
    table = load_tag_table(ctl.tags)
    codec = TagCodec(table)
    ranges = {t.name: codec.bands[t.name] for t in table.measurements}
    core = ControlCore(plant, settings, service_config.cycle.cycle_s, ctl.setpoint_m3_s, ctl.startup_s,
                       operating=ctl.operating_controller, ranges=ranges)
    desk = OperatorDesk(core, ControllerHandle(core), plant, DispatchConfig(), lambda: 0.0, lambda e: None)
    return plant, desk.static()


async def export_nodeset(out: Path, dispatch_config: Any, plant: Any, static: dict[str, Any],
                         values: bool = False) -> int:
    """Build the address space without a network and write the namespace's nodes; the number of nodes."""
    from asyncua.common.ua_utils import get_nodes_of_namespace
    from asyncua.common.xmlexporter import XmlExporter

    from controller.service.dispatch.config import NAMESPACE_URI
    from controller.service.dispatch.server import DispatchServer, build_info

    async def nobody(doc: dict[str, Any]) -> dict[str, Any]:
        return {"code": "BadInvalidState"}

    with tempfile.TemporaryDirectory() as tmp:
        # No certificate, users or trust store are read: the model only.
        sec = dispatch_config.security.model_copy(update={
            "trusted_dir": Path(tmp) / "trusted", "crl_dir": Path(tmp) / "crl", "rejected_dir": None,
            "users_file": Path(tmp) / "users.toml"})
        cfg = dispatch_config.model_copy(update={"security": sec})
        server = DispatchServer(nobody, plant, cfg, static)
        await server.build(listen=False)
        assert server.server is not None
        try:
            nodes = await get_nodes_of_namespace(server.server, [NAMESPACE_URI])
            exp = XmlExporter(server.server, export_values=values)
            await exp.build_etree(nodes)
            out.parent.mkdir(parents=True, exist_ok=True)
            await exp.write_xml(str(out))
        finally:
            await server.server.iserver.stop()
            server.pool.close()
    _add_model(out, build_info())
    return len(nodes)


def _add_model(path: Path, info: dict[str, Any]) -> None:
    """The ``Models`` element: the model URI, the package's version, the export date, the UA model it needs."""
    from controller.service.dispatch.config import NAMESPACE_URI

    Et.register_namespace("", NODESET_NS)
    for prefix, uri in (("uax", "http://opcfoundation.org/UA/2008/02/Types.xsd"),
                        ("xsi", "http://www.w3.org/2001/XMLSchema-instance"),
                        ("xsd", "http://www.w3.org/2001/XMLSchema")):
        Et.register_namespace(prefix, uri)
    tree = Et.parse(path)
    root = tree.getroot()
    q = f"{{{NODESET_NS}}}"
    for old in root.findall(q + "Models"):
        root.remove(old)
    models = Et.Element(q + "Models")
    model = Et.SubElement(models, q + "Model", {
        "ModelUri": NAMESPACE_URI, "Version": str(info["software_version"]),
        "PublicationDate": datetime.now(UTC).replace(microsecond=0).strftime("%Y-%m-%dT%H:%M:%SZ")})
    Et.SubElement(model, q + "RequiredModel", {"ModelUri": "http://opcfoundation.org/UA/", "Version": "1.05.02",
                                                "PublicationDate": "2022-11-01T00:00:00Z"})
    # Models comes right after NamespaceUris / ServerUris (the schema's sequence).
    pos = 0
    for i, child in enumerate(list(root)):
        if child.tag in (q + "NamespaceUris", q + "ServerUris"):
            pos = i + 1
    root.insert(pos, models)
    Et.indent(tree, space="  ")
    tree.write(path, encoding="utf-8", xml_declaration=True)


def run(args: argparse.Namespace) -> int:
    from controller.service.config import load_service_config
    from controller.service.dispatch.config import load_dispatch_config
    from oilline.config import ConfigError, default_config_dir

    logging.getLogger("asyncua").setLevel(logging.ERROR)
    logging.getLogger("controller.service.dispatch.users").setLevel(logging.ERROR)  # no users file needed
    try:
        svc_path = args.service_config
        if svc_path is None and (default_config_dir() / "service.toml").exists():
            svc_path = default_config_dir() / "service.toml"
        service = load_service_config(svc_path)
        dcfg = load_dispatch_config(args.config or service.dispatch.config)
        plant, static = _static(service)
    except ConfigError as exc:
        print(f"dispatch nodeset: {exc}", file=sys.stderr)
        return 2
    n = asyncio.run(export_nodeset(args.out, dcfg, plant, static, args.values))
    print(f"{n} nodes of urn:oilpipe:controller written to {args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="oilpipe dispatch nodeset", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
