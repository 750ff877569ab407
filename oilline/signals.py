"""Signal names: one spelling for the simulator, the tag table and the controller.

``flow_m3_s``, ``<station>_suction_pressure_bar``,
``<station>_discharge_pressure_bar``, ``<station>_speed``,
``route_<km>km_pressure_bar``, ``tank_pressure_bar``, ``head_flow_m3_s`` (the
head-station meter at the NPS-1 outlet), with ``<station>`` the station name in
lower case (``nps1``).
"""

from __future__ import annotations

from functools import lru_cache

from oilline.config import PipelineConfig

__all__ = ["FLOW", "HEAD_FLOW", "TANK_PRESSURE", "station_tag", "route_tag", "measurement_names"]

FLOW = "flow_m3_s"
"""The flow meter at the tank-farm inlet (the controlled flow)."""
HEAD_FLOW = "head_flow_m3_s"
"""The head-station flow meter at the NPS-1 outlet (0 km)."""
TANK_PRESSURE = "tank_pressure_bar"


@lru_cache(maxsize=4096)  # pure, and asked for dozens of times a cycle
def station_tag(station_name: str, role: str) -> str:
    """Tag name of a per-station signal: ``station_tag("NPS2", "run") == "nps2_run"``."""
    return f"{station_name.lower()}_{role}"


@lru_cache(maxsize=1024)
def route_tag(km: float) -> str:
    """Tag name of the pressure transmitter at a route point: ``route_76km_pressure_bar``."""
    return f"route_{km:g}km_pressure_bar".replace(".", "p")


def measurement_names(pipeline: PipelineConfig) -> list[str]:
    """Every measured signal of the line, in the order of the register map."""
    names = [FLOW]
    for s in pipeline.stations:
        names += [station_tag(s.name, r) for r in ("suction_pressure_bar", "discharge_pressure_bar", "speed")]
    names += [route_tag(km) for km in pipeline.route_points_km]
    names.append(TANK_PRESSURE)
    names.append(HEAD_FLOW)  # added later than the others: last in the register map
    return names
