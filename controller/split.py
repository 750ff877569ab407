"""Flow demand -> station speeds: the steady load split, tabulated for the control cycle.

The table is built once from the physics at the design viscosity
(``steady_point_for_flow``) over the flow range the stations can hold
within every limit, all of them running; a demand outside that range is
clipped to it, which is what the PID's anti-windup sees as saturation.
"""

from __future__ import annotations

import numpy as np

from oilline.config import PlantConfig
from oilline.hydraulics.line import BAR, Line
from oilline.hydraulics.pump import speed_for_pressure_rise
from oilline.hydraulics.steady import (
    SplitRule,
    feasible_flow_range,
    steady_flow,
    steady_point_for_flow,
)

__all__ = ["SplitMap"]


class SplitMap:
    """Speeds for a flow demand under the configured split rule, and the head station's speeds alone."""

    def __init__(self, config: PlantConfig, rule: SplitRule = "centre", suction_margin_bar: float = 0.5, points: int = 121):
        self.config = config
        self.line = Line.from_config(config)
        self.viscosity_m2_s = config.pipeline.viscosity_m2_s
        self.flow_min_m3_s, self.flow_max_m3_s = feasible_flow_range(self.line, self.viscosity_m2_s, suction_margin_bar)
        self._q = np.linspace(self.flow_min_m3_s, self.flow_max_m3_s, points)
        pts = [steady_point_for_flow(self.line, q, self.viscosity_m2_s, rule, suction_margin_bar) for q in self._q]
        self._table = [np.array([p.speeds[k] for p in pts]) for k in range(len(config.pipeline.stations))]
        """One column of speeds per station over the flow grid."""
        self.rule = rule
        self.suction_margin_bar = suction_margin_bar

    @property
    def stations(self) -> int:
        return len(self._table)

    def speeds(self, flow_m3_s: float) -> tuple[float, ...]:
        q = min(max(flow_m3_s, self.flow_min_m3_s), self.flow_max_m3_s)
        return tuple(float(np.interp(q, self._q, column)) for column in self._table)

    def clip(self, flow_m3_s: float) -> float:
        return min(max(flow_m3_s, self.flow_min_m3_s), self.flow_max_m3_s)

    def flow_for_speeds(self, speeds) -> float:
        """Steady flow of the design model for given speeds: the flow demand a speed pair stands for. [m^3/s]"""
        return steady_flow(self.line, speeds, self.viscosity_m2_s)

    def head_alone_speed(self, flow_m3_s: float) -> float:
        """The head station's speed that holds ``flow_m3_s`` with every other station on its bypass. [-]"""
        line = self.line
        total = line.friction_gradient_pa_m(flow_m3_s, self.viscosity_m2_s) * line.pipeline.length_m
        total += line.static_back_pressure_pa
        st = line.pipeline.stations[0]
        return speed_for_pressure_rise(max(total, 0.0), flow_m3_s, st.pump, line.pipeline.density_kg_m3)

    def head_alone_pressures_bar(self, flow_m3_s: float) -> tuple[float, ...]:
        """The head station's discharge, then every other station's suction, with the head station alone at a
        steady flow. [bar]"""
        line = self.line
        p = line.pipeline
        grad = line.friction_gradient_pa_m(flow_m3_s, self.viscosity_m2_s)
        total = grad * p.length_m + line.static_back_pressure_pa  # the head station's rise: the whole balance
        base = line.rise_free_pressure_pa(grad)
        return tuple(float(base[i] + total) / BAR for i in line.station_index)
