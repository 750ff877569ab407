"""What every operating-phase controller sees and returns.

The numerics never touch I/O: the service (or the offline study) validates
the tags into a :class:`ProcessValues`, hands it to the controller's
``step``, and clamps what comes back (``controller.safety``) before any
speed reaches a pump.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

__all__ = ["ProcessValues", "ControlOutput", "OperatingController"]


@dataclass(frozen=True)
class ProcessValues:
    """One cycle's validated measurements. Pressures absolute. [bar]

    A value that failed validation is carried as the reconciled value the
    other transmitters give (``substituted``) or, when they cannot, as the
    last good value with its flag in ``bad`` set; controllers must not learn
    from flagged values.
    """

    t_s: float
    flow_m3_s: float
    speeds: tuple[float, ...]
    """Actual station speeds fed back by the drives, one per station. [-]"""
    suction_bar: tuple[float, ...]
    discharge_bar: tuple[float, ...]
    route_pressure_bar: tuple[float, ...] = ()
    running: tuple[bool, ...] = ()
    """Which stations run, one per station; empty: every station runs."""
    bad: frozenset[str] = frozenset()
    """Names of the signals that failed validation this cycle and have no substitute (tag names)."""
    substituted: frozenset[str] = frozenset()
    """Signals that failed validation and carry the reconciled value the other transmitters give."""

    def __post_init__(self) -> None:
        if not self.running:
            object.__setattr__(self, "running", (True,) * len(self.speeds))

    @property
    def flow_ok(self) -> bool:
        return "flow_m3_s" not in self.bad


@dataclass(frozen=True)
class ControlOutput:
    """A controller's proposal for this cycle, before the safety clamp."""

    speeds: tuple[float, ...]
    status: str = "ok"
    """``ok``, ``setpoint_unreachable``, or a fault description."""
    diagnostics: dict[str, float | str | bool] = field(default_factory=dict)
    """Estimates and solver figures for the historian (flow_estimate_m3_s, ...)."""


class OperatingController(Protocol):
    """An operating-phase flow controller: PID or the adaptive MPC."""

    name: str

    @property
    def estimator_fault(self) -> bool:
        """Whether the controller's own estimator reported a fault on its last cycle (commanding or tracking)."""
        ...

    def step(self, pv: ProcessValues, setpoint_m3_s: float, applied: tuple[float, ...]) -> ControlOutput:
        """Propose speeds for this cycle; ``applied`` are the speeds commanded last cycle."""
        ...

    def track(self, pv: ProcessValues, setpoint_m3_s: float, applied: tuple[float, ...]) -> None:
        """Follow the plant while another mode is in command, for a bumpless take-over."""
        ...
