"""The line-up as a control decision: which stations run, and how one starts or stops without a bump.

:class:`LineupPlanner` holds the running line-up and the map from a flow
demand to station speeds that goes with it (the load-split map for the
whole line, a :class:`controller.lineup.LineupMap` for any other):

* after a station stops without a command (trip, local stop), the others
  go on when they can hold every limit at some flow (the line is stopped
  only when no line-up can): :meth:`after_stop`;
* when the setpoint lies outside the running line-up's feasible range for a
  while, the line-up that holds it is advised, or, with ``lineup.mode =
  "auto"``, changed to: :meth:`check`;
* a change moves the rises at constant flow: the stations that stop hand
  their share to the others, the ones that start take theirs, over
  ``change_duration_s`` (a change that only stops stations over the share of
  it their rise is of a whole station's, at least half; the rate limits and
  the safety layer still act on every step): :meth:`change_speeds`.

Pure: the control core calls it every cycle.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from controller.lineup import (
    VISCOSITY_BUCKET,
    Lineup,
    LineupAnalysis,
    LineupMap,
    LineupRange,
    lineup_name,
)
from controller.settings import LineupSettings
from controller.split import SplitMap
from oilline.hydraulics.pump import speed_for_pressure_rise, station_pressure_rise_pa

__all__ = ["LineupChange", "LineupPlanner"]


@dataclass(frozen=True)
class LineupChange:
    """A planned change of line-up at constant flow: every station's rise moves linearly in time."""

    source: Lineup
    target: Lineup
    t0_s: float
    duration_s: float
    flow_m3_s: float
    """Flow at the start of the change. [m^3/s]"""
    rise_from_pa: tuple[float, ...]
    rise_to_pa: tuple[float, ...]
    reason: str
    flow_to_m3_s: float
    """Flow at its end (the setpoint, where the target line-up holds it). [m^3/s]"""
    lead_s: float = 0.0
    """The first part of the change, before the rises move: a station that starts ramps (at the speed-rate
    limit) to the speed at which it begins to deliver a rise at this flow; until then the others keep theirs.
    At most half the change. [s]"""

    def flow_at(self, t_s: float) -> float:
        return self.flow_m3_s + self.share(t_s) * (self.flow_to_m3_s - self.flow_m3_s)

    def share(self, t_s: float) -> float:
        return min(max((t_s - self.t0_s - self.lead_s) / (self.duration_s - self.lead_s), 0.0), 1.0)

    def done(self, t_s: float) -> bool:
        return t_s - self.t0_s >= self.duration_s - 1e-9


class LineupPlanner:
    """The running line-up, its demand-to-speeds map, the advice, and the change in progress."""

    def __init__(self, analysis: LineupAnalysis, split: SplitMap, settings: LineupSettings, cycle_s: float = 2.0):
        self.analysis = analysis
        self.cycle_s = cycle_s
        self.split = split
        self.settings = settings
        self.names = analysis.names
        self.full: Lineup = tuple(range(analysis.n))
        self.lineup: Lineup = self.full
        self.map: SplitMap | LineupMap = split
        self.change: LineupChange | None = None
        self.advice: Lineup | None = None
        self._outside = 0
        self._ranges_text: tuple[int | None, str] = (None, "")

    # ---------------------------------------------------------------- state
    @property
    def partial(self) -> bool:
        return self.lineup != self.full

    def name(self, lineup: Lineup | None = None) -> str:
        return lineup_name(self.names, self.lineup if lineup is None else lineup)

    def range(self, viscosity_m2_s: float, lineup: Lineup | None = None) -> LineupRange | None:
        return self.analysis.feasible_range(self.lineup if lineup is None else lineup, viscosity_m2_s)

    def ranges_text(self, viscosity_m2_s: float) -> str:
        """Every line-up's feasible steady flows now, for the operators: ``NPS1+NPS2 0.525-0.681; ...``."""
        bucket = self.analysis.bucket(viscosity_m2_s)
        if self._ranges_text[0] != bucket:  # the ranges are per viscosity bucket: so is their text
            cached = self.analysis.cached_ranges(viscosity_m2_s)
            if cached is None:
                # Not all computed yet: a report is worth one line-up's range a cycle, not all of them at
                # once (at 60x a cycle is 33 ms of wall time); the last text stands meanwhile.
                missing = [lu for lu in self.analysis.lineups()
                           if (lu, bucket) not in self.analysis.range_cache]
                self.analysis.feasible_range(missing[0], viscosity_m2_s)
                return self._ranges_text[1]
            parts = []
            for lu, r in cached.items():
                parts.append(f"{self.name(lu)} {r.flow_min_m3_s:.3f}-{r.flow_max_m3_s:.3f}" if r
                             else f"{self.name(lu)} -")
            self._ranges_text = (bucket, "; ".join(parts))
        return self._ranges_text[1]

    def reset(self) -> None:
        """The whole line again (a start from rest)."""
        self._use(self.full, None)
        self.change = None
        self.advice = None
        self._outside = 0

    def _use(self, lineup: Lineup, viscosity_m2_s: float | None) -> None:
        self.lineup = lineup
        self.map = self.split if lineup == self.full or viscosity_m2_s is None else LineupMap(
            self.analysis, lineup, viscosity_m2_s)

    def refresh(self, viscosity_m2_s: float) -> bool:
        """Rebuild a partial line-up's map once the viscosity has moved two buckets from the one it was built
        at (one bucket of hysteresis: the estimate's noise does not retune the PID); True if it was."""
        m = self.map
        if not isinstance(m, LineupMap) or self.change is not None:
            return False
        if abs(math.log(viscosity_m2_s / m.viscosity_m2_s)) < 2.0 * math.log(VISCOSITY_BUCKET):
            return False
        try:
            self.map = LineupMap(self.analysis, self.lineup, viscosity_m2_s)
        except ValueError:  # no flow held at this viscosity: keep the map, the safety layer has the last word
            return False
        return True

    # ---------------------------------------------------------------- decisions
    def start_lineup(self, setpoint_m3_s: float, viscosity_m2_s: float) -> bool:
        """The line-up a start from rest brings up: the whole line, or the head station alone when only it
        holds the setpoint (at the last estimated viscosity). True for the head station alone."""
        full = self.range(viscosity_m2_s, self.full)
        head = self.range(viscosity_m2_s, (0,))
        if len(self.full) > 1 and head is not None and head.contains(setpoint_m3_s) and not (
                full is not None and full.contains(setpoint_m3_s)) and self.settings.mode == "auto":
            self._use((0,), viscosity_m2_s)
            return True
        return False

    def after_stop(self, remaining: Lineup, viscosity_m2_s: float) -> LineupRange | None:
        """Go on with ``remaining`` if it holds every limit at some flow; its range, or None (stop the line)."""
        self.change = None
        if not remaining or not self.settings.replan_on_stop:
            return None
        rng = self.analysis.feasible_range(remaining, viscosity_m2_s)
        if rng is None:
            return None
        self._use(remaining, viscosity_m2_s)
        return rng

    def check(self, setpoint_m3_s: float, viscosity_m2_s: float, available: Lineup, flow_m3_s: float,
              t_s: float, unreachable: bool = False,
              speeds_now: Sequence[float] | None = None) -> LineupChange | None:
        """Each cycle in operation: advise (or, in ``auto`` mode, start) the line-up that holds the setpoint.

        ``available`` are the stations that may run (not tripped, not stopped
        locally); ``unreachable``: the controller in command reports the
        setpoint out of reach on this line-up, which counts as outside its
        range whatever the range at the estimated viscosity says. Returns the
        change when one starts.
        """
        if self.change is not None:
            return None
        rng = self.range(viscosity_m2_s)
        tol = self.settings.tolerance_m3_s
        outside = unreachable or rng is None or not (
            rng.flow_min_m3_s - tol <= setpoint_m3_s <= rng.flow_max_m3_s + tol)
        self._outside = self._outside + 1 if outside else 0
        if self._outside < self.settings.outside_cycles:
            if not outside:
                self.advice = None
            return None
        best = self._best(setpoint_m3_s, viscosity_m2_s, available)
        self.advice = best
        if best is None or self.settings.mode != "auto":
            return None
        return self.start_change(best, flow_m3_s, viscosity_m2_s, t_s, "setpoint outside the running line-up",
                                 setpoint_m3_s, speeds_now)

    def _best(self, setpoint: float, nu: float, available: Lineup) -> Lineup | None:
        """The line-up that holds the setpoint with the fewest stations started or stopped (more stations
        on a tie: the wider margins), from the available ones; None if none holds it."""
        now = set(self.lineup)
        fits = []
        for lu in self.analysis.lineups():
            if lu == self.lineup or not set(lu) <= set(available):
                continue
            r = self.analysis.feasible_range(lu, nu)
            if r is not None and r.contains(setpoint):
                fits.append((len(now ^ set(lu)), -len(lu), lu))
        return min(fits)[2] if fits else None

    def start_change(self, target: Lineup, flow_m3_s: float, viscosity_m2_s: float, t_s: float,
                     reason: str, setpoint_m3_s: float | None = None,
                     speeds_now: Sequence[float] | None = None) -> LineupChange | None:
        """Plan the move to ``target``: from the present flow to the setpoint (each clipped into its
        line-up's range), every station's rise moving linearly between the two steady points. The first
        point is the running stations' ``speeds_now`` where given (the map's speeds for the flow are only
        as right as its viscosity: a change started from them stepped the pumps at once)."""
        r_to_range = self.analysis.feasible_range(target, viscosity_m2_s)
        r_from_range = self.range(viscosity_m2_s)
        if r_to_range is None:
            return None
        q0 = r_from_range.clip(max(flow_m3_s, 1e-3)) if r_from_range is not None else max(flow_m3_s, 1e-3)
        q1 = r_to_range.clip(q0 if setpoint_m3_s is None else setpoint_m3_s)
        speeds_to = None
        for step in range(21):  # the range is the viscosity bucket's: step inward until the point holds here
            q = q1 + (0.5 * (r_to_range.flow_min_m3_s + r_to_range.flow_max_m3_s) - q1) * step / 20
            speeds_to = self.analysis.point(target, q, viscosity_m2_s)
            if speeds_to is not None:
                q1 = q
                break
        if speeds_to is None:
            return None
        rho = self.analysis.plant.pipeline.density_kg_m3
        curves = [s.pump for s in self.analysis.plant.pipeline.stations]
        now = tuple(speeds_now) if speeds_now is not None else self.map.speeds(q0)
        r_from = tuple(station_pressure_rise_pa(n, q0, c, rho) if k in self.lineup else 0.0
                       for k, (n, c) in enumerate(zip(now, curves, strict=True)))
        r_to = tuple(station_pressure_rise_pa(n, q1, c, rho) if k in target else 0.0
                     for k, (n, c) in enumerate(zip(speeds_to, curves, strict=True)))
        # A station that starts delivers nothing below the speed of zero rise at this flow (its check valve
        # stays shut): without the lead, the others handed over their share while it was still ramping up
        # (the flow 15 l/s low for a minute, campaign seed 3, run 193).
        rate = self.analysis.plant.limits.speed_rate_max_per_cycle
        starting = [k for k in target if k not in self.lineup]
        lead = max((math.ceil(speed_for_pressure_rise(0.0, q0, curves[k], rho) / rate) + 1) * self.cycle_s
                   for k in starting) if starting else 0.0
        lead = min(lead, 0.5 * self.settings.change_duration_s)
        # A whole station's rise is handed over in change_duration_s; where stations only stop, a smaller share
        # at the same rate, in less, never under half of it (NPS-2 near its speed floor handed its few bar over
        # as slowly as a full station's, and the flow moved to the new setpoint as slowly with it: campaign
        # seed 2, run 3). A station that starts takes the whole of it: it ramps from rest at the drives' rate.
        full = self.settings.change_duration_s
        duration = full
        if not starting:
            whole = max(station_pressure_rise_pa(self.analysis.plant.pipeline.stations[k].speed_max, q0, curves[k],
                                                 rho) for k in self.lineup)
            moved = max(abs(b - a) for a, b in zip(r_from, r_to, strict=True))
            if whole > 0.0:
                duration = min(full, max(full * moved / whole, 0.5 * full))
                duration = math.ceil(duration / self.cycle_s - 1e-9) * self.cycle_s
        self.change = LineupChange(self.lineup, target, t_s, duration, q0, r_from, r_to,
                                   f"{reason}: {self.name()} -> {self.name(target)}", q1, lead_s=lead)
        self.advice = None
        return self.change

    def change_speeds(self, t_s: float) -> tuple[tuple[float, ...], tuple[bool, ...]]:
        """Speeds and run commands of the change in progress at ``t_s``."""
        ch = self.change
        assert ch is not None
        s = ch.share(t_s)
        q = ch.flow_at(t_s)
        rho = self.analysis.plant.pipeline.density_kg_m3
        speeds, run = [], []
        for k, st in enumerate(self.analysis.plant.pipeline.stations):
            on = k in ch.source or k in ch.target
            r = ch.rise_from_pa[k] + s * (ch.rise_to_pa[k] - ch.rise_from_pa[k])
            n = speed_for_pressure_rise(r, q, st.pump, rho) if on else 0.0
            if on and r <= 0.0 and k not in ch.target:
                n = 0.0  # its share handed over: the station stops
            speeds.append(float(np.clip(n, 0.0, st.speed_max)))
            run.append(on and not (k not in ch.target and s >= 1.0))
        return tuple(speeds), tuple(run)

    def finish_change(self, viscosity_m2_s: float) -> Lineup:
        """The change is done: the target line-up runs, with its map."""
        assert self.change is not None
        target = self.change.target
        self.change = None
        self._use(target, viscosity_m2_s)
        self._outside = 0
        return target

    @staticmethod
    def finite(v: float, default: float) -> float:
        return v if isinstance(v, float) and math.isfinite(v) else default
