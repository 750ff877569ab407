"""Pressurisation from rest and controlled stop, as speed plans on steady points.

Start-up (instead of the study's fixed ramp to n = 0.9, which ends at
0.73 m3/s): NPS-1 alone brings the line up to a flow just below the
setpoint while NPS-2 stays on its bypass (its suction is then well above
its limit); NPS-2 is started and takes over its share at constant flow;
both move along the load-split line to the operating point, which is held
for a settling time before the operating controller takes over. Every
commanded step still passes the safety clamp, whose pressure-rate guard
keeps every discharge inside 0.5 bar/s.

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


@dataclass(frozen=True)
class SpeedPlan:
    """Station speeds and NPS-2's run command as functions of time since the plan began."""

    t_s: NDArray[np.float64]
    n1: NDArray[np.float64]
    n2: NDArray[np.float64]
    nps2_run_from_s: float
    """NPS-2 runs for t >= this (start-up) or t < this (stop)."""
    starting: bool

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    def speeds(self, t_s: float) -> tuple[float, ...]:
        return float(np.interp(t_s, self.t_s, self.n1)), float(np.interp(t_s, self.t_s, self.n2))

    def nps2_running(self, t_s: float) -> bool:
        return t_s >= self.nps2_run_from_s if self.starting else t_s < self.nps2_run_from_s


def _engage_path(split: SplitMap, flow: float, samples: int) -> tuple[NDArray, NDArray]:
    """Speeds while NPS-2 takes its share at constant flow: its rise goes 0 -> split value."""
    line = split.line
    rho = line.pipeline.density_kg_m3
    s1, s2 = line.pipeline.stations
    n1_end, n2_end = split.speeds(flow)
    r1_end = station_pressure_rise_pa(n1_end, flow, s1.pump, rho)
    r2_end = station_pressure_rise_pa(n2_end, flow, s2.pump, rho)
    total = r1_end + r2_end
    frac = np.linspace(0.0, 1.0, samples)
    r2 = frac * r2_end
    n1 = np.array([speed_for_pressure_rise(total - r, flow, s1.pump, rho) for r in r2])
    n2 = np.array([speed_for_pressure_rise(r, flow, s2.pump, rho) for r in r2])
    return n1, n2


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
    n = 60
    q_ramp = np.linspace(0.0, q_a, n)
    t_phase_a = np.linspace(0.0, t_a, n)
    n1_a = np.array([split.nps1_alone_speed(q) for q in q_ramp])
    n1_a[0] = 0.0
    n2_a = np.zeros(n)
    n1_b, n2_b = _engage_path(split, q_a, n)
    t_phase_b = np.linspace(t_a, t_b, n)
    q_c = np.linspace(q_a, q_sp, n)
    t_phase_c = np.linspace(t_b, t_c, n)
    sp_c = np.array([split.speeds(q) for q in q_c])
    t = np.concatenate([t_phase_a, t_phase_b[1:], t_phase_c[1:], [duration_s]])
    n1 = np.concatenate([n1_a, n1_b[1:], sp_c[1:, 0], [sp_c[-1, 0]]])
    n2 = np.concatenate([n2_a, n2_b[1:], sp_c[1:, 1], [sp_c[-1, 1]]])
    return SpeedPlan(t_s=t, n1=n1, n2=n2, nps2_run_from_s=t_a, starting=True)


def _head_alone_plan(split: SplitMap, head_map, setpoint_m3_s: float, duration_s: float,
                     settings: StartupSettings) -> SpeedPlan:
    q_sp = head_map.clip(setpoint_m3_s)
    t_c = (1.0 - settings.settle_share) * duration_s
    n = 60
    q = np.linspace(0.0, q_sp, n)
    # Inside the line-up's range its map (at the estimated viscosity); below it, the start-up's own ramp
    # of the head station alone, scaled to meet the map where the range begins.
    q_lo = head_map.flow_min_m3_s
    scale = head_map.speeds(q_lo)[0] / max(split.nps1_alone_speed(q_lo), 1e-9)
    n1 = np.array([head_map.speeds(v)[0] if v >= q_lo else scale * split.nps1_alone_speed(v) for v in q])
    n1[0] = 0.0
    t = np.concatenate([np.linspace(0.0, t_c, n), [duration_s]])
    n1 = np.concatenate([n1, [n1[-1]]])
    return SpeedPlan(t_s=t, n1=n1, n2=np.zeros_like(n1), nps2_run_from_s=float("inf"), starting=True)


def stop_plan(
    split: SplitMap, speeds: tuple[float, ...], flow_m3_s: float, duration_s: float, settings: StartupSettings,
    viscosity_m2_s: float | None = None,
) -> SpeedPlan:
    """From the current speeds down the start-up path to rest within ``duration_s``.

    No speed rises on the way down, and neither does NPS-1's discharge: where
    NPS-2 hands its share back (the flow falls, and NPS-1's pump climbs its
    curve), NPS-1 is slowed so that its steady discharge at ``viscosity_m2_s``
    (the controller's estimate; the split's design value if None) stays at
    the lowest reached so far.
    """
    q_from = split.clip(flow_m3_s)
    q_a = max(split.flow_min_m3_s, settings.handover_flow_fraction * q_from)
    n = 60
    share_move, share_disengage = 0.15, 0.25
    t1 = share_move * duration_s
    t2 = t1 + share_disengage * duration_s
    # Back onto the split line at the current flow, down to the engagement flow...
    q_c = np.linspace(q_from, q_a, n)
    sp_c = np.array([split.speeds(q) for q in q_c])
    t_c = np.linspace(0.0, t1, n)
    sp_c[0] = speeds
    # ... NPS-2 hands its share back to NPS-1 at constant flow ...
    n1_b, n2_b = _engage_path(split, q_a, n)
    t_b = np.linspace(t1, t2, n)
    # ... and NPS-1 alone ramps the line down to rest.
    q_ramp = np.linspace(q_a, 0.0, n)
    n1_a = np.array([split.nps1_alone_speed(q) for q in q_ramp])
    n1_a[-1] = 0.0
    t_a = np.linspace(t2, duration_s, n)
    t = np.concatenate([t_c, t_b[1:], t_a[1:]])
    n1 = np.concatenate([sp_c[:, 0], n1_b[::-1][1:], n1_a[1:]])
    n2 = np.concatenate([sp_c[:, 1], n2_b[::-1][1:], np.zeros(n - 1)])
    # On the way down no speed ever rises: the path back onto the split line (which may ask for more flow
    # than the line has now) and NPS-2's hand-over (NPS-1 taking its share) are held at the speed reached.
    n1, n2 = np.minimum.accumulate(n1), np.minimum.accumulate(n2)
    n1 = _discharge_never_rises(split, n1, n2, split.viscosity_m2_s if viscosity_m2_s is None else viscosity_m2_s)
    return SpeedPlan(t_s=t, n1=n1, n2=n2, nps2_run_from_s=t2, starting=False)


def _discharge_never_rises(split: SplitMap, n1: NDArray, n2: NDArray, nu: float) -> NDArray:
    line = split.line
    st = line.pipeline.stations[0]
    rho = line.pipeline.density_kg_m3

    def discharge_pa(a: float, b: float) -> float:
        q = steady_flow(line, (a, b), nu)
        return station_pressure_rise_pa(a, q, st.pump, rho) if a > 0.0 else 0.0

    out = n1.copy()
    lowest = discharge_pa(float(out[0]), float(n2[0]))
    for i in range(1, len(out)):
        out[i] = min(out[i], out[i - 1])
        d = discharge_pa(float(out[i]), float(n2[i]))
        if d > lowest + 1.0:
            # NPS-1's rise held at the lowest: the flow that balances the line with it, then its speed.
            b = float(n2[i])
            q_hi = steady_flow(line, (float(out[i]), b), nu)
            balance = lambda q, b=b, r=lowest: driving_pressure_pa(line, q, (0.0, b), nu) + r  # noqa: E731
            q = illinois(balance, 0.0, q_hi) if balance(0.0) > 0.0 > balance(q_hi) else 0.0
            out[i] = min(float(out[i]), speed_for_pressure_rise(lowest, q, st.pump, rho))
            d = discharge_pa(float(out[i]), b)
        lowest = min(lowest, d)
    return out
