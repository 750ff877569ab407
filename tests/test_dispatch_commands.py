"""Operator commands over OPC UA: real clients, real control core, the plant follows.

Each test runs one dispatch server on 127.0.0.1 (Basic256Sha256,
SignAndEncrypt, certificates made in tmp_path) with the rig of
``test_dispatch_harness``: the cycle is stepped on demand on a 2 s
simulated clock, the client's requests are applied at the next cycle as
in the service.
"""

from __future__ import annotations

import asyncio

import pytest
from asyncua import ua
from asyncua.ua.uaerrors import UaStatusCodeError
from test_dispatch_harness import Rig, connect, pipeline_node

from controller.modes import Mode
from oilline.scenarios import NoiseConfig

S = ua.StatusCodes


async def write_status(node, variant: ua.Variant) -> int:
    """The status code the server answers a write with (asyncua raises on Bad ones)."""
    try:
        await node.write_attribute(ua.AttributeIds.Value, ua.DataValue(variant))
    except UaStatusCodeError as exc:
        return exc.code
    return S.Good


async def call_status(obj, method, *args) -> int:
    try:
        await obj.call_method(method, *args)
    except UaStatusCodeError as exc:
        return exc.code
    return S.Good


def test_operator_setpoint_is_followed_and_bad_writes_change_nothing(tmp_path):
    async def main():
        rig = await Rig(tmp_path).start()
        own: list = []
        rig.server.add_audit_listener(own.append)
        op = await connect(rig, "otto")
        viewer = await connect(rig, "vera")
        eng = await connect(rig, "erik")
        try:
            sp_op = await pipeline_node(op, "FlowSetpoint")
            sp_view = await pipeline_node(viewer, "FlowSetpoint")
            dbl = ua.VariantType.Double

            # A viewer may read but not write.
            assert await sp_view.read_value() == pytest.approx(0.55)
            assert await write_status(sp_view, ua.Variant(0.60, dbl)) == S.BadUserAccessDenied
            # UserAccessLevel tells each user what it may do.
            ual_v = await sp_view.read_attribute(ua.AttributeIds.UserAccessLevel)
            ual_o = await sp_op.read_attribute(ua.AttributeIds.UserAccessLevel)
            assert not ual_v.Value.Value & ua.AccessLevel.CurrentWrite.mask
            assert ual_o.Value.Value & ua.AccessLevel.CurrentWrite.mask

            # Bad writes: each its status, nothing changes.
            for variant, code in (
                (ua.Variant(2.0, dbl), S.BadOutOfRange),
                (ua.Variant(0.1, dbl), S.BadOutOfRange),
                (ua.Variant(float("nan"), dbl), S.BadOutOfRange),
                (ua.Variant(0.6, ua.VariantType.Float), S.BadTypeMismatch),
                (ua.Variant("0.6", ua.VariantType.String), S.BadTypeMismatch),
                (ua.Variant(1, ua.VariantType.Int32), S.BadTypeMismatch),
            ):
                assert await write_status(sp_op, variant) == code, variant
            await rig.step(2)
            assert rig.core.op.setpoint_m3_s == pytest.approx(0.55)
            assert await sp_op.read_value() == pytest.approx(0.55)
            nps1_manual = await pipeline_node(op, "Stations/NPS1/ManualSpeed")
            before = rig.core.op.manual_speeds
            assert await write_status(nps1_manual, ua.Variant(0.8, dbl)) == S.BadInvalidState  # not in Manual
            read_only = await pipeline_node(op, "Flow")
            assert await write_status(read_only, ua.Variant(0.3, dbl)) == S.BadNotWritable
            pipeline = await pipeline_node(op, "")
            set_mode = await pipeline_node(op, "SetMode")
            start = await pipeline_node(op, "Start")
            assert await call_status(pipeline, start) == S.BadInvalidState  # already running
            assert await call_status(pipeline, set_mode, ua.Variant("Auto", ua.VariantType.String)) == S.BadInvalidState
            assert await call_status(pipeline, set_mode, ua.Variant("Turbo", ua.VariantType.String)) == S.BadInvalidArgument
            assert await call_status(pipeline, set_mode, ua.Variant(3, ua.VariantType.Int32)) == S.BadTypeMismatch
            assert await call_status(await pipeline_node(viewer, ""), await pipeline_node(viewer, "Stop")) \
                == S.BadUserAccessDenied
            await rig.step(2)
            assert rig.core.modes.mode == Mode.AUTO
            assert rig.core.op.manual_speeds == before
            assert rig.core.op.setpoint_m3_s == pytest.approx(0.55)

            # The operator's setpoint: accepted, ramped at the configured rate, and the plant follows.
            assert await write_status(sp_op, ua.Variant(0.60, dbl)) == S.Good
            assert await sp_op.read_value() == pytest.approx(0.60)
            # Right after it: the range is judged first (5.0 is out of range whenever it comes) ...
            assert await write_status(sp_op, ua.Variant(5.0, dbl)) == S.BadOutOfRange
            # ... then the rate: a second change in the same model second is refused.
            assert await write_status(sp_op, ua.Variant(0.62, dbl)) == S.BadTooManyOperations
            await rig.step()
            # setpoint_min_interval_s is model time: one 2 s cycle later (a few ms of wall time) it is accepted.
            assert await write_status(sp_op, ua.Variant(0.60, dbl)) == S.Good
            step_per_cycle = 0.05 * rig.cycle_s / 60.0
            await rig.step()
            assert rig.core.op.setpoint_m3_s == pytest.approx(0.55 + 2 * step_per_cycle)
            active = await pipeline_node(viewer, "FlowSetpointActive")
            assert await active.read_value() == pytest.approx(0.55 + 2 * step_per_cycle)
            await rig.step(400)  # 800 s: 60 s of ramp, then the PID settles
            assert rig.core.op.setpoint_m3_s == pytest.approx(0.60)
            assert rig.out.flow_m3_s == pytest.approx(0.60, abs=0.006)
            assert await (await pipeline_node(viewer, "Flow")).read_value() == pytest.approx(0.60, abs=0.02)
            assert await sp_view.read_value() == pytest.approx(0.60)

            # Tuning: engineers only.
            ramp_op = await pipeline_node(op, "Tuning/SetpointRampRate")
            ramp_eng = await pipeline_node(eng, "Tuning/SetpointRampRate")
            assert await write_status(ramp_op, ua.Variant(0.1, dbl)) == S.BadUserAccessDenied
            assert await write_status(ramp_eng, ua.Variant(5.0, dbl)) == S.BadOutOfRange
            assert rig.handle.setpoint_rate_m3_s_per_min == pytest.approx(0.05)
            assert await write_status(ramp_eng, ua.Variant(0.1, dbl)) == S.Good
            assert rig.handle.setpoint_rate_m3_s_per_min == pytest.approx(0.1)

            # Every write is audited with its user.
            audit = list(rig.server.audit)
            assert any(r.user == "otto" and r.action == "setpoint" and r.accepted for r in audit)
            assert any(r.user == "vera" and not r.accepted and "BadUserAccessDenied" in r.detail for r in audit)
            assert any(r.user == "otto" and r.action == "setpoint" and not r.accepted and "outside" in r.detail
                       for r in audit)
            assert any(r.user == "erik" and r.action == "ramp_rate" and r.accepted for r in audit)
            # The dispatch server's own decisions go to its listeners too (the handle's to the handle's).
            assert any(r.user == "vera" and not r.accepted for r in own)
            assert not any(r.action == "setpoint" for r in own)
        finally:
            for c in (op, viewer, eng):
                await c.disconnect()
            await rig.stop()

    asyncio.run(main())


def test_manual_and_back_to_auto_without_a_bump(tmp_path):
    # A quiet flow meter (0.5 l/s): with the default 5 l/s the PID's P-action alone moves the
    # speeds by up to 0.01 a cycle, which would hide a bump of the transfer itself.
    async def main():
        rig = await Rig(tmp_path, noise=NoiseConfig(flow_sigma_m3_s=0.0005, pressure_sigma_bar=0.002, seed=3)).start()
        op = await connect(rig, "otto")
        try:
            await rig.step(30)
            pipeline, set_mode = await pipeline_node(op, ""), await pipeline_node(op, "SetMode")
            n0 = len(rig.results)
            await pipeline.call_method(set_mode, ua.Variant("Manual", ua.VariantType.String))
            await rig.step(5)
            assert rig.core.modes.mode == Mode.MANUAL
            assert await (await pipeline_node(op, "ControlState")).read_value() == "Manual"
            assert await (await pipeline_node(op, "OperationMode")).read_value() == "manual"
            # A manual speed, now allowed, moves NPS-1 at the drive rate limit.
            nps1 = await pipeline_node(op, "Stations/NPS1/ManualSpeed")
            target = rig.core.applied[0] + 0.01
            await nps1.write_value(ua.Variant(target, ua.VariantType.Double))
            await rig.step(5)
            assert rig.core.applied[0] == pytest.approx(target)
            assert await (await pipeline_node(op, "Stations/NPS1/SpeedCommand")).read_value() == pytest.approx(target)
            await rig.step(20)
            await pipeline.call_method(set_mode, ua.Variant("Auto", ua.VariantType.String))
            await rig.step(10)
            assert rig.core.modes.mode == Mode.AUTO
            # Back to Manual a second time: it starts from the speeds of now, not of the first Manual period.
            await rig.step(30)
            await pipeline.call_method(set_mode, ua.Variant("manual", ua.VariantType.String))
            await rig.step(5)
            await pipeline.call_method(set_mode, ua.Variant("Auto", ua.VariantType.String))
            await rig.step(10)
            res = rig.results[n0 - 1:]
            modes = [r.mode for r in res]
            switches = [i for i in range(1, len(res)) if modes[i] != modes[i - 1]]
            assert len(switches) == 4  # Auto->Manual->Auto->Manual->Auto
            for i in switches:
                for k in (0, 1):
                    step = abs(res[i].speeds[k] - res[i - 1].speeds[k])
                    assert step < 0.005, f"bump of {step:.4f} on NPS{k + 1} at {modes[i - 1]} -> {modes[i]}"
        finally:
            await op.disconnect()
            await rig.stop()

    asyncio.run(main())


def test_start_from_stopped_runs_the_startup_to_auto_and_stop_stops(tmp_path):
    async def main():
        rig = await Rig(tmp_path, running=False, startup_s=120.0).start()
        op = await connect(rig, "otto")
        try:
            state = await pipeline_node(op, "ControlState")
            assert await state.read_value() == "Stopped"
            pipeline = await pipeline_node(op, "")
            start = await pipeline_node(op, "Start")
            await pipeline.call_method(start)
            # A second Start before the next cycle is refused, not dropped silently.
            assert await call_status(pipeline, start) == S.BadInvalidState
            assert any(r.value == "'start'" and not r.accepted and "waiting for the next cycle" in r.detail
                       for r in rig.server.audit)
            await rig.step()
            assert await state.read_value() == "Starting"
            assert await (await pipeline_node(op, "OperationMode")).read_value() == "sequence"
            res = await rig.run_until(lambda r: r.mode == Mode.AUTO, max_cycles=200)
            assert res.t_s <= 130.0
            assert await state.read_value() == "Auto"
            await rig.step(300)
            assert rig.out.flow_m3_s == pytest.approx(0.55, abs=0.01)
            for n in ("NPS1", "NPS2"):
                assert await (await pipeline_node(op, f"Stations/{n}/Running")).read_value() is True
            await pipeline.call_method(await pipeline_node(op, "Stop"))
            await rig.run_until(lambda r: r.mode == Mode.STOPPED, max_cycles=2000)
            assert await state.read_value() == "Stopped"
            assert rig.results[-1].speeds == (0.0, 0.0) and rig.results[-1].run == (False, False)
            assert rig.out.flow_m3_s < 0.02  # coasting down
            assert any(r.user == "otto" and r.value == "'start'" and r.accepted for r in rig.server.audit)
        finally:
            await op.disconnect()
            await rig.stop()

    asyncio.run(main())


def test_apply_lineup_refused_then_the_advised_one_applied(tmp_path):
    """A setpoint the running line-up cannot hold: the controller advises one, an operator applies it with
    ApplyLineup; refused (with the reason) when nothing is advised, and for a viewer."""
    async def main():
        rig = await Rig(tmp_path).start()
        op = await connect(rig, "otto")
        viewer = await connect(rig, "vera")
        try:
            await rig.step(10)
            pipeline, apply = await pipeline_node(op, ""), await pipeline_node(op, "ApplyLineup")
            arg = ua.Variant("", ua.VariantType.String)
            assert await (await pipeline_node(op, "Lineup/Active")).read_value() == "NPS1+NPS2"
            assert "NPS1" in await (await pipeline_node(op, "Lineup/Ranges")).read_value()
            assert await call_status(pipeline, apply, arg) == S.BadInvalidState  # nothing advised
            # 0.45 m3/s lies below both stations' range at 4e-6 m2/s; NPS-1 alone holds it.
            await (await pipeline_node(op, "FlowSetpoint")).write_value(ua.Variant(0.45, ua.VariantType.Double))
            for _ in range(60):
                await rig.step(5)
                if await (await pipeline_node(op, "Lineup/Advised")).read_value() == "NPS1":
                    break
            assert await (await pipeline_node(op, "Lineup/Advised")).read_value() == "NPS1"
            assert rig.core.planner.lineup == (0, 1)  # advised, not applied: lineup.mode is "advise"
            v_pipeline, v_apply = await pipeline_node(viewer, ""), await pipeline_node(viewer, "ApplyLineup")
            assert await call_status(v_pipeline, v_apply, arg) == S.BadUserAccessDenied
            out = await pipeline.call_method(apply, arg)
            assert "NPS1+NPS2 -> NPS1" in out
            await rig.step(2)
            assert "NPS1" in await (await pipeline_node(op, "Lineup/Change")).read_value()
            await rig.step(80)  # the change takes change_duration_s (120 s)
            assert rig.core.planner.lineup == (0,)
            assert await (await pipeline_node(op, "Lineup/Active")).read_value() == "NPS1"
            assert not rig.core.run[1]
        finally:
            await viewer.disconnect()
            await op.disconnect()
            await rig.stop()

    asyncio.run(main())
