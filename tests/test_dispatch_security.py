"""Security of the dispatch server: endpoints, users, certificates, asyncua's open defaults closed."""

from __future__ import annotations

import asyncio
import shutil

import pytest
from asyncua import Client, ua
from asyncua.crypto import security_policies
from asyncua.ua.uaerrors import UaError, UaStatusCodeError
from test_dispatch_harness import Rig, connect, pipeline_node, sign_in_outcome

S = ua.StatusCodes


async def refused(coro) -> int | str:
    """The status code (or error text) a refused connection ends with."""
    outcome = await sign_in_outcome(coro)
    assert outcome != "signed in", "expected a refusal"
    return outcome


async def none_session(url: str, user: str | None, password: str | None) -> Client:
    """A session on an unsecured channel, asked for even though no None endpoint is offered
    (what a hostile client can do; asyncua's own client stops at its endpoint check)."""
    c = Client(url, timeout=5)
    await c.connect_socket()
    await c.send_hello()
    await c.open_secure_channel()
    try:
        await c.create_session()
    except UaError:
        pass  # the client's own "no matching endpoint" check, after the server made the session
    try:
        await c.activate_session(username=user, password=password)
    except Exception:
        await c.close_secure_channel()
        c.disconnect_socket()
        raise
    return c


def test_secure_endpoints_users_and_certificates(tmp_path):
    async def main():
        rig = await Rig(tmp_path, security={"max_failed_logins": 3, "lockout_s": 30.0}).start()
        try:
            probe = Client(rig.url, timeout=5)
            endpoints = await probe.connect_and_get_server_endpoints()
            offered = sorted((e.SecurityPolicyUri.rsplit("#", 1)[-1], e.SecurityMode.name) for e in endpoints)
            assert offered == sorted((p, m) for p in ("Basic256Sha256", "Aes128_Sha256_RsaOaep", "Aes256_Sha256_RsaPss")
                                     for m in ("Sign", "SignAndEncrypt"))  # no None endpoint
            for e in endpoints:
                assert [t.TokenType for t in e.UserIdentityTokens] == [ua.UserTokenType.UserName]

            # Anonymous, wrong password, unknown user, asyncua's "admin with any password": refused.
            assert await refused(connect(rig, None)) == S.BadIdentityTokenRejected
            assert await refused(connect(rig, "otto", "wrong-password")) == S.BadUserAccessDenied
            assert await refused(connect(rig, "admin", "anything")) == S.BadUserAccessDenied
            assert await refused(connect(rig, "mallory", "operator-password-1")) == S.BadUserAccessDenied

            # An untrusted client certificate is refused and kept for review; trusted, it may connect.
            assert await refused(connect(rig, "otto", cert=rig.pki.rogue_cert, key=rig.pki.rogue_key)) \
                == S.BadCertificateUntrusted
            kept = list((tmp_path / "pki" / "rejected").glob("rogue-client-*.der"))
            assert len(kept) == 1 and kept[0].read_bytes() == rig.pki.rogue_cert.read_bytes()
            shutil.move(kept[0], tmp_path / "pki" / "trusted" / kept[0].name)
            c = await connect(rig, "vera", cert=rig.pki.rogue_cert, key=rig.pki.rogue_key)
            await c.disconnect()

            # No session on an unsecured channel, whatever the user.
            assert await refused(none_session(rig.url, "otto", "operator-password-1")) == S.BadSecurityModeRejected
            assert await refused(none_session(rig.url, None, None)) == S.BadSecurityModeRejected

            # The other policies and Sign mode work.
            for policy, mode in ((security_policies.SecurityPolicyAes128Sha256RsaOaep, ua.MessageSecurityMode.Sign),
                                 (security_policies.SecurityPolicyAes256Sha256RsaPss,
                                  ua.MessageSecurityMode.SignAndEncrypt),
                                 (security_policies.SecurityPolicyBasic256Sha256, ua.MessageSecurityMode.Sign)):
                c = await connect(rig, "vera", policy=policy, mode=mode)
                assert await (await pipeline_node(c, "ControlState")).read_value() == "Auto"
                await c.disconnect()

            # Nobody changes the address space or writes outside the dispatch variables.
            eng = await connect(rig, "erik")
            try:
                with pytest.raises(UaStatusCodeError) as exc:
                    await eng.nodes.objects.add_variable(2, "Injected", 1.0)
                assert exc.value.code == S.BadUserAccessDenied
                ns_array = eng.get_node(ua.NodeId(ua.ObjectIds.Server_NamespaceArray))
                with pytest.raises(UaStatusCodeError) as exc:
                    await ns_array.write_value(["urn:evil"])
                assert exc.value.code == S.BadUserAccessDenied
                flow = await pipeline_node(eng, "Flow")
                with pytest.raises(UaStatusCodeError) as exc:
                    await flow.write_attribute(ua.AttributeIds.DisplayName,
                                               ua.DataValue(ua.Variant(ua.LocalizedText("x"))))
                assert exc.value.code == S.BadNotWritable
            finally:
                await eng.disconnect()

            # Three failed logins lock the user name out, even with the right password then, from every
            # address but the ones the user signed in from (127.0.0.1 here): a guesser does not lock the
            # operator's own station out.
            for _ in range(3):
                assert await refused(connect(rig, "vera", "guess", source="127.0.0.7")) == S.BadUserAccessDenied
            assert await refused(connect(rig, "vera", source="127.0.0.8")) == S.BadUserAccessDenied
            c = await connect(rig, "vera")  # her own station
            await c.disconnect()
            c = await connect(rig, "otto", source="127.0.0.8")  # other users are not affected
            await c.disconnect()
        finally:
            await rig.stop()

    asyncio.run(main())


def test_none_endpoint_and_anonymous_viewers_only_when_configured(tmp_path):
    async def main():
        rig = await Rig(tmp_path, security={"allow_none_endpoint": True, "anonymous_viewer": True}).start()
        try:
            endpoints = await Client(rig.url, timeout=5).connect_and_get_server_endpoints()
            none = [e for e in endpoints if e.SecurityMode == ua.MessageSecurityMode.None_]
            assert len(none) == 1
            # The password on the None endpoint is still encrypted, with the server's certificate.
            tokens = {t.TokenType: t.SecurityPolicyUri for t in none[0].UserIdentityTokens}
            assert tokens[ua.UserTokenType.UserName].endswith("#Basic256Sha256")
            assert ua.UserTokenType.Anonymous in tokens

            anon = Client(rig.url, timeout=5)
            await anon.connect()
            try:
                flow = await pipeline_node(anon, "Flow")
                assert await flow.read_value() > 0.4
                sp = await pipeline_node(anon, "FlowSetpoint")
                with pytest.raises(UaStatusCodeError) as exc:
                    await sp.write_value(ua.Variant(0.6, ua.VariantType.Double))
                assert exc.value.code == S.BadUserAccessDenied
                with pytest.raises(UaStatusCodeError) as exc:
                    await (await pipeline_node(anon, "")).call_method(await pipeline_node(anon, "Stop"))
                assert exc.value.code == S.BadUserAccessDenied
                ux = await (await pipeline_node(anon, "Stop")).read_attribute(ua.AttributeIds.UserExecutable)
                assert ux.Value.Value is False
            finally:
                await anon.disconnect()
            assert any(r.user == "anonymous" and not r.accepted for r in rig.server.audit)

            op = Client(rig.url, timeout=5)
            op.set_user("otto")
            op.set_password("operator-password-1")
            await op.connect()
            try:
                sp = await pipeline_node(op, "FlowSetpoint")
                await sp.write_value(ua.Variant(0.58, ua.VariantType.Double))
                await rig.step()
                assert rig.handle.core.op.setpoint_m3_s > 0.55
            finally:
                await op.disconnect()
        finally:
            await rig.stop()

    asyncio.run(main())
