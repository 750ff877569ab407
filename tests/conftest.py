import pytest

from oilpipe.config import PlantConfig
from oilpipe.hydraulics.line import Line


@pytest.fixture(scope="session")
def plant_config() -> PlantConfig:
    return PlantConfig()


@pytest.fixture(scope="session")
def line(plant_config) -> Line:
    return Line.from_config(plant_config)
