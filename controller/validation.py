"""Measurement validation: nothing unchecked reaches the estimator or the pumps.

Each cycle every reading is checked for: no reading (read failure, bad
quality), NaN, outside its engineering range, frozen (identical for N cycles
where noise is expected), and an incredible jump from the last good value.
A bad reading is replaced by the last good one and flagged; a jump that
persists for a few cycles is a new level, not a spike, and is accepted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from controller.base import ProcessValues
from controller.settings import ValidationSettings
from oilpipe.config import PipelineConfig
from oilpipe.signals import FLOW, measurement_names, route_tag, station_tag

__all__ = ["SignalRanges", "default_ranges", "Validator", "Verdict"]

SignalRanges = dict[str, tuple[float, float]]
ACCEPT_JUMP_AFTER = 3


def default_ranges(pipeline: PipelineConfig) -> SignalRanges:
    """Transmitter ranges when no tag table is given: what a real line's instruments would span."""
    ranges: SignalRanges = {}
    for name in measurement_names(pipeline):
        if name == FLOW:
            ranges[name] = (-0.1, 2.0)
        elif name.endswith("_speed"):
            ranges[name] = (0.0, 1.5)
        else:
            ranges[name] = (0.0, 100.0)
    return ranges


@dataclass
class _Track:
    last_good: float | None = None
    last_raw: float | None = None
    same_count: int = 0
    jump_count: int = 0


@dataclass(frozen=True)
class Verdict:
    pv: ProcessValues
    reasons: dict[str, str]
    """Tag name -> why it is bad this cycle (missing, nan, range, frozen, jump)."""


@dataclass
class Validator:
    pipeline: PipelineConfig
    settings: ValidationSettings
    ranges: SignalRanges = field(default_factory=dict)
    _tracks: dict[str, _Track] = field(default_factory=dict, init=False)

    def __post_init__(self) -> None:
        if not self.ranges:
            self.ranges = default_ranges(self.pipeline)
        self._stations = [s.name for s in self.pipeline.stations[:2]]
        self._route = [route_tag(km) for km in self.pipeline.route_points_km]

    def _max_step(self, name: str) -> float:
        if name == FLOW:
            return self.settings.flow_max_step_m3_s
        if name.endswith("_pressure_bar"):
            return self.settings.pressure_max_step_bar
        return math.inf

    def _check(self, name: str, value: float | None) -> tuple[float, str | None]:
        tr = self._tracks.setdefault(name, _Track())
        reason = None
        if value is None:
            reason = "missing"
        elif math.isnan(value):
            reason = "nan"
        else:
            lo, hi = self.ranges.get(name, (-math.inf, math.inf))
            if not lo <= value <= hi:
                reason = "range"
        if reason is None and not name.endswith("_speed"):
            tr.same_count = tr.same_count + 1 if value == tr.last_raw else 1
            tr.last_raw = value
            if tr.same_count >= self.settings.frozen_cycles:
                reason = "frozen"
        if reason is None and tr.last_good is not None and abs(value - tr.last_good) > self._max_step(name):
            tr.jump_count += 1
            if tr.jump_count < ACCEPT_JUMP_AFTER:
                reason = "jump"
        if reason is None:
            tr.jump_count = 0
            tr.last_good = value
            return value, None
        fallback = tr.last_good if tr.last_good is not None else math.nan
        return fallback, reason

    def _running(self, readings: dict) -> tuple[bool, bool]:
        """The stations' run feedback where the PLCs report it; a station without it counts as running."""
        out = []
        for name in self._stations:
            v = readings.get(station_tag(name, "running"))
            out.append(True if v is None else bool(v))
        return out[0], out[1]

    def last_good(self, name: str) -> float | None:
        tr = self._tracks.get(name)
        return tr.last_good if tr else None

    def validate(self, readings: dict[str, float | None], t_s: float) -> Verdict:
        reasons: dict[str, str] = {}
        values: dict[str, float] = {}
        for name in self.ranges:
            v, why = self._check(name, readings.get(name))
            values[name] = v
            if why:
                reasons[name] = why
        def pair(role: str) -> tuple[float, float]:
            return values[station_tag(self._stations[0], role)], values[station_tag(self._stations[1], role)]

        pv = ProcessValues(
            t_s=t_s,
            flow_m3_s=values[FLOW],
            speeds=pair("speed"),
            suction_bar=pair("suction_pressure_bar"),
            discharge_bar=pair("discharge_pressure_bar"),
            route_pressure_bar=tuple(values[r] for r in self._route),
            running=self._running(readings),
            bad=frozenset(reasons),
        )
        return Verdict(pv=pv, reasons=reasons)
