"""The information model exported as NodeSet2 XML: valid against the published schema, and importable.

``python -m controller.service.dispatch.nodeset`` (``oilpipe dispatch nodeset``) builds the address
space without a network and writes the namespace ``urn:oilpipe:controller``. The schema is the OPC
Foundation's ``UANodeSet.xsd`` (``tests/schema/``, with its source and licence).
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
import xml.etree.ElementTree as Et
from pathlib import Path

import xmlschema
from asyncua import Server, ua

from controller.service.dispatch.alarms import alarm_definitions
from controller.service.dispatch.config import NAMESPACE_URI, AlarmConfig
from controller.service.telemetry import package_version
from oilline.config import PlantConfig

ROOT = Path(__file__).resolve().parents[1]
XSD = Path(__file__).parent / "schema" / "UANodeSet.xsd"
NS = {"u": "http://opcfoundation.org/UA/2011/03/UANodeSet.xsd"}


def test_nodeset_export_is_valid_and_importable(tmp_path):
    out = tmp_path / "oilpipe.NodeSet2.xml"
    done = subprocess.run([sys.executable, "-m", "controller.service.dispatch.nodeset", "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "written to" in done.stdout

    schema = xmlschema.XMLSchema(str(XSD))
    errors = list(schema.iter_errors(str(out)))
    assert not errors, errors[:3]

    root = Et.parse(out).getroot()
    assert [u.text for u in root.findall("u:NamespaceUris/u:Uri", NS)] == [NAMESPACE_URI]
    model = root.find("u:Models/u:Model", NS)
    assert model.get("ModelUri") == NAMESPACE_URI and model.get("Version") == package_version()
    nodes = {e.get("NodeId"): e for e in root if e.get("NodeId")}
    pipeline = nodes["ns=1;s=Pipeline"]
    assert pipeline.get("EventNotifier") == "1"
    refs = [(r.get("ReferenceType"), r.get("IsForward", "true"), r.text) for r in pipeline.iter(f"{{{NS['u']}}}Reference")]
    names = [d.name for d in alarm_definitions(PlantConfig(), AlarmConfig())]
    assert sorted(t for k, _, t in refs if k == "HasCondition") == sorted(f"ns=1;s=Pipeline.Alarms.{n}" for n in names)
    assert ("HasNotifier", "false", "i=2253") in refs
    for n in names:
        cond = nodes[f"ns=1;s=Pipeline.Alarms.{n}"]
        tdef = [r.text for r in cond.iter(f"{{{NS['u']}}}Reference") if r.get("ReferenceType") == "HasTypeDefinition"]
        assert tdef[0] in (f"i={ua.ObjectIds.ExclusiveLimitAlarmType}", f"i={ua.ObjectIds.OffNormalAlarmType}")
        for part in ("EnabledState", "ActiveState", "AckedState", "Acknowledge", "ActiveState.Id"):
            assert f"ns=1;s=Pipeline.Alarms.{n}.{part}" in nodes, (n, part)
    sp = nodes["ns=1;s=Pipeline.FlowSetpoint"]
    assert sp.get("DataType") == "Double" and "ns=1;s=Pipeline.FlowSetpoint.EURange" in nodes

    async def import_it() -> list[str]:
        server = Server()
        await server.init()
        try:
            await server.import_xml(str(out))
            idx = await server.get_namespace_index(NAMESPACE_URI)
            node = await server.nodes.objects.get_child([f"{idx}:Pipeline"])
            kids = [(await c.read_browse_name()).Name for c in await node.get_children()]
            cond = await node.get_referenced_nodes(refs=ua.ObjectIds.HasCondition)
            assert len(cond) == len(names)
            return kids
        finally:
            await server.iserver.stop()

    kids = asyncio.run(import_it())
    assert {"FlowSetpoint", "Stations", "Alarms", "Tuning", "Start", "AcknowledgeAll"} <= set(kids)
