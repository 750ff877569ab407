"""Alarms as OPC UA events, acknowledgement, stale values, subscriptions and HistoryRead, over real clients."""

from __future__ import annotations

import asyncio
from datetime import UTC, datetime, timedelta

import pytest
from asyncua import ua
from asyncua.ua.uaerrors import UaStatusCodeError
from test_dispatch_harness import Rig, connect, pipeline_node

from controller.modes import Mode
from oilline.scenarios import SensorFaultEvent

ACK = ua.NodeId(ua.ObjectIds.AcknowledgeableConditionType_Acknowledge)


class Events:
    def __init__(self):
        self.events = []

    def event_notification(self, event):
        self.events.append(event)

    def named(self, name: str):
        return [e for e in self.events if getattr(e, "ConditionName", None) == name]


class Changes:
    def __init__(self):
        self.values = []

    def datachange_notification(self, node, val, data):
        self.values.append((val, data.monitored_item.Value.StatusCode))


async def settle(rig: Rig, cycles: int = 1) -> None:
    await rig.step(cycles)
    await asyncio.sleep(0.3)  # one publishing interval of the clients' subscriptions, and some


def test_alarms_events_acknowledge_stale_values_and_history(tmp_path):
    async def main():
        # dp margin 10 bar: NPS1 at 27 bar differential is 'near' its 35 bar limit at the operating point.
        rig = Rig(tmp_path, alarms={"dp_margin_bar": 10.0, "sensor_bad_delay_cycles": 2})
        t_start = datetime.now(UTC)
        await rig.server.start()
        op = await connect(rig, "otto")
        viewer = await connect(rig, "vera")
        try:
            events = Events()
            sub = await op.create_subscription(50, events)
            await sub.subscribe_events(op.nodes.server, [ua.ObjectIds.ExclusiveLimitAlarmType,
                                                         ua.ObjectIds.OffNormalAlarmType])
            # Pipeline is an event notifier too (below Server in the notifier tree).
            pipeline = await pipeline_node(op, "")
            assert (await pipeline.read_event_notifier()) == {ua.EventNotifier.SubscribeToEvents}
            on_pipeline = Events()
            psub = await op.create_subscription(50, on_pipeline)
            await psub.subscribe_events(pipeline, ua.ObjectIds.AlarmConditionType)
            changes = Changes()
            vsub = await viewer.create_subscription(50, changes)
            await vsub.subscribe_data_change(await pipeline_node(viewer, "Flow"))

            # A limit approached: an event with severity, active and unacknowledged.
            await settle(rig, 5)
            dp = events.named("NPS1DifferentialHigh")
            assert len(dp) == 1
            e = dp[0]
            assert e.Severity == 600
            assert getattr(e, "ActiveState/Id") is True and getattr(e, "AckedState/Id") is False
            assert e.Retain is True and "near the limit 35 bar" in e.Message.Text
            assert e.HighHighLimit == pytest.approx(35.0) and e.HighLimit == pytest.approx(25.0)
            assert e.EventType == ua.NodeId(ua.ObjectIds.ExclusiveLimitAlarmType)
            assert e.SourceNode == (await pipeline_node(op, "Stations/NPS1/DischargePressure")).nodeid
            cond = op.get_node(e.NodeId)
            assert cond.nodeid == (await pipeline_node(op, "Alarms/NPS1DifferentialHigh")).nodeid
            # A real condition instance: its type, its state variables, its methods, HasCondition from Pipeline.
            assert (await cond.read_type_definition()) == ua.NodeId(ua.ObjectIds.ExclusiveLimitAlarmType)
            assert await (await cond.get_child(["0:ActiveState", "0:Id"])).read_value() is True
            assert await (await cond.get_child(["0:AckedState", "0:Id"])).read_value() is False
            assert await (await cond.get_child(["0:EnabledState", "0:Id"])).read_value() is True
            assert await (await cond.get_child("0:EventId")).read_value() == e.EventId
            assert await (await cond.get_child("0:HighHighLimit")).read_value() == pytest.approx(35.0)
            methods = {(await m.read_browse_name()).Name for m in await cond.get_methods()}
            assert {"Acknowledge", "Enable", "Disable", "AddComment"} <= methods
            conditions = await pipeline.get_referenced_nodes(refs=ua.ObjectIds.HasCondition)
            assert cond.nodeid in {n.nodeid for n in conditions} and len(conditions) == len(rig.server.defs)
            assert [x.EventId for x in on_pipeline.named("NPS1DifferentialHigh")] == [e.EventId]
            assert not events.named("FallbackActive")
            # The alarm went to the service historian's event log too (the desk's events).
            assert any(ev.kind == "dispatch_alarm" and ev.data["alarm"] == "NPS1DifferentialHigh"
                       and ev.data["active"] for ev in rig.events)

            # A fault injected: both flow meters drop out -> stale Flow, Fallback (hold), SensorBad. (One
            # meter alone is replaced by the other and the pump curves: Auto goes on.)
            flow_node = await pipeline_node(viewer, "Flow")
            last_good = (await flow_node.read_data_value(raise_on_bad_status=False)).Value.Value
            for meter in ("flow_m3_s", "head_flow_m3_s"):
                rig.sensors.add_fault(SensorFaultEvent(t_s=rig.t, tag=meter, fault="dropout"))
            await settle(rig, 3)
            assert rig.core.modes.mode == Mode.FALLBACK
            dv = await flow_node.read_data_value(raise_on_bad_status=False)
            assert dv.StatusCode.value == ua.StatusCodes.UncertainLastUsableValue
            assert dv.Value.Value == pytest.approx(last_good)  # the last value is kept, not nulled
            assert await (await pipeline_node(viewer, "FallbackReason")).read_value() == "flow measurement bad"
            fb = events.named("FallbackActive")
            assert len(fb) == 1 and fb[0].Severity == 800 and "hold" in fb[0].Message.Text
            bad = events.named("SensorBad")
            assert len(bad) == 1 and "flow_m3_s (missing)" in bad[0].Message.Text
            assert bad[0].ConditionClassId == ua.NodeId(ua.ObjectIds.SystemConditionClassType)
            # The diagnostics of the PID are absent: Uncertain, never Bad.
            est = await (await pipeline_node(viewer, "FlowEstimate")).read_data_value(raise_on_bad_status=False)
            assert est.StatusCode.value == ua.StatusCodes.UncertainLastUsableValue

            # Acknowledge: a viewer may not; an operator with the last EventId may, once.
            vcond = viewer.get_node(fb[0].NodeId)
            with pytest.raises(UaStatusCodeError) as exc:
                await vcond.call_method(ACK, ua.Variant(fb[0].EventId, ua.VariantType.ByteString),
                                        ua.LocalizedText("seen"))
            assert exc.value.code == ua.StatusCodes.BadUserAccessDenied
            with pytest.raises(UaStatusCodeError) as exc:
                await op.get_node(fb[0].NodeId).call_method(
                    ACK, ua.Variant(b"not an event id", ua.VariantType.ByteString), ua.LocalizedText("x"))
            assert exc.value.code == ua.StatusCodes.BadEventIdUnknown
            await op.get_node(fb[0].NodeId).call_method(
                ACK, ua.Variant(fb[0].EventId, ua.VariantType.ByteString), ua.LocalizedText("seen, on it"))
            await asyncio.sleep(0.3)
            acked = events.named("FallbackActive")[-1]
            assert getattr(acked, "AckedState/Id") is True and getattr(acked, "ActiveState/Id") is True
            assert acked.ClientUserId == "otto" and acked.Comment.Text == "seen, on it"
            # Twice with the same EventId (or with the acknowledgement's own): already acknowledged.
            for again in (fb[0].EventId, acked.EventId):
                with pytest.raises(UaStatusCodeError) as exc:
                    await op.get_node(fb[0].NodeId).call_method(
                        ACK, ua.Variant(again, ua.VariantType.ByteString), ua.LocalizedText("again"))
                assert exc.value.code == ua.StatusCodes.BadConditionBranchAlreadyAcked
            assert any(ev.kind == "dispatch_alarm" and ev.data["transition"] == "acknowledged"
                       and ev.user == "otto" and ev.data["alarm"] == "FallbackActive" for ev in rig.events)

            # ConditionRefresh replays the retained conditions to a (re)connecting client.
            before = {n: len(events.named(n)) for n in ("NPS1DifferentialHigh", "FallbackActive", "SensorBad")}
            await op.get_node(ua.NodeId(ua.ObjectIds.ConditionType)).call_method(
                ua.NodeId(ua.ObjectIds.ConditionType_ConditionRefresh),
                ua.Variant(sub.subscription_id, ua.VariantType.UInt32))
            await asyncio.sleep(0.3)
            assert {n: len(events.named(n)) - k for n, k in before.items()} == dict.fromkeys(before, 1)

            # The fault clears: the PID takes over again, then Auto; SensorBad and Fallback clear,
            # stay retained until acknowledged; AcknowledgeAll acknowledges the rest.
            rig.sensors.clear_faults()
            await rig.run_until(lambda r: r.mode == Mode.AUTO, max_cycles=100)
            await settle(rig, 2)
            cleared = events.named("SensorBad")[-1]
            assert getattr(cleared, "ActiveState/Id") is False and cleared.Retain is True
            assert events.named("FallbackActive")[-1].Retain is False  # cleared and acknowledged
            flow_dv = await flow_node.read_data_value(raise_on_bad_status=False)
            assert flow_dv.StatusCode.is_good()
            n = await pipeline.call_method(await pipeline_node(op, "AcknowledgeAll"))
            assert n == 2  # SensorBad and NPS1DifferentialHigh
            await asyncio.sleep(0.3)
            assert getattr(events.named("SensorBad")[-1], "AckedState/Id") is True
            assert events.named("SensorBad")[-1].Retain is False
            assert any(r.user == "otto" and r.action == "acknowledge FallbackActive" and r.accepted
                       for r in rig.server.audit)

            # The service reports the plant link down: PlantLinkLost, the measurements Uncertain.
            await rig.publish_again(link_up=False)  # what the service does without a fresh result
            await asyncio.sleep(0.3)
            lost = events.named("PlantLinkLost")
            assert len(lost) == 1 and lost[0].Severity == 900 and getattr(lost[0], "ActiveState/Id") is True
            assert (await flow_node.read_data_value(raise_on_bad_status=False)).StatusCode.value \
                == ua.StatusCodes.UncertainLastUsableValue
            assert await (await pipeline_node(viewer, "PlantLinkOk")).read_value() is False
            rig.desk.set_plant_link(True)
            await settle(rig, 1)
            assert getattr(events.named("PlantLinkLost")[-1], "ActiveState/Id") is False
            assert (await flow_node.read_data_value(raise_on_bad_status=False)).StatusCode.is_good()

            # Subscribers got a notification for the Flow values written each cycle.
            assert len(changes.values) >= 5
            assert any(sc.value == ua.StatusCodes.UncertainLastUsableValue for _, sc in changes.values)

            # History: the last hour of flow (wall clock), as published.
            await rig.step(20)
            await asyncio.sleep(0.2)
            end = datetime.now(UTC) + timedelta(seconds=1)
            hist = await flow_node.read_raw_history(end - timedelta(hours=1), end)
            assert len(hist) >= 20
            assert all(t_start - timedelta(seconds=1) <= dv.SourceTimestamp <= end for dv in hist)
            assert hist[-1].Value.Value == pytest.approx(rig.results[-1].pv.flow_m3_s)
            published = {round(r.pv.flow_m3_s, 12) for r in rig.results}
            assert [dv.Value.Value for dv in hist if round(dv.Value.Value, 12) not in published] == [0.0]
            assert hist[0].StatusCode.value == ua.StatusCodes.UncertainInitialValue  # before the first cycle
            state_hist = await (await pipeline_node(viewer, "ControlState")).read_raw_history(
                end - timedelta(hours=1), end)
            assert [dv.Value.Value for dv in state_hist][-3:] == ["Auto", "Fallback", "Auto"]
            # History is readable, never writable.
            await sub.delete()
            await psub.delete()
            await vsub.delete()
        finally:
            await op.disconnect()
            await viewer.disconnect()
            await rig.stop()

    asyncio.run(main())


def test_mpc_diagnostics_are_published_good(tmp_path):
    async def main():
        rig = await Rig(tmp_path, operating="mpc").start()
        viewer = await connect(rig, "vera")
        try:
            res = await rig.step(30)
            assert res.mode == Mode.AUTO
            d = res.diagnostics
            for path, key in (("FlowEstimate", "flow_estimate_m3_s"),
                              ("DisturbanceEstimate", "disturbance_estimate_m3_s"), ("ModelParameterA", "a_hat")):
                dv = await (await pipeline_node(viewer, path)).read_data_value(raise_on_bad_status=False)
                assert dv.StatusCode.is_good(), path
                assert dv.Value.Value == pytest.approx(float(d[key])), path
            assert 0.0 < d["a_hat"] < 1.0
            assert await (await pipeline_node(viewer, "FlowEstimate")).read_value() == pytest.approx(0.55, abs=0.02)
            assert await (await pipeline_node(viewer, "SolverStatus")).read_value() == d["qp_status"] != ""
            assert await (await pipeline_node(viewer, "OperationMode")).read_value() == "mpc"
        finally:
            await viewer.disconnect()
            await rig.stop()

    asyncio.run(main())
