"""Quality criteria of a run: eq. (30)-(35) of the study, pressure figures and limit checks.

Pure functions on sampled signals (one sample per control cycle, zero-order
hold: a sample stands for the cycle that follows it). Definitions:

- ``iae_m3`` = sum |e| dt, ``ise_m6_s`` = sum e^2 dt, ``itae_m3_s`` = sum t |e| dt,
  with e = true (noise-free) flow - setpoint over the operating phase and t
  counted from the phase's start.
- ``max_abs_error_l_s``: largest |e| in the operating phase.
- ``time_outside_band_s``: time with |e| > band (2 % of the setpoint).
- ``overshoot_pct``: largest (Q - Q_sp) / Q_sp in the operating phase, >= 0.
- ``settling_time_s``: from the start of the phase (or its last setpoint
  change) until the flow enters the band and stays in it; None if never.
- ``k_dist`` (35): largest |e| after the viscosity change divided by the
  open-loop flow change that change causes at fixed speeds (from the model).
- Pressure figures over the whole run: lowest line pressure where P_min
  applies, lowest NPS-2 suction while NPS-2 runs, highest pressure, highest
  station dP, fastest discharge-pressure change between cycles.
- ``limit_violation_cycles``: cycles in which any limit is broken (see
  :func:`limit_violations`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "error_integrals",
    "time_outside_band_s",
    "overshoot_pct",
    "settling_time_s",
    "k_dist",
    "percentiles_ms",
    "max_rate",
    "response_time_s",
]

Array = NDArray[np.float64]


def error_integrals(t_s: Array, error: Array, dt_s: float, t0_s: float) -> dict[str, float]:
    """IAE [m^3], ISE [m^6/s], ITAE [m^3 s] of ``error`` [m^3/s] sampled every ``dt_s``."""
    e = np.abs(np.asarray(error, dtype=float))
    tt = np.asarray(t_s, dtype=float) - t0_s
    return {
        "iae_m3": float(np.sum(e) * dt_s),
        "ise_m6_s": float(np.sum(e * e) * dt_s),
        "itae_m3_s": float(np.sum(tt * e) * dt_s),
    }


def time_outside_band_s(error: Array, setpoint: Array, band_fraction: float, dt_s: float) -> float:
    """Time with |error| above ``band_fraction`` of the setpoint. [s]"""
    outside = np.abs(error) > band_fraction * np.abs(setpoint) + 1e-12
    return float(np.count_nonzero(outside) * dt_s)


def overshoot_pct(flow: Array, setpoint: Array) -> float:
    """Largest excursion beyond the setpoint, in percent of it, eq. (33); 0 if never beyond. [%]

    The setpoint is split into constant pieces. In each, "beyond" is in the
    direction of the step that began it (upwards for the first piece) and
    counts only once the flow has reached the setpoint, so the approach to a
    lower setpoint is not an overshoot.
    """
    flow, setpoint = np.asarray(flow, dtype=float), np.asarray(setpoint, dtype=float)
    if len(flow) == 0:
        return 0.0
    starts = [0, *(np.flatnonzero(np.diff(setpoint) != 0.0) + 1).tolist(), len(flow)]
    worst = 0.0
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        direction = 1.0 if a == 0 else float(np.sign(setpoint[a] - setpoint[a - 1]))
        beyond = direction * (flow[a:b] - setpoint[a:b]) / setpoint[a:b]
        reached = np.flatnonzero(beyond >= 0.0)
        if a == 0:
            reached = np.arange(b - a)  # the first piece has no step to approach from
        if len(reached):
            worst = max(worst, float(np.max(beyond[reached[0]:])) * 100.0)
    return worst


def settling_time_s(t_s: Array, error: Array, setpoint: Array, band_fraction: float, t_ref_s: float) -> float | None:
    """Time from ``t_ref_s`` until |e| enters the band for good, eq. (34); None if it never does. [s]"""
    inside = np.abs(error) <= band_fraction * np.abs(setpoint) + 1e-12
    sel = t_s >= t_ref_s - 1e-9
    t, ok = t_s[sel], inside[sel]
    if len(ok) == 0 or not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    if len(bad) == 0:
        return 0.0
    return float(t[bad[-1] + 1] - t_ref_s)


def k_dist(error_after: Array, disturbance_amplitude: float) -> float | None:
    """Disturbance rejection ratio, eq. (35): max |e| / |delta d|. [-]"""
    if len(error_after) == 0 or disturbance_amplitude == 0.0 or not math.isfinite(disturbance_amplitude):
        return None
    return float(np.max(np.abs(error_after)) / abs(disturbance_amplitude))


def percentiles_ms(samples_ms: Sequence[float] | np.ndarray) -> dict[str, float]:
    a = np.asarray(samples_ms, dtype=float)
    if a.size == 0:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def max_rate(values: Array, dt_s: float) -> Array:
    """|x(k) - x(k-1)| / dt per sample (0 for the first). [unit/s]"""
    v = np.asarray(values, dtype=float)
    out = np.zeros_like(v)
    if len(v) > 1:
        out[1:] = np.abs(np.diff(v, axis=0)) / dt_s
    return out


def response_time_s(t_s: Array, signal: Array, t_event_s: float, settle_window_s: float, fraction: float = 0.9) -> float | None:
    """Time after ``t_event_s`` for ``signal`` to cover ``fraction`` of its step to the new level. [s]

    The old level is the mean over the ``settle_window_s`` before the event,
    the new one the mean over the last ``settle_window_s`` of the record
    after it. None if the signal never gets there or there is no step.
    """
    before = (t_s < t_event_s) & (t_s >= t_event_s - settle_window_s)
    after = t_s >= t_event_s
    if not np.any(before) or np.count_nonzero(after) < 2:
        return None
    t_after, s_after = t_s[after], signal[after]
    tail = t_after >= t_after[-1] - settle_window_s
    old, new = float(np.mean(signal[before])), float(np.mean(s_after[tail]))
    if abs(new - old) < 1e-12:
        return None
    target = old + fraction * (new - old)
    crossed = (s_after - target) * np.sign(new - old) >= 0.0
    idx = np.flatnonzero(crossed)
    return float(t_after[idx[0]] - t_event_s) if len(idx) else None
