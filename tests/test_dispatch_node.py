"""The address space seen by node-opcua (npm registry), a client that shares nothing with our stack.

``npm install`` runs in ``tests/node`` (cache ``tests/node/.npm-cache``,
both ignored by git; a no-op once installed), then ``node check.mjs``
connects with Basic256Sha256 / SignAndEncrypt, a client certificate our
server trusts, trusting only our server's certificate itself, and reports
what it browsed, read, wrote and called.
"""

from __future__ import annotations

import asyncio
import json
import shutil
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives.serialization import Encoding
from test_dispatch_harness import CLIENT_URI, PASSWORDS, Rig

NODE_DIR = Path(__file__).parent / "node"

REQUIRED = [
    "FlowSetpoint", "ControlState", "OperationMode", "Flow", "FlowEstimate", "DisturbanceEstimate",
    "ModelParameterA", "SetpointReachable", "FallbackReason", "CycleCount", "CycleOverruns", "LastCycleMs",
    "SolverStatus", "Start", "Stop", "SetMode", "AcknowledgeAll", "Stations", "Alarms", "Tuning",
]
STATION = ["SpeedCommand", "ManualSpeed", "SuctionPressure", "DischargePressure", "Running"]


async def run(*cmd: str, cwd: Path, timeout: float) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(*cmd, cwd=cwd, stdout=asyncio.subprocess.PIPE,
                                                stderr=asyncio.subprocess.PIPE)
    try:
        out, err = await asyncio.wait_for(proc.communicate(), timeout)
    except TimeoutError:
        proc.kill()
        await proc.wait()
        raise
    return proc.returncode, out.decode(), err.decode()


def test_node_opcua_browses_units_and_refused_writes(tmp_path):
    npm, node = shutil.which("npm"), shutil.which("node")
    assert npm and node, "node and npm are part of the test environment"

    async def main():
        # dp margin 10 bar: NPS1's differential alarm is active at the operating point (a condition to ack).
        rig = await Rig(tmp_path, alarms={"dp_margin_bar": 10.0}).start()
        rig.run_in_background(0.1)  # the cycle goes on while the other client works
        try:
            code, out, err = await run(npm, "install", "--cache", str(NODE_DIR / ".npm-cache"), "--no-audit",
                                       "--no-fund", "--loglevel=error", cwd=NODE_DIR, timeout=300)
            assert code == 0, err
            pem_dir = tmp_path / "node-client"
            pem_dir.mkdir()
            cert = x509.load_der_x509_certificate(rig.pki.client_cert.read_bytes())
            (pem_dir / "cert.pem").write_bytes(cert.public_bytes(Encoding.PEM))
            cfg = {
                "url": rig.url, "applicationUri": CLIENT_URI,
                "certificateFile": str(pem_dir / "cert.pem"), "privateKeyFile": str(rig.pki.client_key),
                "serverCertificate": str(rig.pki.server_cert), "pkiDir": str(tmp_path / "node-pki"),
                "operator": {"user": "otto", "password": PASSWORDS["otto"]},
                "viewer": {"user": "vera", "password": PASSWORDS["vera"]},
                "paths": [f"Stations/{s}/{v}" for s in ("NPS1", "NPS2") for v in STATION],
                "activeAlarm": "NPS1DifferentialHigh", "setpoints": [0.57, 0.58],
            }
            code, out, err = await run(node, "check.mjs", json.dumps(cfg), cwd=NODE_DIR, timeout=180)
            return code, out, err
        finally:
            await rig.stop()

    code, out, err = asyncio.run(main())
    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
    assert lines, f"no report from node (exit {code}): {out}\n{err}"
    report = json.loads(lines[-1])
    assert report["ok"], report.get("error")
    assert "None/None" not in report["endpoints"] and "Basic256Sha256/SignAndEncrypt" in report["endpoints"]
    assert report["namespaceIndex"] >= 2
    missing = [n for n in REQUIRED if n not in report["children"]]
    assert not missing, f"missing below Pipeline: {missing}"
    assert all(report["paths"].values()), report["paths"]
    u = report["units"]
    assert u["FlowSetpoint"] == {"displayName": "m³/s", "unitId": 5067091,
                                 "namespaceUri": "http://www.opcfoundation.org/UA/units/un/cefact",
                                 "low": 0.4, "high": 1.2}
    assert u["Flow"]["displayName"] == "m³/s"
    assert u["Stations/NPS1/SpeedCommand"]["unitId"] == 4404786  # C62, "one"
    assert u["Stations/NPS1/SpeedCommand"]["high"] == 1.1
    assert u["Stations/NPS2/DischargePressure"]["displayName"] == "bar"
    assert u["LastCycleMs"]["displayName"] == "ms"
    assert report["writes"] == {"operatorOutOfRange": "BadOutOfRange", "operatorWrongType": "BadTypeMismatch",
                                "operatorFloat": "BadTypeMismatch", "viewer": "BadUserAccessDenied"}
    assert report["setpointAfter"] == report["setpointBefore"]
    assert "BadTooManySessions" in report["secondSession"]  # one session per connection
    assert report["calls"] == {"setModeTurbo": "BadInvalidArgument", "viewerStop": "BadUserAccessDenied"}
    # BuildInfo: the project's name and version from its package metadata; profiles; history capabilities.
    from importlib.metadata import version

    assert report["buildInfo"]["productName"] == "oilpipe"
    assert report["buildInfo"]["softwareVersion"] == version("oilpipe") == report["buildInfo"]["buildNumber"]
    assert report["buildInfo"]["manufacturerName"] == "oilpipe" and report["buildInfo"]["productUri"] == "urn:oilpipe"
    assert "http://opcfoundation.org/UA-Profile/Server/HistoricalRawData" in report["serverProfiles"]
    assert report["historyCapabilities"]["accessHistoryDataCapability"] is True
    assert report["historyCapabilities"]["maxReturnDataValues"] > 0
    # Conditions: real AlarmConditionType subtypes, browsed from Pipeline, acknowledged once with an EventId.
    c = report["conditions"]
    assert "NPS1DifferentialHigh" in c["names"] and "FallbackActive" in c["names"] and len(c["names"]) == 11
    assert set(c["types"]) <= {"ns=0;i=9341", "ns=0;i=10637"}  # ExclusiveLimitAlarmType, OffNormalAlarmType
    assert {"EnabledState", "ActiveState", "AckedState", "Acknowledge", "Retain", "Severity", "HighHighLimit",
            "LimitState"} <= set(c["children"])
    assert c["eventNotifier"] == 1 and c["refresh"] == "Good"
    assert c["event"] == {"retain": True, "acked": False, "active": True}
    assert c["ack"] == "Good" and c["ackAgain"] == "BadConditionBranchAlreadyAcked"
    assert c["ackedAfter"] is True and c["ackEvent"] is True
    # History: both accepted setpoint writes in a time-range HistoryRead, each with its timestamps.
    h = report["history"]
    assert h["writes"] == ["Good", "Good"] and h["status"] == "Good"
    written = [v for v in h["values"] if v["value"] in (0.57, 0.58)]
    assert [v["value"] for v in written] == [0.57, 0.58], h["values"]
    assert all(v["source"] and v["server"] and v["status"] == "Good" for v in written)
