"""Fallback ladder: what reaches the pumps when the QP of a cycle cannot be trusted.

Rungs, in order (reported as ``fallback_rung``):

0. a fresh QP solution that passed the check;
1. the previous plan, shifted by one cycle (its next planned move), while
   the plan lasts and its move still meets the hard limits from the speeds
   applied now;
2. hold the last safe speeds (the last speeds returned on rung 0 or 1),
   for ``hold_cycles`` cycles;
3. hand over to the PID: the status ``handover_pid`` tells the mode
   machine to switch; the speeds are still held.

A fresh solution on any later cycle returns to rung 0. An estimator fault
skips rung 1 (the plan was computed from the estimate now in doubt).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["LadderStep", "FallbackLadder"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class LadderStep:
    rung: int
    speeds: tuple[float, ...]


class FallbackLadder:
    """Keeps the last good plan and decides the rung after each solve.

    Parameters
    ----------
    hold_cycles : int
        Cycles on rung 2 before rung 3. [-]
    estimator_fault_hold_cycles : int
        The same when the estimator is at fault. [-]
    speed_min, speed_max : sequence of float
        Hard speed range. [-]
    rate_per_cycle : float
        Hard speed-rate limit. [-]
    """

    def __init__(self, hold_cycles: int, estimator_fault_hold_cycles: int, speed_min, speed_max,
                 rate_per_cycle: float, tolerance: float = 1e-9):
        self.hold_cycles = int(hold_cycles)
        self.estimator_fault_hold_cycles = int(estimator_fault_hold_cycles)
        self.speed_min = np.asarray(speed_min, dtype=float)
        self.speed_max = np.asarray(speed_max, dtype=float)
        self.rate = float(rate_per_cycle)
        self.tolerance = float(tolerance)
        self.reset()

    def reset(self) -> None:
        """Forget the plan and the counters (another mode took command)."""
        self._plan: Array | None = None
        self._age = 0
        self._held = 0
        self._last_safe: Array | None = None
        self.rung = 0

    def success(self, plan: Array, applied_speeds) -> LadderStep:
        """A checked solution: its first move goes out, and the plan is kept for rung 1."""
        self._plan = np.asarray(plan, dtype=float).copy()
        self._age = 0
        self._held = 0
        self.rung = 0
        self._last_safe = np.asarray(plan[0], dtype=float).copy()
        return LadderStep(0, tuple(float(v) for v in plan[0]))

    def record_safe(self, speeds) -> None:
        """The speeds that actually went out (after the clamp): the ones rung 2 holds."""
        self._last_safe = np.asarray(speeds, dtype=float).copy()

    def failure(self, applied, estimator_fault: bool = False) -> LadderStep:
        """No trustworthy solution this cycle: the next rung down."""
        applied = np.asarray(applied, dtype=float)
        if not estimator_fault and self._plan is not None and self._age + 1 < len(self._plan) and self._held == 0:
            candidate = self._plan[self._age + 1]
            within = np.all(candidate >= self.speed_min - self.tolerance) and np.all(
                candidate <= self.speed_max + self.tolerance)
            rate_ok = np.all(np.abs(candidate - applied) <= self.rate + self.tolerance)
            if within and rate_ok:
                self._age += 1
                self.rung = 1
                self._last_safe = candidate.copy()
                return LadderStep(1, tuple(float(v) for v in candidate))
        self._plan = None
        hold = self._last_safe if self._last_safe is not None else applied
        self._held += 1
        limit = self.estimator_fault_hold_cycles if estimator_fault else self.hold_cycles
        self.rung = 2 if self._held <= limit else 3
        return LadderStep(self.rung, tuple(float(v) for v in hold))

    def handover(self, applied) -> LadderStep:
        """Straight to rung 3 (the design for the whole line-up does not apply, e.g. one station stopped)."""
        self._plan = None
        self.rung = 3
        return LadderStep(3, tuple(float(v) for v in np.asarray(applied, dtype=float)))
