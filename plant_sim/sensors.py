"""Field instruments: noise and faults between the true plant state and the tags.

Signal names are the tag names of the tag table (``oilline.signals``). A reading is a float, NaN (the
transmitter sends NaN), or ``None`` (no reading: dropout).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from oilline.config import PipelineConfig
from oilline.scenarios import NoiseConfig, SensorFaultEvent
from oilline.signals import FLOW, HEAD_FLOW, TANK_PRESSURE, route_tag, station_tag
from plant_sim.model import PlantOutputs

__all__ = [
    "true_signals",
    "ActiveFault",
    "Sensors",
    "OUT_OF_RANGE",
]

OUT_OF_RANGE = math.inf
"""Marker for a transmitter's out-of-range code; the wire encodes it as its error value."""


def true_signals(out: PlantOutputs, pipeline: PipelineConfig) -> dict[str, float]:
    sig = {FLOW: out.flow_m3_s}
    for k, s in enumerate(pipeline.stations):
        sig[station_tag(s.name, "suction_pressure_bar")] = out.suction_bar[k]
        sig[station_tag(s.name, "discharge_pressure_bar")] = out.discharge_bar[k]
        sig[station_tag(s.name, "speed")] = out.speeds[k]
    for km, v in zip(pipeline.route_points_km, out.route_pressure_bar, strict=True):
        sig[route_tag(km)] = v
    sig[TANK_PRESSURE] = out.tank_pressure_bar
    sig[HEAD_FLOW] = out.head_flow_m3_s
    return sig


@dataclass
class ActiveFault:
    event: SensorFaultEvent
    held: float | None = None

    def active(self, t_s: float) -> bool:
        return self.event.t_s <= t_s + 1e-9 and (self.event.end_s is None or t_s < self.event.end_s - 1e-9)


SEPARATE_STREAMS: dict[str, int] = {HEAD_FLOW: 1}
"""Transmitters added after the first ones, each with its own noise stream: ``default_rng([seed, key])``.

The original transmitters draw from ``default_rng(seed)`` in register order, one draw each per
cycle; a transmitter added later must not shift that stream, or every existing scenario's noise,
and with it every result, would change.
"""


@dataclass
class Sensors:
    """Noise (seeded streams per run) and faults, applied to the true signals each cycle.

    The original transmitters share one stream (``default_rng(seed)``); the ones in
    :data:`SEPARATE_STREAMS` (the head-station flow meter) each draw from their own.
    """

    noise: NoiseConfig
    names: list[str]
    faults: list[ActiveFault] = field(default_factory=list)
    _rng: np.random.Generator = field(init=False, repr=False)
    _main: list[str] = field(init=False, repr=False)
    _extra: dict[str, np.random.Generator] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.noise.seed)
        self._main = [n for n in self.names if n not in SEPARATE_STREAMS]
        self._extra = {
            n: np.random.default_rng([self.noise.seed, SEPARATE_STREAMS[n]]) for n in self.names if n in SEPARATE_STREAMS
        }
        unknown = [f.event.tag for f in self.faults if f.event.tag not in self.names]
        if unknown:
            raise ValueError(f"sensor fault on unknown tag(s) {unknown}; tags are {self.names}")

    def add_fault(self, event: SensorFaultEvent) -> None:
        if event.tag not in self.names:
            raise ValueError(f"sensor fault on unknown tag {event.tag!r}; tags are {self.names}")
        self.faults.append(ActiveFault(event))

    def clear_faults(self) -> None:
        self.faults.clear()

    def _sigma(self, name: str) -> float:
        if name in (FLOW, HEAD_FLOW):
            return self.noise.flow_sigma_m3_s
        if name.endswith("_pressure_bar"):
            return self.noise.pressure_sigma_bar
        if name.endswith("_speed"):
            return self.noise.speed_sigma
        return 0.0

    def read(self, true: dict[str, float], t_s: float) -> dict[str, float | None]:
        # One normal draw per tag and cycle, in a fixed order, so a fault never shifts the noise stream.
        draws = dict(zip(self._main, self._rng.standard_normal(len(self._main)), strict=True))
        for name, rng in self._extra.items():
            draws[name] = rng.standard_normal()
        readings: dict[str, float | None] = {
            name: true[name] + self._sigma(name) * float(draws[name]) for name in self.names
        }
        for f in self.faults:
            if not f.active(t_s):
                f.held = None
                continue
            ev = f.event
            value = readings[ev.tag]
            if ev.fault == "freeze":
                if f.held is None:
                    f.held = value
                readings[ev.tag] = f.held
            elif ev.fault == "bias":
                readings[ev.tag] = None if value is None else value + ev.magnitude
            elif ev.fault == "drift":
                readings[ev.tag] = None if value is None else value + ev.magnitude * (t_s - ev.t_s)
            elif ev.fault == "spike":
                # One sample off at the fault's start; the value is clean again from the next cycle.
                if f.held is None:
                    f.held = 1.0
                    readings[ev.tag] = None if value is None else value + ev.magnitude
            elif ev.fault == "nan":
                readings[ev.tag] = math.nan
            elif ev.fault == "dropout":
                readings[ev.tag] = None
            elif ev.fault == "out_of_range":
                readings[ev.tag] = OUT_OF_RANGE
        return readings
