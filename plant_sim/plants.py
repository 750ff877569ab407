"""The plant model a config names: the lumped rigid-column model or the transient (MOC) one.

Apart from both models so that neither imports the other.
"""

from __future__ import annotations

from oilline.config import PlantConfig
from plant_sim.moc_plant import MocPlant

__all__ = ["make_plant"]
from plant_sim.model import LumpedPlant, Plant


def make_plant(config: PlantConfig, **kwargs) -> Plant:
    """The plant model the config names (``plant_model``)."""
    if config.plant_model == "lumped":
        return LumpedPlant(config, **kwargs)
    if config.plant_model == "moc":
        return MocPlant(config, **kwargs)
    raise ValueError(f"unknown plant_model {config.plant_model!r}")
