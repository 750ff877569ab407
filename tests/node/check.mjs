// Checks the dispatch OPC UA server with node-opcua, a stack that shares nothing with asyncua.
// Usage: node check.mjs '<json>' where json = {url, applicationUri, certificateFile, privateKeyFile,
// serverCertificate, pkiDir, operator: {user, password}, viewer: {user, password}, paths: [...],
// activeAlarm: the condition that is active, setpoints: [two values the operator writes]}.
// Prints one JSON document on stdout: what was found; tests/test_dispatch_node.py judges it.
import { readFileSync } from "node:fs";
import {
    AttributeIds,
    BrowseDirection,
    ClientMonitoredItem,
    ClientSubscription,
    DataType,
    MessageSecurityMode,
    OPCUAClient,
    SecurityPolicy,
    TimestampsToReturn,
    UserTokenType,
    constructEventFilter,
    makeBrowsePath,
    readHistoryServerCapabilities,
    resolveNodeId,
} from "node-opcua-client";
import { OPCUACertificateManager } from "node-opcua-certificate-manager";

const cfg = JSON.parse(process.argv[2]);
const out = { endpoints: [], children: [], paths: {}, units: {}, writes: {}, calls: {}, conditions: {}, history: {} };
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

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

    // The server: BuildInfo (the project's name and version), profiles, history capabilities.
    const bi = (await op.read({ nodeId: "ns=0;i=2260", attributeId: AttributeIds.Value })).value.value;
    out.buildInfo = { productName: bi.productName, softwareVersion: bi.softwareVersion, manufacturerName: bi.manufacturerName,
                      productUri: bi.productUri, buildNumber: bi.buildNumber };
    out.serverProfiles = (await op.read({ nodeId: "ns=0;i=2269", attributeId: AttributeIds.Value })).value.value;
    const hc = await readHistoryServerCapabilities(op);
    const plain = (v) => (v && typeof v === "object" && "value" in v ? v.value : v);
    out.historyCapabilities = { accessHistoryDataCapability: plain(hc.accessHistoryDataCapability),
                                maxReturnDataValues: plain(hc.maxReturnDataValues) };

    // Conditions: HasCondition from Pipeline, real condition instances, events on Pipeline, Acknowledge.
    const conds = await op.browse({ nodeId: pipeline, referenceTypeId: "HasCondition", browseDirection: BrowseDirection.Forward,
                                    includeSubtypes: true, resultMask: 63 });
    out.conditions.names = conds.references.map((r) => r.browseName.name);
    out.conditions.types = [...new Set(conds.references.map((r) => r.typeDefinition.toString()))];
    const cond = conds.references.find((r) => r.browseName.name === cfg.activeAlarm).nodeId;
    out.conditions.children = (await op.browse(cond.toString())).references.map((r) => r.browseName.name);
    out.conditions.eventNotifier = (await op.read({ nodeId: pipeline, attributeId: AttributeIds.EventNotifier })).value.value;
    const sub = ClientSubscription.create(op, { requestedPublishingInterval: 100, requestedLifetimeCount: 600,
                                                requestedMaxKeepAliveCount: 10, maxNotificationsPerPublish: 100,
                                                publishingEnabled: true, priority: 1 });
    await new Promise((resolve) => sub.on("started", resolve));
    const filter = constructEventFilter(["EventId", "ConditionName", "Retain", "AckedState.Id", "ActiveState.Id"],
                                        [resolveNodeId("ConditionType")]);
    const item = ClientMonitoredItem.create(sub, { nodeId: pipeline, attributeId: AttributeIds.EventNotifier },
                                            { samplingInterval: 0, discardOldest: true, queueSize: 100, filter },
                                            TimestampsToReturn.Neither);
    const events = [];
    item.on("changed", (fields) => events.push(fields.map((f) => f.value)));
    await new Promise((resolve) => item.on("initialized", resolve));
    const refresh = await op.call({ objectId: "ns=0;i=2782", methodId: "ns=0;i=3875",
                                    inputArguments: [{ dataType: DataType.UInt32, value: sub.subscriptionId }] });
    out.conditions.refresh = refresh.statusCode.name;
    for (let i = 0; i < 100 && !events.some((e) => e[1] === cfg.activeAlarm); i++) await sleep(50);
    const ev = events.filter((e) => e[1] === cfg.activeAlarm).pop();
    out.conditions.event = ev ? { retain: ev[2], acked: ev[3], active: ev[4] } : null;
    const ack = (eventId) => op.call({ objectId: cond, methodId: "ns=0;i=9111", inputArguments: [
        { dataType: DataType.ByteString, value: eventId }, { dataType: DataType.LocalizedText, value: { text: "node-opcua" } }] });
    out.conditions.ack = (await ack(ev[0])).statusCode.name;
    out.conditions.ackAgain = (await ack(ev[0])).statusCode.name;
    const ackedId = await op.translateBrowsePath(makeBrowsePath(cond, "/AckedState.Id"));
    out.conditions.ackedAfter = (await op.read({ nodeId: ackedId.targets[0].targetId, attributeId: AttributeIds.Value })).value.value;
    for (let i = 0; i < 100 && !events.some((e) => e[1] === cfg.activeAlarm && e[3] === true); i++) await sleep(50);
    out.conditions.ackEvent = events.some((e) => e[1] === cfg.activeAlarm && e[3] === true);
    await sub.terminate();

    // History: two accepted setpoint writes, both in a time-range HistoryRead, with their timestamps.
    const t0 = new Date(Date.now() - 1000);
    const writes = [];
    for (const v of cfg.setpoints) {
        for (let i = 0; i < 100; i++) {  // the second waits for setpoint_min_interval_s of model time
            const code = await write(op, sp, DataType.Double, v);
            if (code !== "BadTooManyOperations") { writes.push(code); break; }
            await sleep(100);
        }
    }
    out.history.writes = writes;
    await sleep(500);
    const h = await op.readHistoryValue(sp, t0, new Date(Date.now() + 1000));
    out.history.status = h.statusCode.name;
    out.history.values = (h.historyData.dataValues || []).map((dv) => ({
        value: dv.value.value, source: dv.sourceTimestamp ? dv.sourceTimestamp.toISOString() : null,
        server: dv.serverTimestamp ? dv.serverTimestamp.toISOString() : null, status: dv.statusCode.name }));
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
