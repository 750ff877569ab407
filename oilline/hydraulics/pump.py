"""Pump-station characteristic H = a0 n^2 - a1 Q^2 with a bypass check valve.

A station whose pumps cannot lift the flow (stopped, or too slow for the
flow that the other station pushes through) passes it through its bypass
check valve with no head gain: the station never acts as a throttle and
never drives flow backwards.
"""

from __future__ import annotations

import math

from oilline.config import G_M_S2, PumpCurve

__all__ = ["pump_head_m", "station_pressure_rise_pa", "speed_for_pressure_rise"]


def pump_head_m(speed: float, flow_m3_s: float, curve: PumpCurve) -> float:
    """Head of the running pumps, eq. (10)-(11): a0 n^2 - a1 Q^2, floored at 0 by the bypass. [m]

    Parameters
    ----------
    speed : float
        Relative pump speed n (1 = rated). [-]
    flow_m3_s : float
        Flow through the station. [m^3/s]
    """
    head = curve.a0_m * speed * speed - curve.a1_s2_m5 * flow_m3_s * flow_m3_s
    return head if head > 0.0 else 0.0


def station_pressure_rise_pa(speed: float, flow_m3_s: float, curve: PumpCurve, density_kg_m3: float) -> float:
    """Discharge minus suction pressure of a station, rho g H. [Pa]"""
    return density_kg_m3 * G_M_S2 * pump_head_m(speed, flow_m3_s, curve)


def speed_for_pressure_rise(rise_pa: float, flow_m3_s: float, curve: PumpCurve, density_kg_m3: float) -> float:
    """Inverse of :func:`station_pressure_rise_pa` for a positive rise. [-]"""
    head = rise_pa / (density_kg_m3 * G_M_S2)
    return math.sqrt(max(head + curve.a1_s2_m5 * flow_m3_s**2, 0.0) / curve.a0_m)
