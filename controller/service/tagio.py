"""One tag interface over either protocol, with a quality-stamped cache.

A *driver* (``io_modbus.ModbusDriver`` or ``io_opcua.OpcuaDriver``) knows
one protocol: connect, read the input tags, read the command tags, write
command tags, close. :class:`TagInterface` is the coordinator above it (as
Home Assistant's update coordinator is above a device):

- one fetch method, :meth:`TagInterface.refresh`, called once per cycle;
- failures sorted into categories (``timeout``, ``connection``,
  ``refused``, ``protocol``) and counted; logging on state changes only,
  not on every failed poll;
- availability derived from the last result; listeners on availability
  changes return an unsubscribe callable;
- reconnection with a doubling delay capped at ``reconnect_max_s``: a
  refresh while the delay runs returns at once, so a dead plant never
  turns the cycle into a busy loop;
- a cache of every tag value stamped with its quality and the monotonic
  time it was read; :meth:`measurements` hands the controller only good,
  fresh values (``None`` otherwise), so a bad or stale value never reaches
  the pumps.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Literal, Protocol

from oilline.tagcodec import Reading
from oilline.tags import TagTable

__all__ = [
    "Quality",
    "FailureCategory",
    "LinkError",
    "TagValue",
    "TagDriver",
    "TagInterface",
]

log = logging.getLogger("controller.service.tagio")

Quality = Literal["good", "bad", "stale", "no_link"]
FailureCategory = Literal["timeout", "connection", "refused", "protocol"]


class LinkError(Exception):
    """A request to the plant failed; ``category`` sorts it."""

    def __init__(self, category: FailureCategory, message: str):
        super().__init__(message)
        self.category = category


@dataclass(frozen=True)
class TagValue:
    """A cached tag value: what was read, its quality, and when (monotonic seconds)."""

    value: float | int | bool | None
    quality: Quality
    read_at: float
    status: str = "good"
    """The driver's reading status: good, nan, out_of_range, no_reading."""


class TagDriver(Protocol):
    """One protocol's client. Every method raises :class:`LinkError` on failure."""

    name: str

    @property
    def connected(self) -> bool: ...

    async def connect(self) -> None: ...

    async def close(self) -> None: ...

    async def abort(self) -> None:
        """Drop a failed link so that nothing it still queues reaches the plant (a TCP reset)."""
        ...

    async def read_inputs(self) -> dict[str, Reading]:
        """Every input-register tag (measurements with their quality, status tags)."""
        ...

    async def read_commands(self) -> dict[str, object]:
        """The command tags' current values (coils and holding registers)."""
        ...

    async def read_states(self) -> dict[str, bool]:
        """The discrete inputs."""
        ...

    async def write(self, values: Mapping[str, object], timeout_s: float | None = None) -> None:
        """Write command tags: coils first, then holding registers by address (lockstep step last)."""
        ...


AvailabilityListener = Callable[[bool, str], None]


class TagInterface:
    """The controller's single view of the plant's tags."""

    def __init__(
        self,
        driver: TagDriver,
        table: TagTable,
        stale_after_s: float,
        reconnect_min_s: float,
        reconnect_max_s: float,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.driver = driver
        self.table = table
        self.stale_after_s = stale_after_s
        self.reconnect_min_s = reconnect_min_s
        self.reconnect_max_s = reconnect_max_s
        self.clock = clock
        self.cache: dict[str, TagValue] = {}
        self.available = False
        self.last_error = "not connected yet"
        self.failures: dict[str, int] = {"timeout": 0, "connection": 0, "refused": 0, "protocol": 0}
        self.connects = 0
        self._delay = reconnect_min_s
        self._next_attempt = 0.0
        self._listeners: list[AvailabilityListener] = []
        self._measurements = [t.name for t in table.measurements]

    # ---------------------------------------------------------------- listeners
    def add_listener(self, fn: AvailabilityListener) -> Callable[[], None]:
        """``fn(available, reason)`` on every change of availability; returns the unsubscribe callable."""
        self._listeners.append(fn)
        return lambda: self._listeners.remove(fn) if fn in self._listeners else None

    def _set_available(self, available: bool, reason: str) -> None:
        if available == self.available:
            return
        self.available = available
        if available:
            log.info("plant link up (%s)", self.driver.name)
        else:
            log.warning("plant link down (%s): %s", self.driver.name, reason)
        for fn in list(self._listeners):
            try:
                fn(available, reason)
            except Exception:
                log.exception("availability listener failed")

    # ---------------------------------------------------------------- connection
    def seconds_to_next_attempt(self) -> float:
        """How long a refresh would wait before it tries to reconnect (0 when connected). [s]"""
        if self.driver.connected:
            return 0.0
        return max(self._next_attempt - self.clock(), 0.0)

    async def _ensure_connected(self) -> bool:
        if self.driver.connected:
            return True
        now = self.clock()
        if now < self._next_attempt:
            return False
        try:
            await self.driver.connect()
        except LinkError as exc:
            self._failed(exc)
            return False
        self.connects += 1
        self._delay = self.reconnect_min_s
        return True

    def _failed(self, exc: LinkError) -> None:
        self.failures[exc.category] = self.failures.get(exc.category, 0) + 1
        if str(exc) != self.last_error:
            log.debug("plant link: %s (%s)", exc, exc.category)
        self.last_error = f"{exc.category}: {exc}"
        self._next_attempt = self.clock() + self._delay
        self._delay = min(self._delay * 2.0, self.reconnect_max_s)
        self._set_available(False, self.last_error)
        for name, tv in self.cache.items():
            if tv.quality == "good":
                self.cache[name] = TagValue(tv.value, "no_link", tv.read_at, tv.status)

    async def drop(self, exc: LinkError) -> None:
        """A failed request: abort the link (a reset, so no stale frame is ever delivered); reconnect next."""
        self._failed(exc)
        await self._close_quietly(abort=True)

    async def _close_quietly(self, abort: bool = False) -> None:
        closer = getattr(self.driver, "abort", None) if abort else None
        try:
            await asyncio.wait_for(closer() if callable(closer) else self.driver.close(), timeout=1.0)
        except Exception:  # closing a broken link may fail in any way; it is closed either way
            log.debug("closing the plant link failed", exc_info=True)

    async def close(self) -> None:
        await self._close_quietly()
        self.available = False

    # ---------------------------------------------------------------- the fetch
    async def refresh(self) -> bool:
        """Read every input tag into the cache; True when the plant answered."""
        if not await self._ensure_connected():
            return False
        try:
            readings = await self.driver.read_inputs()
        except LinkError as exc:
            await self.drop(exc)
            return False
        now = self.clock()
        for name, r in readings.items():
            self.cache[name] = TagValue(r.value, "good" if r.good else "bad", now, r.status)
        self._set_available(True, "answered")
        return True

    async def read_commands(self) -> dict[str, object] | None:
        """The plant's current command tags (for a take-over); None when the link fails."""
        if not await self._ensure_connected():
            return None
        try:
            return await self.driver.read_commands()
        except LinkError as exc:
            await self.drop(exc)
            return None

    async def write(self, values: Mapping[str, object], timeout_s: float | None = None) -> bool:
        """Write command tags; False (nothing more is written this cycle) when the link is down or fails."""
        if not self.available or not self.driver.connected:
            return False
        try:
            await self.driver.write(values, timeout_s)
        except LinkError as exc:
            if exc.category == "refused":  # the plant answered: the link is fine, the request was not
                self.failures["refused"] += 1
                log.warning("plant refused a write: %s", exc)
                return False
            await self.drop(exc)
            return False
        return True

    # ---------------------------------------------------------------- the cache
    def value(self, name: str) -> float | int | bool | None:
        tv = self.cache.get(name)
        return None if tv is None else tv.value

    def quality(self, name: str) -> Quality:
        tv = self.cache.get(name)
        if tv is None:
            return "no_link"
        if tv.quality == "good" and self.clock() - tv.read_at > self.stale_after_s:
            return "stale"
        return tv.quality

    def usable(self, name: str) -> float | int | bool | None:
        """The value when its quality is good and it is fresh; else None."""
        tv = self.cache.get(name)
        if tv is None or self.quality(name) != "good":
            return None
        return tv.value

    def measurements(self) -> dict[str, float | None]:
        """Measurement tags for the validator: good and fresh values, None for anything else."""
        out: dict[str, float | None] = {}
        for name in self._measurements:
            v = self.usable(name)
            out[name] = None if v is None or not math.isfinite(float(v)) else float(v)
        return out

    def snapshot(self) -> dict[str, tuple[float | None, str, str]]:
        """Measurement tags as ``{name: (value, quality, status)}`` for the historian."""
        out: dict[str, tuple[float | None, str, str]] = {}
        for name in self._measurements:
            tv = self.cache.get(name)
            v = None if tv is None or tv.value is None else float(tv.value)
            out[name] = (v, self.quality(name), tv.status if tv else "no_reading")
        return out
