"""Pressurisation from rest and controlled stop, as speed plans on steady points.

Start-up (instead of the study's fixed ramp to n = 0.9, which ends at
0.73 m3/s): the head station alone brings the line up to a flow just below
the setpoint while the others stay on their bypass (their suction is then
well above its limit); the next station is started and takes over its
share at constant flow, then the next, each on the line-up of the stations
already running; every station then moves along the load-split line to the
operating point, which is held for a settling time before the operating
controller takes over. Every commanded step still passes the safety clamp,
whose pressure-rate guard keeps every discharge inside 0.5 bar/s.

With two stations the second one engages at the hand-over flow. With more,
each engages at a flow that both the line-up before it and the one after
it can hold (``controller.lineup``): the hand-over flow where they can, the
nearest such flow where they cannot.

The stop is the same path walked backwards from the current speeds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from controller.settings import StartupSettings
from controller.split import SplitMap
from oilline.hydraulics.line import driving_pressure_pa
from oilline.hydraulics.pump import speed_for_pressure_rise, station_pressure_rise_pa
from oilline.hydraulics.steady import illinois, steady_flow

__all__ = ["SpeedPlan", "startup_plan", "stop_plan"]

_SAMPLES = 60


@dataclass(frozen=True)
class SpeedPlan:
    """Station speeds and run commands as functions of time since the plan began."""

    t_s: NDArray[np.float64]
    table: NDArray[np.float64]
    """Speeds: one row per time of ``t_s``, one column per station."""
    run_from_s: tuple[float, ...]
    """Station k runs for t >= run_from_s[k] (start-up) or t < run_from_s[k] (stop); the head station throughout."""
    starting: bool

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    def speeds(self, t_s: float) -> tuple[float, ...]:
        return tuple(float(np.interp(t_s, self.t_s, self.table[:, k])) for k in range(self.table.shape[1]))

    def running(self, t_s: float) -> tuple[bool, ...]:
        if self.starting:
            return tuple(t_s >= t for t in self.run_from_s)
        return tuple(t_s < t for t in self.run_from_s)


def _rises(split: SplitMap, speeds, flow: float) -> list[float]:
    rho = split.line.pipeline.density_kg_m3
    return [station_pressure_rise_pa(float(n), flow, s.pump, rho) for n, s in zip(speeds, split.line.pipeline.stations,
                                                                                   strict=True)]


def _engage_path(split: SplitMap, flow: float, start, end, station: int, samples: int) -> NDArray:
    """Speeds while ``station`` takes its share at constant flow: its rise goes 0 -> its share at ``end``, the
    others' move from ``start`` to ``end``, and the head station carries the rest of the balance."""
    line = split.line
    rho = line.pipeline.density_kg_m3
    stations = line.pipeline.stations
    r_end = _rises(split, end, flow)
    r_start = _rises(split, start, flow)
    total = sum(r_end)
    frac = np.linspace(0.0, 1.0, samples)
    out = np.zeros((samples, len(stations)))
    for i, f in enumerate(frac):
        rises = [0.0] * len(stations)
        for k in range(1, len(stations)):
            if k == station:
                rises[k] = f * r_end[k]
            elif r_start[k] > 0.0 or r_end[k] > 0.0:
                rises[k] = r_start[k] + f * (r_end[k] - r_start[k])
        rises[0] = total - sum(rises[1:])
        for k, st in enumerate(stations):
            running = k == 0 or k == station or start[k] > 0.0
            out[i, k] = speed_for_pressure_rise(rises[k], flow, st.pump, rho) if running else 0.0
    return out


def _engagement_flows(split: SplitMap, q_a: float) -> tuple[list[float], list]:
    """The flow at which each station after the head engages, and the line-up maps it moves along between.

    The last station engages at ``q_a`` on the whole line's split; with more than two stations, station k
    engages on the line-up of the stations before it at the flow nearest ``q_a`` that this line-up and the
    next both hold."""
    count = split.stations
    if count <= 2:
        return [q_a] * (count - 1), []
    from controller.lineup import LineupAnalysis, LineupMap

    analysis = LineupAnalysis(split.config, split.suction_margin_bar)
    nu = split.viscosity_m2_s
    flows: list[float] = []
    maps = []
    for k in range(1, count - 1):
        before = analysis.feasible_range(tuple(range(k)), nu) if k > 1 else None
        after = analysis.feasible_range(tuple(range(k + 1)), nu)
        if after is None:
            raise ValueError(f"no start-up sequence: the line-up of the first {k + 1} stations holds no flow")
        lo, hi = after.flow_min_m3_s, after.flow_max_m3_s
        if before is not None:
            lo, hi = max(lo, before.flow_min_m3_s), min(hi, before.flow_max_m3_s)
            if lo > hi:
                raise ValueError(f"no start-up sequence: the first {k} and the first {k + 1} stations share no flow")
        flows.append(min(max(q_a, lo), hi))
        maps.append(LineupMap(analysis, tuple(range(k + 1)), nu))
    flows.append(q_a)
    return flows, maps


def _sequence(split: SplitMap, q_a: float, t_a: float, t_b: float) -> tuple[list[NDArray], list[NDArray], list[float]]:
    """The head station alone from rest to the first engagement flow, then every engagement (and the moves
    between them): pieces of times and speeds, and each station's engagement start."""
    count = split.stations
    flows, maps = _engagement_flows(split, q_a)
    head_only = np.zeros((_SAMPLES, count))
    q_ramp = np.linspace(0.0, flows[0] if flows else q_a, _SAMPLES)
    head_only[:, 0] = [split.head_alone_speed(q) for q in q_ramp]
    head_only[0, 0] = 0.0
    times, tables = [np.linspace(0.0, t_a, _SAMPLES)], [head_only]
    run_from = [0.0]
    slot = (t_b - t_a) / max(count - 1, 1)
    for k in range(1, count):
        t0 = t_a + (k - 1) * slot
        last = k == count - 1
        start = tables[-1][-1]
        end = split.speeds(flows[k - 1]) if last else maps[k - 1].speeds(flows[k - 1])
        engage = _engage_path(split, flows[k - 1], start, end, k, _SAMPLES)
        t_engage = t_b if last else t0 + 0.5 * slot
        times.append(np.linspace(t0, t_engage, _SAMPLES)[1:])
        tables.append(engage[1:])
        run_from.append(t0)
        if not last:
            q = np.linspace(flows[k - 1], flows[k], _SAMPLES)
            times.append(np.linspace(t_engage, t_a + k * slot, _SAMPLES)[1:])
            tables.append(np.array([maps[k - 1].speeds(float(v)) for v in q])[1:])
    return times, tables, run_from


def _unwind(split: SplitMap, q_a: float, t1: float, t2: float,
            flows: list[float], maps: list) -> tuple[list[NDArray], list[NDArray], list[float]]:
    """The stations after the head hand their shares back in reverse order over [t1, t2] (the start-up's
    engagements, ``_engagement_flows``, walked backwards): pieces of times and speeds, and the time each
    station stops."""
    count = split.stations
    slot = (t2 - t1) / max(count - 1, 1)
    times: list[NDArray] = []
    tables: list[NDArray] = []
    run_until = [float("inf")] * count
    for j, k in enumerate(range(count - 1, 0, -1)):
        t0 = t1 + j * slot
        first = k == count - 1
        t_move = t0 if first else t0 + 0.5 * slot
        if not first:
            q = np.linspace(flows[k], flows[k - 1], _SAMPLES)
            times.append(np.linspace(t0, t_move, _SAMPLES)[1:])
            tables.append(np.array([maps[k - 1].speeds(float(v)) for v in q])[1:])
        end = split.speeds(flows[k - 1]) if first else maps[k - 1].speeds(flows[k - 1])
        if k == 1:
            start = np.zeros(count)
            start[0] = split.head_alone_speed(flows[0])
        else:
            start = np.asarray(maps[k - 2].speeds(flows[k - 1]))
        t_end = t2 if k == 1 else t0 + slot
        times.append(np.linspace(t_move, t_end, _SAMPLES)[1:])
        tables.append(_engage_path(split, flows[k - 1], start, end, k, _SAMPLES)[::-1][1:])
        run_until[k] = t_end
    return times, tables, run_until


def startup_plan(split: SplitMap, setpoint_m3_s: float, duration_s: float, settings: StartupSettings,
                 head_alone=None) -> SpeedPlan:
    """From rest to the setpoint within ``duration_s``.

    ``head_alone`` (a ``controller.lineup.LineupMap`` of the head station
    alone): the setpoint lies in that line-up's range and outside the whole
    line's, so the head station alone brings the line up to it and the
    others stay on their bypass; the line then runs on that line-up.
    """
    if head_alone is not None:
        return _head_alone_plan(split, head_alone, setpoint_m3_s, duration_s, settings)
    q_sp = split.clip(setpoint_m3_s)
    q_a = max(split.flow_min_m3_s, settings.handover_flow_fraction * q_sp)
    t_a = settings.nps1_alone_share * duration_s
    t_b = t_a + settings.nps2_engage_share * duration_s
    t_c = (1.0 - settings.settle_share) * duration_s
    if not t_b < t_c:
        raise ValueError("start-up shares leave no time to reach the setpoint: reduce nps1_alone/nps2_engage/settle")
    times, tables, run_from = _sequence(split, q_a, t_a, t_b)
    q_c = np.linspace(q_a, q_sp, _SAMPLES)
    sp_c = np.array([split.speeds(q) for q in q_c])
    t = np.concatenate([*times, np.linspace(t_b, t_c, _SAMPLES)[1:], [duration_s]])
    table = np.concatenate([*tables, sp_c[1:], sp_c[-1:]])
    return SpeedPlan(t_s=t, table=table, run_from_s=tuple(run_from), starting=True)


def _head_alone_plan(split: SplitMap, head_map, setpoint_m3_s: float, duration_s: float,
                     settings: StartupSettings) -> SpeedPlan:
    q_sp = head_map.clip(setpoint_m3_s)
    t_c = (1.0 - settings.settle_share) * duration_s
    q = np.linspace(0.0, q_sp, _SAMPLES)
    # Inside the line-up's range its map (at the estimated viscosity); below it, the start-up's own ramp
    # of the head station alone, scaled to meet the map where the range begins.
    q_lo = head_map.flow_min_m3_s
    scale = head_map.speeds(q_lo)[0] / max(split.head_alone_speed(q_lo), 1e-9)
    n1 = np.array([head_map.speeds(v)[0] if v >= q_lo else scale * split.head_alone_speed(v) for v in q])
    n1[0] = 0.0
    t = np.concatenate([np.linspace(0.0, t_c, _SAMPLES), [duration_s]])
    table = np.zeros((len(t), split.stations))
    table[:, 0] = np.concatenate([n1, [n1[-1]]])
    others = (float("inf"),) * (split.stations - 1)
    return SpeedPlan(t_s=t, table=table, run_from_s=(0.0, *others), starting=True)


def stop_plan(
    split: SplitMap, speeds: tuple[float, ...], flow_m3_s: float, duration_s: float, settings: StartupSettings,
    viscosity_m2_s: float | None = None,
) -> SpeedPlan:
    """From the current speeds down the start-up path to rest within ``duration_s``.

    No speed rises on the way down, and neither does the head station's
    discharge: where the others hand their shares back (the flow falls, and
    the head station's pump climbs its curve), the head station is slowed so
    that its steady discharge at ``viscosity_m2_s`` (the controller's
    estimate; the split's design value if None) stays at the lowest reached
    so far.
    """
    q_from = split.clip(flow_m3_s)
    q_a = max(split.flow_min_m3_s, settings.handover_flow_fraction * q_from)
    share_move, share_disengage = 0.15, 0.25
    t1 = share_move * duration_s
    t2 = t1 + share_disengage * duration_s
    # Back onto the split line at the current flow, down to the engagement flow...
    q_c = np.linspace(q_from, q_a, _SAMPLES)
    sp_c = np.array([split.speeds(q) for q in q_c])
    t_c = np.linspace(0.0, t1, _SAMPLES)
    sp_c[0] = speeds
    # ... the others hand their shares back to the head station ...
    flows, maps = _engagement_flows(split, q_a)
    times, tables, run_until = _unwind(split, q_a, t1, t2, flows, maps)
    # ... and the head station alone ramps the line down to rest.
    q_ramp = np.linspace(flows[0] if flows else q_a, 0.0, _SAMPLES)
    head = np.zeros((_SAMPLES, split.stations))
    head[:, 0] = [split.head_alone_speed(q) for q in q_ramp]
    head[-1, 0] = 0.0
    t_a = np.linspace(t2, duration_s, _SAMPLES)
    t = np.concatenate([t_c, *times, t_a[1:]])
    table = np.concatenate([sp_c, *tables, head[1:]])
    # On the way down no speed ever rises: the path back onto the split line (which may ask for more flow
    # than the line has now) and the hand-overs (the head station taking the others' shares) are held at the
    # speed reached.
    table = np.minimum.accumulate(table, axis=0)
    table[:, 0] = _discharge_never_rises(split, table, split.viscosity_m2_s if viscosity_m2_s is None else viscosity_m2_s)
    return SpeedPlan(t_s=t, table=table, run_from_s=tuple(run_until), starting=False)


def _discharge_never_rises(split: SplitMap, table: NDArray, nu: float) -> NDArray:
    """The head station's column, slowed wherever its steady discharge would rise above the lowest so far."""
    line = split.line
    st = line.pipeline.stations[0]
    rho = line.pipeline.density_kg_m3

    def discharge_pa(a: float, others: tuple[float, ...]) -> float:
        q = steady_flow(line, (a, *others), nu)
        return station_pressure_rise_pa(a, q, st.pump, rho) if a > 0.0 else 0.0

    out = table[:, 0].copy()
    lowest = discharge_pa(float(out[0]), tuple(float(v) for v in table[0, 1:]))
    for i in range(1, len(out)):
        out[i] = min(out[i], out[i - 1])
        others = tuple(float(v) for v in table[i, 1:])
        d = discharge_pa(float(out[i]), others)
        if d > lowest + 1.0:
            # The head station's rise held at the lowest: the flow that balances the line with it, then its speed.
            q_hi = steady_flow(line, (float(out[i]), *others), nu)
            balance = lambda q, o=others, r=lowest: driving_pressure_pa(line, q, (0.0, *o), nu) + r  # noqa: E731
            q = illinois(balance, 0.0, q_hi) if balance(0.0) > 0.0 > balance(q_hi) else 0.0
            out[i] = min(float(out[i]), speed_for_pressure_rise(lowest, q, st.pump, rho))
            d = discharge_pa(float(out[i]), others)
        lowest = min(lowest, d)
    return out
