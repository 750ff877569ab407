"""Who may write to the station PLCs: allowed writers, the active controller, no stale frame.

Both faces (Modbus TCP, OPC UA) put every client write through one
:class:`WriteGuard` before it reaches the plant; reads stay open to anyone
(an HMI may read).

1. **Allowed writers**: a write from an address outside ``allowed_writers``
   (IP addresses or CIDR networks; ``[plc] allowed_writers``, CLI
   ``--allow-writer``) is refused.
2. **No stale frame**: a write carrying a heartbeat that is not newer
   (:func:`oilline.tagcodec.counter_newer`) than the last accepted one is
   refused entirely: after a network partition a delayed copy of the
   controller's last write must not reach the plant once the link heals.
3. **Active controller**: the connection that last wrote an accepted
   heartbeat. While one is active, a write from any other connection is
   refused unless it carries a newer heartbeat (a holding-register write):
   that takes over (a restarted controller reconnects with the next counter
   value). Run-coil and trip-reset writes, which carry no heartbeat, are
   therefore accepted only from the active controller. The active controller
   is cleared when its connection closes or the station watchdog expires;
   with none active, an allowed writer's writes are accepted (a controller
   writes its coils before its first heartbeat).

Refusals are counted by reason, logged at most once per peer host and reason
a minute, and written (with the same limit, and the count suppressed in
between) to the plant's event log.
"""

from __future__ import annotations

import ipaddress
import itertools
import logging
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from oilline.tagcodec import counter_newer
from plant_sim.eventlog import EventLog

__all__ = ["Peer", "new_connection_id", "WriteGuard", "REFUSAL_REASONS", "HEARTBEAT"]

log = logging.getLogger("plant_sim.guard")

HEARTBEAT = "heartbeat"
REFUSAL_REASONS = (
    "writer_not_allowed",
    "not_active_controller",
    "stale_heartbeat",
    "invalid_value",
    "illegal_address",
    "command_refused",
)
Reason = Literal[
    "writer_not_allowed", "not_active_controller", "stale_heartbeat", "invalid_value", "illegal_address",
    "command_refused",
]
_IDS = itertools.count(1)


def new_connection_id() -> int:
    """A process-wide unique id for a client connection (Modbus TCP connection, OPC UA session)."""
    return next(_IDS)


@dataclass(frozen=True)
class Peer:
    """One client connection: protocol, remote address and a connection id."""

    protocol: Literal["modbus", "opcua"]
    host: str
    port: int
    conn: int = field(default_factory=new_connection_id)

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.protocol} {host}:{self.port} #{self.conn}"


def _address(host: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    try:
        addr = ipaddress.ip_address(host.split("%", 1)[0])
    except ValueError:
        return None
    if isinstance(addr, ipaddress.IPv6Address) and addr.ipv4_mapped is not None:
        return addr.ipv4_mapped  # ::ffff:10.0.0.5 on a dual-stack socket is 10.0.0.5
    return addr


class WriteGuard:
    """Allowed writers, the active controller and the heartbeat-freshness rule for every face.

    Parameters
    ----------
    allowed_writers : iterable of str
        IP addresses or CIDR networks (validated by :class:`plant_sim.plc.PlcConfig`).
    events : EventLog
        Where refusals and active-controller changes are written.
    log_interval_s : float
        At most one log line (and event) per peer host and reason in this time. [s]
    clock : callable
        Monotonic clock for the rate limit. [s]
    """

    def __init__(
        self,
        allowed_writers: Iterable[str],
        events: EventLog,
        log_interval_s: float = 60.0,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.allowed_writers = tuple(allowed_writers)
        self.networks = [ipaddress.ip_network(w, strict=False) for w in self.allowed_writers]
        self.events = events
        self.log_interval_s = log_interval_s
        self._clock = clock
        self.active: Peer | None = None
        self.heartbeat: int | None = None
        """The last accepted heartbeat; None until the first one."""
        self.refused: Counter[str] = Counter()
        self._last_logged: dict[tuple[str, str], float] = {}
        self._suppressed: Counter[tuple[str, str]] = Counter()

    # ---------------------------------------------------------------- the rules
    def writer_allowed(self, peer: Peer | None) -> bool:
        """Is the peer's address inside ``allowed_writers``? (None, an unknown peer: no.)"""
        if peer is None:
            return False
        addr = _address(peer.host)
        return addr is not None and any(addr.version == n.version and addr in n for n in self.networks)

    def check(self, peer: Peer, changes: Mapping[str, object]) -> tuple[Reason, str] | None:
        """Refusal (reason, message) of an allowed writer's validated write, or None to accept it."""
        hb = changes.get(HEARTBEAT)
        if hb is not None and self.heartbeat is not None and not counter_newer(int(hb), self.heartbeat):  # type: ignore[call-overload]
            return "stale_heartbeat", f"heartbeat {hb} is not newer than the last accepted {self.heartbeat}"
        if self.active is not None and peer != self.active and hb is None:
            return "not_active_controller", (
                f"{self.active} is the active controller; another connection may only take over with a "
                f"newer heartbeat than {self.heartbeat}"
            )
        return None

    def accept(self, peer: Peer, changes: Mapping[str, object], t_s: float | None = None) -> None:
        """A write went through: a heartbeat in it becomes the reference, its writer the active controller."""
        hb = changes.get(HEARTBEAT)
        if hb is None:
            return
        hb = int(hb)  # type: ignore[call-overload]
        if self.heartbeat is None or counter_newer(hb, self.heartbeat):
            self.heartbeat = hb
        if self.active != peer:
            previous, self.active = self.active, peer
            reason = "takeover with a newer heartbeat" if previous is not None else "first accepted heartbeat"
            log.warning("active controller: %s (%s; previous %s)", peer, reason, previous)
            self.events.record("active_controller", peer=str(peer),
                               detail={"previous": None if previous is None else str(previous),
                                       "reason": reason, "heartbeat": hb}, t_s=t_s)

    def clear_active(self, why: str, peer: Peer | None = None) -> None:
        """No active controller any more (its connection closed: pass it as ``peer``; the watchdog)."""
        if self.active is None or (peer is not None and peer != self.active):
            return
        previous, self.active = self.active, None
        log.warning("active controller %s cleared: %s", previous, why)
        self.events.record("active_controller", peer=None,
                           detail={"previous": str(previous), "reason": why, "heartbeat": self.heartbeat})

    # ---------------------------------------------------------------- refusals
    def refuse(self, peer: Peer | None, reason: Reason, message: str, **detail: Any) -> None:
        """Count a refused write; log it and write it to the event log (rate-limited)."""
        self.refused[reason] += 1
        host = peer.host if peer is not None else "?"
        key = (host, reason)
        now = self._clock()
        last = self._last_logged.get(key)
        if last is not None and now - last < self.log_interval_s:
            self._suppressed[key] += 1
            return
        self._last_logged[key] = now
        suppressed = self._suppressed.pop(key, 0)
        more = f" ({suppressed} more since the last report)" if suppressed else ""
        log.warning("refused write from %s: %s: %s%s", peer, reason, message, more)
        self.events.record("write_refused", peer=None if peer is None else str(peer),
                           detail={"reason": reason, "message": message, "suppressed": suppressed, **detail})

    @property
    def refused_total(self) -> int:
        return sum(self.refused.values())

    def describe(self) -> dict[str, Any]:
        return {
            "allowed_writers": list(self.allowed_writers),
            "active_controller": None if self.active is None else str(self.active),
            "heartbeat_accepted": self.heartbeat,
            "refused_by_reason": {r: self.refused.get(r, 0) for r in REFUSAL_REASONS},
        }
