"""Operating controllers by name, as the study and the service ask for them."""

from __future__ import annotations

from controller.base import OperatingController
from controller.pid import PidController
from controller.safety import SpeedLimits
from controller.settings import ControllerSettings
from controller.split import SplitMap
from oilline.config import ConfigError, PlantConfig

__all__ = ["CONTROLLER_NAMES", "make_operating_controller"]

CONTROLLER_NAMES = ("pid", "mpc")


def make_operating_controller(
    name: str,
    plant: PlantConfig,
    settings: ControllerSettings,
    cycle_s: float,
    setpoint_m3_s: float,
    split: SplitMap | None = None,
) -> OperatingController:
    if name == "pid":
        split = split or SplitMap(plant, settings.split.rule, settings.split.suction_margin_bar)
        return PidController(split, settings.pid, SpeedLimits(plant, cycle_s), setpoint_m3_s)
    if name == "mpc":
        import qpsolvers

        from controller.mpc.adaptive import AdaptiveMpc
        from controller.mpc.wave_mpc import WaveMpc

        solver = settings.adaptive.mpc.solver
        if solver not in qpsolvers.available_solvers:
            raise ConfigError(
                f"adaptive.mpc.solver = {solver!r}: not installed here; available: {', '.join(qpsolvers.available_solvers)}"
            )

        # ``[adaptive.wave] enabled``: the wave design model, the same contract for a plant whose meter sees
        # the stations through pressure waves.
        design = WaveMpc if settings.adaptive.wave.enabled else AdaptiveMpc
        return design(plant, settings.adaptive, cycle_s, settings.split.rule)
    raise ValueError(f"unknown controller {name!r}; choose from {', '.join(CONTROLLER_NAMES)}")
