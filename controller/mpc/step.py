"""The cycle of an MPC in command, shared by the lumped and the wave design.

Observe, check the estimator, solve (design-specific), walk the fallback
ladder, clamp, and say why: the ladder and the status rules are the same for
every design, so they live here once.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

from controller.base import ControlOutput, ProcessValues
from controller.mpc.ladder import LadderStep
from controller.mpc.target import SteadyTarget, steady_target
from controller.safety import clamp_speeds

__all__ = ["command_step", "ladder_status", "target_step"]


def ladder_status(rung: int, estimator_fault: bool, unreachable: bool) -> str:
    """The status a cycle reports for its ladder rung (0 fresh plan ... 3 hand over to the PID)."""
    if rung == 3:
        return "handover_pid"
    if estimator_fault:
        return "estimator_fault"
    if rung > 0:
        return "qp_failed"
    if unreachable:
        return "setpoint_unreachable"
    return "ok"


def command_step(
    ctl: Any,
    pv: ProcessValues,
    setpoint_m3_s: float,
    applied: tuple[float, float],
    observe: Callable[[], Any],
    solve: Callable[[Any], tuple[Any, Any]],
) -> ControlOutput:
    """One cycle in command of ``ctl`` (an MPC with ``ladder``, ``limits``, ``_estimator_fault``,
    ``_diagnostics`` and ``_unreachable``); ``solve(obs)`` returns ``(solution, target)``."""
    t0 = time.perf_counter()
    if not ctl._commanding:
        ctl.ladder.reset()
        ctl.ladder.record_safe(applied)
    ctl._commanding = True
    obs = observe()
    fault = ctl._estimator_fault()
    sol = target = None
    if not all(pv.running):
        lad = ctl.ladder.handover(applied)
    elif getattr(ctl, "settling", False) and not fault:
        # A filter just started from the meter: hold what is applied (rung 0, no plan) until it has averaged.
        ctl.ladder.reset()
        lad = LadderStep(0, tuple(float(v) for v in applied))
    elif fault:
        lad = ctl.ladder.failure(applied, estimator_fault=True)
    else:
        sol, target = solve(obs)
        ctl.last_solution = sol
        lad = ctl.ladder.success(sol.plan, applied) if sol.ok else ctl.ladder.failure(applied)
    out = clamp_speeds(lad.speeds, applied, ctl.limits, running=pv.running)
    if lad.rung < 2:
        ctl.ladder.record_safe(out)
    diag = ctl._diagnostics(obs, sol, target, lad.rung)
    diag["cycle_compute_ms"] = (time.perf_counter() - t0) * 1e3
    ctl.last_diagnostics = diag
    status = ladder_status(lad.rung, fault, ctl._unreachable)
    return ControlOutput(speeds=(float(out[0]), float(out[1])), status=status, diagnostics=diag)


def target_step(ctl: Any, model: Any, disturbance: float, setpoint: float, lin: Any) -> SteadyTarget:
    """This cycle's steady target in ``model``'s frame, and the setpoint-unreachable status with hysteresis.

    A failed target keeps the last good one (without one, the operating point
    itself); a few cycles in a row raise or clear "unreachable", so noise near
    the boundary does not make it flicker.
    """
    ms = ctl.settings.mpc
    ref = ctl._reference_speeds(model.flow_m3_s)
    t = steady_target(model, disturbance, setpoint, ref, lin, ctl.pmap, ctl._speed_min, ctl._speed_max, ctl._bias,
                      split_weight=ms.target_split_weight, flow_penalty=ms.target_flow_penalty,
                      slack_penalty=ms.target_slack_penalty, slack_quadratic=ms.slack_quadratic,
                      solver=ms.solver, tolerance=ctl.settings.ladder.solution_tolerance)
    if not t.ok:
        prev = ctl.last_target
        t = prev if prev is not None and prev.ok else SteadyTarget(
            False, t.status, model.speeds, model.flow_m3_s, model.flow_m3_s - setpoint, math.nan, t.solve_ms)
    else:
        ctl.last_target = t
    short = abs(t.flow_error_m3_s) > ms.unreachable_tolerance_m3_s
    if short != ctl._unreachable:
        ctl._unreachable_count += 1
        if ctl._unreachable_count >= ms.unreachable_cycles:
            ctl._unreachable, ctl._unreachable_count = short, 0
    else:
        ctl._unreachable_count = 0
    return t
