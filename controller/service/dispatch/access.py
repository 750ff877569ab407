"""Who may do what on the dispatch server, enforced where asyncua 2.1 knows the user: the session.

asyncua's defaults are open and are all replaced here:

* Its ``PermissiveUserManager`` lets every anonymous client write and a
  user named ``admin`` in with any password. ``DispatchUserManager``
  checks names and scrypt hashes from the users file and returns a
  :class:`DispatchUser` with a role; anonymous sessions are refused
  unless configured as viewers. Remote admin is disabled.
* A client may open a *None* secure channel even when no None endpoint is
  offered (the channel is needed for GetEndpoints), and on such a channel
  asyncua checks no permissions at all. :class:`DispatchSession` refuses
  to activate a session on it unless ``allow_none_endpoint`` is set, and
  checks the secure channel's certificate against the trust store.
* Method callbacks do not receive the calling user, so commands are
  authorised here, in the session, which knows its user: the session's
  ``call`` hands our methods to the :class:`Gate` with the user and never
  through asyncua's method service; ``write`` does the same for our
  writable variables and refuses every other remote write.
* ``RolePermissions`` is the coarse per-service ruleset on secure channels:
  no node management for anyone, nothing but session services before a
  session is activated.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass
from typing import Any, Protocol

from asyncua import ua
from asyncua.common.utils import ServiceError
from asyncua.crypto.permission_rules import USER_TYPES, PermissionRuleset, User, UserRole
from asyncua.server.internal_server import InternalServer
from asyncua.server.internal_session import InternalSession, SessionState
from asyncua.server.user_managers import UserManager

from controller.service.dispatch.limits import (
    VERDICT,
    HashPool,
    LoginGuard,
    LoginVerdict,
    NetStats,
    PoolBusy,
)
from controller.service.dispatch.users import Role, UserStore, verify_password

__all__ = [
    "PERMISSIONS",
    "DispatchUser",
    "DispatchUserManager",
    "RolePermissions",
    "Gate",
    "DispatchSession",
    "DispatchInternalServer",
    "may",
]

log = logging.getLogger(__name__)

PERMISSIONS: dict[Role, frozenset[str]] = {
    "viewer": frozenset({"read"}),
    "operator": frozenset({"read", "operate"}),
    "engineer": frozenset({"read", "operate", "tune"}),
}
"""``operate``: setpoint, mode, manual speeds, start, stop, acknowledge. ``tune``: the Tuning variables."""

# Standard methods any signed-in user may call: they only refresh what the client already may see.
_HARMLESS_METHODS = frozenset(
    {
        ua.NodeId(ua.ObjectIds.ConditionType_ConditionRefresh),
        ua.NodeId(ua.ObjectIds.ConditionType_ConditionRefresh2),
        ua.NodeId(ua.ObjectIds.Server_GetMonitoredItems),
    }
)


@dataclass
class DispatchUser(User):
    """A signed-in dispatch user: asyncua's role is User for all of them, ours is ``dispatch_role``."""

    dispatch_role: Role = "viewer"
    anonymous: bool = False

    def __str__(self) -> str:
        return self.label

    @property
    def label(self) -> str:
        return "anonymous" if self.anonymous else str(self.name)


def may(user: Any, permission: str) -> bool:
    return isinstance(user, DispatchUser) and permission in PERMISSIONS[user.dispatch_role]


class DispatchUserManager(UserManager):
    """Names, roles and scrypt hashes from the users file; the checks run before asyncua asks.

    :meth:`verify` is the sign-in (the dispatch processor awaits it before
    asyncua's synchronous ActivateSession): the client address's and the
    user name's lockouts first, then the hash on the :class:`HashPool`'s
    threads. :meth:`get_user` (asyncua's hook, on the loop) only reads the
    verdict and never hashes.
    """

    def __init__(self, store: UserStore, anonymous_viewer: bool = False, guard: LoginGuard | None = None,
                 pool: HashPool | None = None, stats: NetStats | None = None):
        self.store = store
        self.anonymous_viewer = anonymous_viewer
        self.guard = guard
        self.pool = pool
        self.stats = stats or NetStats()

    async def verify(self, address: str, username: str, password: str) -> LoginVerdict:
        store = self.store
        if self.guard is not None and (left := self.guard.refused(address)) > 0:
            self.stats.login("address_locked")
            log.warning("login of %r from %s refused: the address is locked out for %.0f s more", username,
                        address, left)
            return LoginVerdict(username, password, None, "address locked out")
        if (left := store.locked(username, address)) > 0:
            self.stats.login("user_locked")
            log.warning("login of %r from %s refused: locked out for %.0f s more", username, address, left)
            self._failed(address, username, count_name=False)
            return LoginVerdict(username, password, None, "user locked out")
        rec = store.cached(username, password)
        if rec is None:
            try:
                if self.pool is None:
                    good = verify_password(password, store.hash_of(username))
                else:
                    good = await self.pool.run(verify_password, password, store.hash_of(username))
            except PoolBusy:
                self.stats.login("busy")
                log.warning("login of %r from %s refused: too many sign-ins waiting", username, address)
                return LoginVerdict(username, password, None, "busy")
            rec = store.lookup(username) if good else None
        if rec is None:
            self.stats.login("failed")
            self._failed(address, username)
            log.warning("login refused for user %r from %s", username, address)
            return LoginVerdict(username, password, None, "bad user name or password")
        store.succeeded(username, password, address)
        if self.guard is not None:
            self.guard.succeeded(address)
        self.stats.login("ok")
        return LoginVerdict(username, password, rec)

    def _failed(self, address: str, username: str, count_name: bool = True) -> None:
        if count_name:
            self.store.failed(username)
        if self.guard is not None and self.guard.failed(address):
            log.warning("client address %s locked out for %.0f s after %d failed logins", address,
                        self.guard.lockout_s, self.guard.max_failures)

    def get_user(self, iserver, username=None, password=None, certificate=None) -> User | None:
        # ``certificate`` is the secure channel's certificate for every token type, so a
        # missing user name (not a missing certificate) marks an anonymous token.
        if username is None:
            if self.anonymous_viewer:
                return DispatchUser(role=UserRole.User, name="anonymous", dispatch_role="viewer", anonymous=True)
            log.warning("anonymous session refused")
            return None
        verdict = VERDICT.get()
        if verdict is None or verdict.username != username or verdict.password != (password or ""):
            log.warning("login of %r refused: not checked before activation", username)
            return None  # never a password hash on the serving loop
        rec = verdict.record
        if rec is None:
            return None
        log.info("user %r signed in (%s)", rec.name, rec.role)
        return DispatchUser(role=UserRole.User, name=rec.name, dispatch_role=rec.role)


_SESSION_LESS = {
    ua.NodeId(ua.ObjectIds.CreateSessionRequest_Encoding_DefaultBinary),
    ua.NodeId(ua.ObjectIds.ActivateSessionRequest_Encoding_DefaultBinary),
    ua.NodeId(ua.ObjectIds.CloseSessionRequest_Encoding_DefaultBinary),
    ua.NodeId(ua.ObjectIds.CloseSecureChannelRequest_Encoding_DefaultBinary),
    ua.NodeId(ua.ObjectIds.GetEndpointsRequest_Encoding_DefaultBinary),
    ua.NodeId(ua.ObjectIds.FindServersRequest_Encoding_DefaultBinary),
}


class RolePermissions(PermissionRuleset):
    """Services by user: signed-in dispatch users get the session, read, write, call and subscription
    services (the session then checks each node), nobody gets node management or server registration."""

    def __init__(self) -> None:
        self._user_services = frozenset(ua.NodeId(i) for i in USER_TYPES)

    def check_validity(self, user, action_type_id, body) -> bool:
        if isinstance(user, DispatchUser):
            return action_type_id in self._user_services
        return action_type_id in _SESSION_LESS


class Gate(Protocol):
    """The dispatch side of the session: knows our nodes, applies writes and commands for a user."""

    def owns(self, nodeid: ua.NodeId) -> bool: ...

    async def write(self, user: DispatchUser, wv: ua.WriteValue) -> ua.StatusCode: ...

    async def call(self, user: DispatchUser, req: ua.CallMethodRequest) -> ua.CallMethodResult | None:
        """The result of one of our methods, or None when the method is not ours."""
        ...

    def user_access_level(self, user: DispatchUser, nodeid: ua.NodeId) -> int | None: ...

    def user_executable(self, user: DispatchUser, nodeid: ua.NodeId) -> bool | None: ...

    def refused(self, user: DispatchUser, action: str, value: Any, code: str, detail: str) -> None:
        """Audit a refusal decided by the session."""
        ...


class DispatchSession(InternalSession):
    """A client session: every service is checked against the session's user."""

    gate: Gate
    allow_none: bool
    trust: Any  # ClientTrust

    def _user(self) -> DispatchUser:
        if not self.is_activated() or not isinstance(self.user, DispatchUser):
            raise ua.uaerrors.BadUserAccessDenied
        return self.user

    evicted: bool = False
    detached_at: float | None = None
    """When its connection went while it was kept for its subscriptions (monotonic); None while attached."""

    def activate_session(self, params: ua.ActivateSessionParameters, peer_certificate: bytes | None):
        if not peer_certificate:  # None (or b"") on an unsecured channel
            if not self.allow_none:
                log.warning("session on an unsecured channel refused (%s)", self.name)
                raise ServiceError(ua.StatusCodes.BadSecurityModeRejected)
        else:
            self.trust.check_channel_certificate(peer_certificate)
        first = self.state == SessionState.Created
        if first:
            self.iserver.make_room_for_a_session()
        result = super().activate_session(params, peer_certificate)
        self.detached_at = None
        if not isinstance(self.user, DispatchUser):
            raise ServiceError(ua.StatusCodes.BadIdentityTokenRejected)
        return result

    # Reading -------------------------------------------------------------------
    async def read(self, params: ua.ReadParameters) -> list[ua.DataValue]:
        user = self._user()
        results = await super().read(params)
        for i, rv in enumerate(params.NodesToRead):
            if rv.AttributeId == ua.AttributeIds.UserAccessLevel and self.gate.owns(rv.NodeId):
                level = self.gate.user_access_level(user, rv.NodeId)
                if level is not None:
                    results[i] = ua.DataValue(ua.Variant(level, ua.VariantType.Byte))
            elif rv.AttributeId == ua.AttributeIds.UserExecutable and self.gate.owns(rv.NodeId):
                ex = self.gate.user_executable(user, rv.NodeId)
                if ex is not None:
                    results[i] = ua.DataValue(ua.Variant(ex, ua.VariantType.Boolean))
        return results

    async def browse(self, params):
        self._user()
        return await super().browse(params)

    async def translate_browsepaths_to_nodeids(self, params):
        self._user()
        return await super().translate_browsepaths_to_nodeids(params)

    async def history_read(self, params):
        self._user()
        return await super().history_read(params)

    async def create_subscription(self, params, callback, request_callback=None):
        self._user()
        return await super().create_subscription(params, callback, request_callback=request_callback)

    async def create_monitored_items(self, params):
        self._user()
        return await super().create_monitored_items(params)

    async def modify_monitored_items(self, params):
        self._user()
        return await super().modify_monitored_items(params)

    async def delete_monitored_items(self, params):
        self._user()
        return await super().delete_monitored_items(params)

    async def set_monitoring_mode(self, params):
        self._user()
        return await super().set_monitoring_mode(params)

    async def set_publishing_mode(self, params):
        self._user()
        return await super().set_publishing_mode(params)

    async def delete_subscriptions(self, ids):
        if self.state == SessionState.Closed:  # asyncua's own clean-up of a closing session
            return await super().delete_subscriptions(ids)
        self._user()
        return await super().delete_subscriptions(ids)

    async def transfer_subscriptions(self, params, callback):
        self._user()
        return await super().transfer_subscriptions(params, callback)

    def modify_subscription(self, params):
        self._user()
        return super().modify_subscription(params)

    def publish(self, acks=None):
        self._user()
        return super().publish(acks)

    def republish(self, params):
        self._user()
        return super().republish(params)

    async def register_nodes(self, nodes):
        self._user()
        return await super().register_nodes(nodes)

    # Changing ------------------------------------------------------------------
    async def write(self, params: ua.WriteParameters) -> list[ua.StatusCode]:
        user = self._user()
        results: list[ua.StatusCode] = []
        for wv in params.NodesToWrite:
            if self.gate.owns(wv.NodeId):
                results.append(await self.gate.write(user, wv))
            else:
                self.gate.refused(user, f"write {wv.NodeId.to_string()}", None, "BadUserAccessDenied",
                                  "not a dispatch variable")
                results.append(ua.StatusCode(ua.StatusCodes.BadUserAccessDenied))
        return results

    async def history_update(self, params):
        self._user()
        return [ua.HistoryUpdateResult(StatusCode=ua.StatusCode(ua.StatusCodes.BadUserAccessDenied))
                for _ in params.HistoryUpdateDetails]

    async def call(self, params: list[ua.CallMethodRequest]) -> list[ua.CallMethodResult]:
        user = self._user()
        results: list[ua.CallMethodResult] = []
        for req in params:
            res = await self.gate.call(user, req)
            if res is None:
                if req.MethodId in _HARMLESS_METHODS:
                    res = (await super().call([req]))[0]
                else:
                    self.gate.refused(user, f"call {req.MethodId.to_string()}", None, "BadUserAccessDenied",
                                      "not a dispatch method")
                    res = ua.CallMethodResult(StatusCode=ua.StatusCode(ua.StatusCodes.BadUserAccessDenied))
            results.append(res)
        return results

    async def add_nodes(self, params):
        raise ua.uaerrors.BadUserAccessDenied

    async def delete_nodes(self, params):
        raise ua.uaerrors.BadUserAccessDenied

    async def add_references(self, params):
        raise ua.uaerrors.BadUserAccessDenied

    async def delete_references(self, params):
        raise ua.uaerrors.BadUserAccessDenied


class DispatchInternalServer(InternalServer):
    """asyncua's internal server with :class:`DispatchSession` for every client session."""

    def __init__(self, user_manager: DispatchUserManager, gate: Gate, trust: Any, allow_none: bool,
                 max_sessions: int = 50):
        super().__init__(user_manager=user_manager)
        self.allow_remote_admin = False
        self.gate, self.trust, self.allow_none = gate, trust, allow_none
        self.max_sessions = max_sessions
        self._by_connection: dict[Any, InternalSession] = {}
        self.sessions_evicted = 0
        # asyncua's own process-wide count of activated sessions is ours to judge (make_room_for_a_session).
        InternalSession.max_connections = 1 << 30

    def active_sessions(self) -> list[DispatchSession]:
        return [s for s in self._external_sessions.values()
                if isinstance(s, DispatchSession) and s.state == SessionState.Activated and not s.evicted]

    def make_room_for_a_session(self) -> None:
        """At most ``max_sessions`` activated sessions: the oldest one without a connection (kept for its
        subscriptions after its client vanished) makes room; when every one is attached, BadTooManySessions."""
        active = self.active_sessions()
        if len(active) < self.max_sessions:
            return
        detached = sorted((s for s in active if s.detached_at is not None), key=lambda s: s.detached_at)
        if not detached:
            log.warning("session refused: %d sessions active (limits.max_sessions)", len(active))
            raise ServiceError(ua.StatusCodes.BadTooManySessions)
        victim = detached[0]
        log.info("session %s without a connection closed to make room", victim.name)
        self.sessions_evicted += 1
        victim.evicted = True  # counted as gone at once; closed (with its subscriptions) right after
        asyncio.get_running_loop().create_task(victim.close_session(True))

    def create_session(self, name: Any, user: User | None = None, external: bool = False):
        # asyncua runs every request of a connection in the connection's *latest* session, whatever
        # session the request names: a second session on one connection would act with the
        # first one's requests under its own user. One session per connection, then.
        if external:
            self._by_connection = {k: s for k, s in self._by_connection.items() if s.state != SessionState.Closed}
            if name in self._by_connection:
                log.warning("second session on one connection refused (%s)", name)
                raise ServiceError(ua.StatusCodes.BadTooManySessions)
        user = user if user is not None else User(role=UserRole.Anonymous)
        session = DispatchSession(self, self.aspace, self.subscription_service, name, user=user, external=external)
        session.gate, session.trust, session.allow_none = self.gate, self.trust, self.allow_none
        if external:
            self._by_connection[name] = session
        return session
