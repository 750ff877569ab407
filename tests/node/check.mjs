// Checks the dispatch OPC UA server with node-opcua, a stack that shares nothing with asyncua.
// Usage: node check.mjs '<json>' where json = {url, applicationUri, certificateFile, privateKeyFile,
// serverCertificate, pkiDir, operator: {user, password}, viewer: {user, password}, paths: [...]}.
// Prints one JSON document on stdout: what was found; tests/test_dispatch_node.py judges it.
import { readFileSync } from "node:fs";
import {
    AttributeIds,
    DataType,
    MessageSecurityMode,
    OPCUAClient,
    SecurityPolicy,
    UserTokenType,
    makeBrowsePath,
} from "node-opcua-client";
import { OPCUACertificateManager } from "node-opcua-certificate-manager";

const cfg = JSON.parse(process.argv[2]);
const out = { endpoints: [], children: [], paths: {}, units: {}, writes: {}, calls: {} };

async function session(client, who) {
    return client.createSession({ type: UserTokenType.UserName, userName: who.user, password: who.password });
}

async function resolve(s, ns, path) {
    const rel = "/Objects/" + [`${ns}:Pipeline`, ...path.split("/").filter(Boolean).map((p) => `${ns}:${p}`)].join("/");
    const r = await s.translateBrowsePath(makeBrowsePath("RootFolder", rel));
    return r.statusCode.isGood() ? r.targets[0].targetId : null;
}

async function property(s, nodeId, name) {
    const r = await s.translateBrowsePath(makeBrowsePath(nodeId, `.${name}`));
    if (!r.statusCode.isGood()) return null;
    const dv = await s.read({ nodeId: r.targets[0].targetId, attributeId: AttributeIds.Value });
    return dv.value.value;
}

async function write(s, nodeId, dataType, value) {
    const code = await s.write({ nodeId, attributeId: AttributeIds.Value, value: { value: { dataType, value } } });
    return code.name;
}

const certificateManager = new OPCUACertificateManager({
    rootFolder: cfg.pkiDir,
    automaticallyAcceptUnknownCertificate: false, // the server's certificate must be trusted, not accepted blindly
});
await certificateManager.initialize();
await certificateManager.trustCertificate(readFileSync(cfg.serverCertificate));

const options = {
    applicationName: "oilpipe-node-check",
    applicationUri: cfg.applicationUri,
    securityMode: MessageSecurityMode.SignAndEncrypt,
    securityPolicy: SecurityPolicy.Basic256Sha256,
    certificateFile: cfg.certificateFile,
    privateKeyFile: cfg.privateKeyFile,
    clientCertificateManager: certificateManager,
    endpointMustExist: false,
    connectionStrategy: { maxRetry: 0, initialDelay: 100, maxDelay: 200 },
    requestedSessionTimeout: 60000,
};
const client = OPCUAClient.create(options);
const viewerClient = OPCUAClient.create(options); // one session per connection: the server allows no more

try {
    await client.connect(cfg.url);
    out.endpoints = (await client.getEndpoints()).map((e) => `${e.securityPolicyUri.split("#")[1]}/${MessageSecurityMode[e.securityMode]}`);
    const op = await session(client, cfg.operator);
    const ns = (await op.readNamespaceArray()).indexOf("urn:oilpipe:controller");
    out.namespaceIndex = ns;
    const pipeline = await resolve(op, ns, "");
    const browsed = await op.browse(pipeline.toString());
    out.children = browsed.references.map((r) => r.browseName.name);
    for (const p of cfg.paths) {
        const id = await resolve(op, ns, p);
        out.paths[p] = id ? id.toString() : null;
    }
    for (const p of ["FlowSetpoint", "Flow", "Stations/NPS1/SpeedCommand", "Stations/NPS2/DischargePressure", "LastCycleMs"]) {
        const id = await resolve(op, ns, p);
        const eu = await property(op, id, "EngineeringUnits");
        const range = await property(op, id, "EURange");
        out.units[p] = {
            displayName: eu ? eu.displayName.text : null,
            unitId: eu ? eu.unitId : null,
            namespaceUri: eu ? eu.namespaceUri : null,
            low: range ? range.low : null,
            high: range ? range.high : null,
        };
    }
    const sp = await resolve(op, ns, "FlowSetpoint");
    const before = (await op.read({ nodeId: sp, attributeId: AttributeIds.Value })).value.value;
    out.writes.operatorOutOfRange = await write(op, sp, DataType.Double, 5.0);
    out.writes.operatorWrongType = await write(op, sp, DataType.String, "0.6");
    out.writes.operatorFloat = await write(op, sp, DataType.Float, 0.6);
    out.secondSession = await session(client, cfg.viewer).then(() => "Good", (e) => String(e.message));
    await viewerClient.connect(cfg.url);
    const viewer = await session(viewerClient, cfg.viewer);
    out.writes.viewer = await write(viewer, sp, DataType.Double, 0.6);
    out.setpointBefore = before;
    out.setpointAfter = (await op.read({ nodeId: sp, attributeId: AttributeIds.Value })).value.value;
    const setMode = await resolve(op, ns, "SetMode");
    const bad = await op.call({ objectId: pipeline, methodId: setMode, inputArguments: [{ dataType: DataType.String, value: "Turbo" }] });
    out.calls.setModeTurbo = bad.statusCode.name;
    const denied = await viewer.call({ objectId: pipeline, methodId: await resolve(op, ns, "Stop"), inputArguments: [] });
    out.calls.viewerStop = denied.statusCode.name;
    await viewer.close();
    await op.close();
    out.ok = true;
} catch (err) {
    out.ok = false;
    out.error = String(err && err.stack ? err.stack : err);
} finally {
    await client.disconnect();
    await viewerClient.disconnect();
    await certificateManager.dispose();
}
process.stdout.write(JSON.stringify(out) + "\n");
process.exit(out.ok ? 0 : 1);
