"""Measurement validation: nothing unchecked reaches the estimator or the pumps.

Each cycle every reading is checked, first on its own: no reading (read
failure, bad quality), NaN, outside its engineering range, frozen
(identical for N cycles where noise is expected), and an incredible jump
from the last good value. Then against all the others
(``controller.redundancy``): the flow meters, the pump curves and the
pressure transmitters over-determine the line, so a transmitter that lies
(a bias, a drift) is found and excluded, and a jump that persists is a new
level only when the rest of the line agrees.

A bad or excluded reading is replaced by the reconciled value (the model's
estimate from the other transmitters) when the others determine it
(``substituted``), otherwise by its last good value and flagged ``bad``. The
flow is only substituted while at least one flow meter is in the fit: the
pump curves alone cross-check the meters, they do not replace both.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

from controller.base import ProcessValues
from controller.redundancy import Reconciler, Reconciliation
from controller.settings import ValidationSettings
from oilline.config import PipelineConfig
from oilline.signals import FLOW, measurement_names, route_tag, station_tag

__all__ = ["SignalRanges", "default_ranges", "Validator", "Verdict"]

log = logging.getLogger(__name__)

SignalRanges = dict[str, tuple[float, float]]
ACCEPT_JUMP_AFTER = 3
JUMP_SIGMAS = 6.0
"""A change between two samples beyond this many of their noise sigmas is not noise."""
SUBSTITUTE_MAX_SIGMA = {"flow": 0.01, "pressure": 0.5}
"""A reconciled value replaces a bad reading only when it is known this well. [m^3/s], [bar]"""


def default_ranges(pipeline: PipelineConfig) -> SignalRanges:
    """Transmitter ranges when no tag table is given: what a real line's instruments would span."""
    ranges: SignalRanges = {}
    for name in measurement_names(pipeline):
        if name.endswith("_m3_s"):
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
    """Tag name -> why it is bad this cycle (missing, nan, range, frozen, jump, bias, drift)."""
    values: dict[str, float] = field(default_factory=dict)
    """Every measurement as handed on: the reading, or its substitute or last good value."""
    reconciliation: Reconciliation | None = None


@dataclass
class Validator:
    pipeline: PipelineConfig
    settings: ValidationSettings
    ranges: SignalRanges = field(default_factory=dict)
    cycle_s: float = 2.0
    _tracks: dict[str, _Track] = field(default_factory=dict, init=False)

    def __post_init__(self) -> None:
        if not self.ranges:
            self.ranges = default_ranges(self.pipeline)
        self._stations = [s.name for s in self.pipeline.stations]
        self._route = [route_tag(km) for km in self.pipeline.route_points_km]
        self.reconciler: Reconciler | None = (
            Reconciler(self.pipeline, self.settings.redundancy, self.cycle_s) if self.settings.redundancy.enabled
            else None
        )

    def _max_step(self, name: str) -> float:
        """The largest credible change in one cycle: the configured step, or what the transmitter's own
        noise (as the cross-check has learned it) makes of two samples, whichever is larger."""
        if name.endswith("_m3_s"):
            step = self.settings.flow_max_step_m3_s
        elif name.endswith("_pressure_bar"):
            step = self.settings.pressure_max_step_bar
        else:
            return math.inf
        if self.reconciler is not None and name in self.reconciler.model.index:
            step = max(step, JUMP_SIGMAS * math.sqrt(2.0) * self.reconciler.sigma(name))
        return step

    def _check(self, name: str, value: float | None) -> tuple[str | None, bool]:
        """Why the reading is bad on its own (or None), and whether it is a persistent jump to confirm."""
        tr = self._tracks.setdefault(name, _Track())
        if value is None:
            return "missing", False
        if math.isnan(value):
            return "nan", False
        lo, hi = self.ranges.get(name, (-math.inf, math.inf))
        if not lo <= value <= hi:
            return "range", False
        if not name.endswith("_speed"):
            tr.same_count = tr.same_count + 1 if value == tr.last_raw else 1
            tr.last_raw = value
            if tr.same_count >= self.settings.frozen_cycles:
                return "frozen", False
        if tr.last_good is not None and abs(value - tr.last_good) > self._max_step(name):
            tr.jump_count += 1
            return (None, True) if tr.jump_count >= ACCEPT_JUMP_AFTER else ("jump", False)
        tr.jump_count = 0
        return None, False

    def _running(self, readings: dict) -> tuple[bool, ...]:
        """The stations' run feedback where the PLCs report it; a station without it counts as running."""
        out = []
        for name in self._stations:
            v = readings.get(station_tag(name, "running"))
            out.append(True if v is None else bool(v))
        return tuple(out)

    def last_good(self, name: str) -> float | None:
        tr = self._tracks.get(name)
        return tr.last_good if tr else None

    def validate(self, readings: dict[str, float | None], t_s: float) -> Verdict:
        reasons: dict[str, str] = {}
        candidates: set[str] = set()
        raw: dict[str, float | None] = {name: readings.get(name) for name in self.ranges}
        for name, v in raw.items():
            why, candidate = self._check(name, v)
            if why:
                reasons[name] = why
            if candidate:
                candidates.add(name)
        running = self._running(readings)
        speeds = tuple(
            self._speed(station_tag(n, "speed"), raw, reasons) for n in self._stations
        )
        rec = None
        if self.reconciler is not None:
            usable = frozenset(n for n in raw if n not in reasons)
            try:
                rec = self.reconciler.update(raw, usable, candidates, speeds, running, t_s)
            except Exception:  # a numerical failure costs this cycle's cross-check, never the cycle
                log.exception("transmitter cross-check failed at t=%.1f s", t_s)
            if rec is not None:
                for name, ex in rec.excluded.items():
                    # The others' verdict names the fault better than "jump" (a level against the last good
                    # value); a reading that is missing, NaN, out of range or frozen keeps that reason.
                    if name in raw and reasons.get(name, "jump") == "jump":
                        reasons[name] = ex.reason
        values: dict[str, float] = {}
        substituted: set[str] = set()
        for name, v in raw.items():
            tr = self._tracks[name]
            if name not in reasons:
                tr.last_good = float(v)  # type: ignore[arg-type]
                tr.jump_count = 0
                values[name] = float(v)  # type: ignore[arg-type]
                continue
            sub = self._substitute(name, rec)
            if sub is not None:
                values[name] = sub
                substituted.add(name)
            else:
                values[name] = tr.last_good if tr.last_good is not None else math.nan

        def per_station(role: str) -> tuple[float, ...]:
            return tuple(values.get(station_tag(n, role), math.nan) for n in self._stations)

        pv = ProcessValues(
            t_s=t_s,
            flow_m3_s=values.get(FLOW, math.nan),
            speeds=per_station("speed"),
            suction_bar=per_station("suction_pressure_bar"),
            discharge_bar=per_station("discharge_pressure_bar"),
            route_pressure_bar=tuple(values.get(r, math.nan) for r in self._route),
            running=running,
            bad=frozenset(n for n in reasons if n not in substituted),
            substituted=frozenset(substituted),
        )
        return Verdict(pv=pv, reasons=reasons, values=values, reconciliation=rec)

    def _speed(self, tag: str, raw: dict[str, float | None], reasons: dict[str, str]) -> float:
        """A station's speed for the line model: the feedback, or its last good value."""
        v = raw.get(tag)
        if tag not in reasons and v is not None:
            return float(v)
        last = self.last_good(tag)
        return last if last is not None else 0.0

    def _substitute(self, name: str, rec: Reconciliation | None) -> float | None:
        """The reconciled value of a bad reading, when the others determine it."""
        if rec is None or not rec.determinate or name not in rec.estimates:
            return None
        kind = "flow" if name.endswith("_m3_s") else "pressure" if name.endswith("_bar") else None
        if kind is None or rec.sigmas[name] > SUBSTITUTE_MAX_SIGMA[kind]:
            return None
        if kind == "flow" and not any(t.endswith("_m3_s") for t in rec.used):
            return None
        return rec.estimates[name]
