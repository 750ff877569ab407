"""The offline closed-loop study: plant, instruments and the control core in one process.

``run_scenario`` reads like the experiment it is: build the plant and the
instruments from the configs, let the control core start the line (or take
over a running one), apply the scenario's schedules and events cycle by
cycle, and record every cycle. ``evaluate`` turns the record into the
metrics of ``oilpipe.metrics``; ``write_outputs`` writes metrics.json,
timeseries.csv and the report.
"""

from __future__ import annotations

import csv
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from controller.core import ControlCore
from controller.modes import Mode
from controller.script import OperatorEvent, OperatorScript, ScriptAction
from controller.settings import ControllerSettings
from oilline.config import PlantConfig
from oilline.hydraulics.line import Line, driving_pressure_pa
from oilline.hydraulics.split import station_power_w
from oilline.hydraulics.steady import steady_flow, steady_point_for_flow
from oilline.scenarios import (
    LocalStopEvent,
    Scenario,
    SensorFaultEvent,
    StationTripEvent,
)
from oilline.signals import measurement_names, station_tag
from oilpipe import metrics as m
from plant_sim.model import PlantOutputs
from plant_sim.plants import make_plant
from plant_sim.plc import (
    PlcConfig,
    StationCommand,
    StationPlcs,
    SupervisorCommands,
    TripCause,
    load_plc_config,
    station_inputs,
    step_with_plcs,
)
from plant_sim.sensors import Sensors, true_signals

__all__ = ["RunRecord", "record_row", "run_scenario", "evaluate", "write_outputs", "Progress"]

BAND_FRACTION = 0.02
PROFILE_MOMENTS_FRACTIONS = (0.0, 0.1, 0.2, 0.45, 1.0)

Progress = Callable[[int, int], None]


@dataclass
class RunRecord:
    """One row per cycle: the plant's true state at t, what was measured, and what the core decided."""

    controller: str
    scenario: Scenario
    plant: PlantConfig
    rows: list[dict] = field(default_factory=list)
    profiles: list[tuple[float, np.ndarray, np.ndarray]] = field(default_factory=list)
    transitions: list[dict] = field(default_factory=list)
    wall_s: float = 0.0
    timeline: list[dict] | None = None
    """What happened when, for the report (a HIL run fills it from its logs)."""
    run_info: dict | None = None
    """How the run was made, for the report (a HIL run: its transport and clock)."""

    def column(self, name: str) -> np.ndarray:
        return np.array([r[name] for r in self.rows], dtype=float)

    def strings(self, name: str) -> list[str]:
        return [str(r[name]) for r in self.rows]


def _station_index(plant: PlantConfig, name: str) -> int:
    names = [s.name for s in plant.pipeline.stations]
    low = [n.lower() for n in names]
    if name.lower() not in low:
        raise ValueError(f"unknown station {name!r}; stations are {names}")
    return low.index(name.lower())


def station_states(plcs: StationPlcs, cfg: PlantConfig) -> dict[str, bool]:
    """The station PLCs' state bits, under their tag names, as the controller reads them."""
    out: dict[str, bool] = {}
    for st, status in zip(cfg.pipeline.stations, plcs.status(), strict=True):
        for role in ("running", "tripped", "local_mode", "cutback_active", "stopped_locally"):
            out[station_tag(st.name, role)] = bool(getattr(status, role))
    return out


def record_row(
    t_s: float,
    out: PlantOutputs,
    flow_measured_m3_s: float | None,
    setpoint_m3_s: float,
    speed_cmd: tuple[float, ...],
    diagnostics: dict,
    mode: str,
    status: str,
    compute_ms: float,
    verdicts: dict[str, str] | None = None,
    tags: Sequence[str] = (),
    *,
    stations: Sequence[str],
) -> dict:
    """One cycle of a record: the true plant state at t and what the controller decided then.

    ``stations`` are the line's station names: each gets its columns (``<station>_speed_cmd``,
    ``_speed``, ``_suction_bar``, ``_discharge_bar``, ``_running``).

    ``verdicts`` are the validator's reasons for the readings it did not take as read
    (tag -> missing, nan, range, frozen, jump, bias, drift); each of ``tags`` gets
    a column ``verdict_<tag>`` (``ok`` or the reason). Every station's state
    (``<station>_state``), the line-up, the line's viscosity estimate and the
    fallback reason come from the core's diagnostics.

    The offline study and the HIL runner (``oilpipe.hil``) both build their
    records with it, so their metrics are computed from the same columns.
    """
    d = diagnostics
    row: dict = {
        "t_s": t_s,
        "flow_true_m3_s": out.flow_m3_s,
        "flow_measured_m3_s": math.nan if flow_measured_m3_s is None else flow_measured_m3_s,
        "setpoint_m3_s": setpoint_m3_s,
    }
    row.update((station_tag(n, "speed_cmd"), speed_cmd[k]) for k, n in enumerate(stations))
    row.update((station_tag(n, "speed"), out.speeds[k]) for k, n in enumerate(stations))
    for k, n in enumerate(stations):
        row[station_tag(n, "suction_bar")] = out.suction_bar[k]
        row[station_tag(n, "discharge_bar")] = out.discharge_bar[k]
    row.update((station_tag(n, "running"), float(out.running[k] and out.speeds[k] > 0.0)) for k, n in enumerate(stations))
    return row | {
        "min_line_bar": out.min_line_bar,
        "max_pressure_bar": out.max_pressure_bar,
        "viscosity_m2_s": out.viscosity_m2_s,
        "flow_estimate_m3_s": _num(d.get("flow_estimate_m3_s")),
        "disturbance_estimate_m3_s": _num(d.get("disturbance_estimate_m3_s")),
        "a_hat": _num(d.get("a_hat")),
        "qp_status": str(d.get("qp_status", "") or ""),
        "slack_max": _num(d.get("slack_max")),
        "nis": _num(d.get("nis")),
        "viscosity_estimate_m2_s": _num(d.get("viscosity_estimate_m2_s")),
        "target_flow_m3_s": _num(d.get("target_flow_m3_s")),
        "setpoint_reachable": d.get("setpoint_reachable", ""),
        "fallback_rung": _num(d.get("fallback_rung"), 0.0),
        "mode": mode,
        "status": status,
        "compute_ms": compute_ms,
        "line_flow_estimate_m3_s": _num(d.get("line_flow_estimate_m3_s")),
        "sensor_faults": str(d.get("sensor_faults", "") or ""),
        "substituted": str(d.get("substituted", "") or ""),
        "safety_intervened": float(bool(d.get("safety_intervened", False))),
        "safety_binding": str(d.get("safety_binding", "") or ""),
        "safety_degraded": float(bool(d.get("safety_degraded", False))),
        "verdicts": ",".join(f"{tag}:{why}" for tag, why in sorted((verdicts or {}).items())),
        "setpoint_unreachable": float(bool(d.get("setpoint_unreachable", False))),
        "lineup": str(d.get("lineup", "") or ""),
        "lineup_advice": str(d.get("lineup_advice", "") or ""),
        "lineup_change": str(d.get("lineup_change", "") or ""),
        "line_viscosity_m2_s": _num(d.get("line_viscosity_m2_s")),
        "fallback_reason": str(d.get("fallback_reason", "") or ""),
        **{k: str(v) for k, v in d.items() if k.endswith("_state") and isinstance(v, str)},
        **{f"verdict_{tag}": (verdicts or {}).get(tag, "ok") for tag in tags},
    }


def _num(v, default: float = math.nan) -> float:
    """A diagnostic as a float; absent or not a number gives ``default``."""
    try:
        return float(v)
    except (TypeError, ValueError):
        return default


def run_scenario(
    scenario: Scenario,
    plant_config: PlantConfig,
    settings: ControllerSettings,
    controller: str,
    progress: Progress | None = None,
    plc: PlcConfig | None = None,
) -> RunRecord:
    """Run one scenario with one operating controller; returns the per-cycle record."""
    cfg = plant_config.model_copy(update={"plant_model": scenario.plant_model})
    dt = scenario.cycle_s
    nu0 = scenario.viscosity_at(0.0)
    line = Line.from_config(cfg)
    core = ControlCore(cfg, settings, dt, scenario.setpoint_at(0.0), scenario.startup_s, operating=controller)
    if scenario.start_from_rest:
        plant = make_plant(cfg)
        plant.set_viscosity(nu0)  # the operator's start comes from the script, at 0 s
    else:
        speeds, running = steady_start(cfg, core.lineups, scenario.setpoint_at(0.0), nu0, settings)
        plant = make_plant(cfg, flow_m3_s=steady_flow(line, speeds, nu0), speeds=speeds)
        for k, on in enumerate(running):
            plant.set_running(k, on)
        plant.set_viscosity(nu0)
        core.take_over(speeds, running, Mode.AUTO, 0.0)
    tags = measurement_names(cfg.pipeline)
    names = [st.name for st in cfg.pipeline.stations]
    sensors = Sensors(scenario.noise, tags)
    out = plant.outputs
    # The station PLCs stand between the core and the drives, as in the plant process.
    plcs = StationPlcs(plc or load_plc_config(), cfg, tuple(out.running), tuple(out.speeds))
    record = RunRecord(controller=controller, scenario=scenario, plant=cfg)
    n = scenario.cycles
    moments = sorted({min(n - 1, int(round(f * (n - 1)))) for f in PROFILE_MOMENTS_FRACTIONS})
    script = OperatorScript(scenario, 0.0, [s.name for s in cfg.pipeline.stations])
    events = sorted((e for e in scenario.events if not isinstance(e, OperatorEvent)), key=lambda e: e.t_s)
    next_event = 0
    releases: list[tuple[float, int]] = []  # (end_s, station) of local stops
    wall0 = time.perf_counter()
    for k in range(n):
        t = k * dt
        record.transitions += [_script_transition(a, t) for a in script.apply(core, t, t)
                               if a.kind == "lineup" or not a.accepted]
        for rel in [r for r in releases if r[0] <= t + 1e-9]:
            releases.remove(rel)
            plcs.local_release(rel[1], t, source="scenario")
        while next_event < len(events) and events[next_event].t_s <= t + 1e-9:
            ev = events[next_event]
            next_event += 1
            if isinstance(ev, SensorFaultEvent):
                sensors.add_fault(ev)
            elif isinstance(ev, StationTripEvent):
                plcs.trip(_station_index(cfg, ev.station), TripCause.EXTERNAL, t)
            elif isinstance(ev, LocalStopEvent):
                plcs.local_stop(_station_index(cfg, ev.station), t, source="scenario")
                if ev.end_s is not None:
                    releases.append((ev.end_s, _station_index(cfg, ev.station)))
            # plant_fault events concern the plant process (HIL) and do nothing offline
        readings = sensors.read(true_signals(out, cfg.pipeline), t)
        readings |= station_states(plcs, cfg)
        res = core.step(readings, t)
        record.rows.append(
            record_row(t, out, readings.get("flow_m3_s"), res.setpoint_m3_s, res.speeds, res.diagnostics,
                       str(res.mode), res.status, res.compute_ms, res.bad, tags, stations=names)
        )
        record.transitions += [
            {"t_s": tr.t_s, "from": str(tr.source), "to": str(tr.target), "reason": tr.reason, "by": tr.by}
            for tr in res.transitions
        ]
        if k in moments:
            record.profiles.append(_profile_with_suctions(out, line))
        commands = SupervisorCommands(
            heartbeat=k + 1,
            stations=tuple(StationCommand(run=r, speed_setpoint=v) for r, v in zip(res.run, res.speeds, strict=True)),
        )
        out = step_with_plcs(plant, plcs, commands, dt, scenario.viscosity_at(t))
        plcs.scan_interlocks(out.time_s, dt, station_inputs(out))
        plcs.take_events()  # the plant process logs them; offline nobody reads them
        if progress is not None:
            progress(k + 1, n)
    record.wall_s = time.perf_counter() - wall0
    return record


def _script_transition(action: ScriptAction, t_s: float) -> dict:
    """A line-up the scenario applied, or anything of its the core refused, as the record's transitions
    show it (as an operator's refusal: recorded, and the run goes on)."""
    if action.accepted:
        reason = f"line-up {action.what}"
    elif action.command:
        reason = f"command {action.command!r} refused: {action.error}"
    else:
        reason = f"{'line-up' if action.kind == 'lineup' else action.kind} refused: {action.error}"
    return {"t_s": t_s, "from": action.mode, "to": action.mode, "by": "scenario", "reason": reason}


def steady_start(cfg: PlantConfig, lineups, setpoint_m3_s: float, viscosity_m2_s: float,
                 settings: ControllerSettings) -> tuple[tuple[float, ...], tuple[bool, ...]]:
    """Speeds and run states of a line in steady operation at the first setpoint, within every limit.

    The load split of the whole line when it holds the setpoint; otherwise the
    line-up that does (``controller.lineup``), or, if none does, the nearest
    flow the widest line-up can hold: a study never starts outside the limits.
    """
    line = Line.from_config(cfg)
    full = tuple(range(len(cfg.pipeline.stations)))
    point = steady_point_for_flow(line, setpoint_m3_s, viscosity_m2_s, settings.split.rule,
                                  settings.split.suction_margin_bar)
    if point.feasible:
        return tuple(point.speeds), tuple(True for _ in full)
    ranges = {lu: r for lu, r in lineups.ranges(viscosity_m2_s).items() if r is not None}
    holding = [lu for lu, r in ranges.items() if r.contains(setpoint_m3_s)]
    lineup = max(holding, key=len) if holding else max(ranges, key=lambda lu: (len(lu), ranges[lu].flow_max_m3_s))
    rng = ranges[lineup]
    q = rng.clip(setpoint_m3_s)
    mid = 0.5 * (rng.flow_min_m3_s + rng.flow_max_m3_s)
    for step in range(51):  # the range is the viscosity bucket's: step inward until the point holds here
        speeds = lineups.point(lineup, q + (mid - q) * step / 50, viscosity_m2_s)
        if speeds is not None:
            return tuple(speeds), tuple(k in lineup for k in full)
    return tuple(point.speeds), tuple(True for _ in full)


def _profile_with_suctions(out: PlantOutputs, line: Line) -> tuple[float, np.ndarray, np.ndarray]:
    """The profile with each station's suction just before its discharge, so the jump is drawn upright."""
    x, p = out.profile.x_km.copy(), out.profile.pressure_bar.copy()
    for k in sorted(range(len(line.station_index)), reverse=True):
        i = line.station_index[k]
        if k:  # NPS-1's suction is the supply tank, outside the line
            x = np.insert(x, i, x[i])
            p = np.insert(p, i, out.suction_bar[k])
    return out.time_s, x, p


OPERATING_MODES = frozenset({"Auto", "Fallback", "Manual"})


def operating_mask(rec: RunRecord) -> np.ndarray:
    """Cycles in operation: from the scenario's operating start, in Auto, Fallback or Manual.

    The window ends at any stop, protective or commanded (Stopping, Stopped),
    and opens again at the next operation (after a new start-up): a line that
    is stopping is not held to the operating limits nor to the setpoint.
    """
    t = rec.column("t_s")
    modes = rec.strings("mode")
    return (t >= rec.scenario.operation_start_s - 1e-9) & np.array([m in OPERATING_MODES for m in modes])


def _operation_window(rec: RunRecord) -> tuple[float, float]:
    """First and last instant of operation (for the time axes of the integrals and settling). [s]"""
    t = rec.column("t_s")
    op = operating_mask(rec)
    if not op.any():
        return rec.scenario.operation_start_s, rec.scenario.operation_start_s
    return float(t[op][0]), float(t[op][-1]) + rec.scenario.cycle_s


def _viscosity_jump(rec: RunRecord) -> tuple[float, float, float] | None:
    sched = rec.scenario.viscosity
    if len(sched) < 2:
        return None
    return sched[1].t_s, sched[0].m2_s, sched[1].m2_s


def _true_discrete_pole(rec: RunRecord, t_s: float) -> float:
    """exp(-dt / tau) of the true plant at the recorded operating point: what a_hat should be. [-]"""
    line = Line.from_config(rec.plant)
    t = rec.column("t_s")
    i = int(np.searchsorted(t, t_s) - 1)
    row = rec.rows[max(i, 0)]
    q = row["flow_true_m3_s"]
    speeds = tuple(row[station_tag(st.name, "speed")] for st in rec.plant.pipeline.stations)
    nu = row["viscosity_m2_s"]
    dq = 1e-4
    slope = (driving_pressure_pa(line, q + dq, speeds, nu) - driving_pressure_pa(line, q - dq, speeds, nu)) / (2 * dq)
    tau = line.pipeline.inertance_pa_s2_m3 / -slope
    return math.exp(-rec.scenario.cycle_s / tau)


def evaluate(rec: RunRecord) -> dict:
    """The metrics of one run (keys documented in the module docstring of oilpipe.metrics)."""
    sc, cfg = rec.scenario, rec.plant
    names = [st.name for st in cfg.pipeline.stations]
    dt = sc.cycle_s
    t = rec.column("t_s")
    q = rec.column("flow_true_m3_s")
    sp = rec.column("setpoint_m3_s")
    t0, t1 = _operation_window(rec)
    op = operating_mask(rec)
    e = q - sp
    res: dict = {}
    res.update(m.error_integrals(t[op], e[op], dt, t0))
    res["max_abs_error_l_s"] = float(np.max(np.abs(e[op])) * 1e3) if op.any() else None
    res["time_outside_band_s"] = m.time_outside_band_s(e[op], sp[op], BAND_FRACTION, dt)
    res["overshoot_pct"] = m.overshoot_pct(q[op], sp[op])
    sp_changes = [s.t_s for s in sc.setpoint if t0 < s.t_s < t1]
    t_ref = max([t0, *sp_changes])
    res["settling_time_s"] = m.settling_time_s(t[op], e[op], sp[op], BAND_FRACTION, t_ref)
    jump = _viscosity_jump(rec)
    res["k_dist"] = None
    if jump is not None and t0 <= jump[0] < t1:
        t_j, nu_a, nu_b = jump
        line = Line.from_config(cfg)
        i = int(np.searchsorted(t, t_j) - 1)
        speeds = tuple(rec.rows[i][station_tag(n, "speed")] for n in names)
        dq_open = steady_flow(line, speeds, nu_b) - steady_flow(line, speeds, nu_a)
        after = op & (t >= t_j)
        res["k_dist"] = m.k_dist(e[after], dq_open)
    running = {n: rec.column(station_tag(n, "running")) > 0.5 for n in names}
    res["min_line_pressure_bar"] = float(np.min(rec.column("min_line_bar")))
    for st in cfg.pipeline.stations[1:]:
        # The lowest suction of each station with a suction limit, while it runs.
        if st.suction_pressure_min_bar is not None:
            run = running[st.name]
            suction = rec.column(station_tag(st.name, "suction_bar"))
            res[f"min_{st.name.lower()}_suction_bar"] = float(np.min(suction[run])) if run.any() else None
    res["max_pressure_bar"] = float(np.max(rec.column("max_pressure_bar")))
    dp = np.max([rec.column(station_tag(n, "discharge_bar")) - rec.column(station_tag(n, "suction_bar"))
                 for n in names], axis=0)
    res["max_station_dp_mpa"] = float(np.max(dp) / 10.0)
    # The pressure-rate limit binds a running station's discharge; a station that trips or stops runs
    # down on its drive, whatever the controller does.
    rates = []
    for n in names:
        run = running[n]
        both = np.concatenate([[False], run[1:] & run[:-1]])
        rates.append(np.where(both, m.max_rate(rec.column(station_tag(n, "discharge_bar")), dt), 0.0))
    rate = np.max(rates, axis=0)
    res["max_pressure_rate_bar_s"] = float(np.max(rate))
    # A trip's own surge: over the limit in its window, with no command of the controller's adding to it.
    excused = trip_surge_cycles(rec) & ~commands_rose(rec)
    res["trip_surge_cycles"] = int(np.count_nonzero(excused & (rate > cfg.limits.pressure_rate_max_bar_s + 1e-9)))
    violations = limit_violations(rec, np.where(excused, 0.0, rate), dp, running, op)
    res["limit_violation_cycles"] = int(np.count_nonzero(violations))
    res["cycle_compute_ms"] = m.percentiles_ms(rec.column("compute_ms"))
    # Adaptive-controller figures, where the controller reports estimates.
    d_hat = rec.column("disturbance_estimate_m3_s")
    if np.isfinite(d_hat).any():
        res["disturbance_response_s"] = (
            m.response_time_s(t, np.nan_to_num(d_hat), jump[0], 300.0) if jump is not None else None
        )
        a_hat = rec.column("a_hat")
        if jump is not None:
            i = int(np.searchsorted(t, jump[0]) - 1)
            a_true = _true_discrete_pole(rec, jump[0])
            res["a_hat_error_pct_before_jump"] = float(abs(a_hat[i] - a_true) / a_true * 100.0)
        else:
            res["a_hat_error_pct_before_jump"] = None
        qp = rec.strings("qp_status")
        res["qp_failures"] = int(sum(1 for s in qp if s and s != "solved"))
    modes = rec.strings("mode")
    res["fallback_cycles"] = int(
        sum(1 for md, rung in zip(modes, rec.column("fallback_rung"), strict=True) if md == "Fallback" or rung > 0)
    )
    statuses = rec.strings("status")
    res["setpoint_unreachable_s"] = float(sum(1 for s in statuses if s == "setpoint_unreachable") * dt)
    # What the last word did, and which transmitters the others contradicted (tag: bias|drift).
    res["safety_interventions"] = int(np.count_nonzero(rec.column("safety_intervened") > 0.5))
    res["safety_degraded_cycles"] = int(np.count_nonzero(rec.column("safety_degraded") > 0.5))
    res["sensor_faults_flagged"] = sorted({f for r in rec.rows for f in str(r["sensor_faults"]).split(",") if f})
    res.update(energy_used(rec, running))
    return res


def energy_used(rec: RunRecord, running: dict[str, np.ndarray]) -> dict:
    """Electric energy of the run, from the plant's truth: each running station's rise and flow over its pump
    and drive efficiencies, over the whole run; the volume delivered, and the energy per m^3 of it."""
    cfg, dt = rec.plant, rec.scenario.cycle_s
    q = rec.column("flow_true_m3_s")
    rho = cfg.pipeline.density_kg_m3
    station_kwh = {}
    for st in cfg.pipeline.stations:
        rise_pa = (rec.column(station_tag(st.name, "discharge_bar")) - rec.column(station_tag(st.name, "suction_bar"))) * 1e5
        power_w = [station_power_w(st, float(r), float(f), rho) if on else 0.0
                   for r, f, on in zip(rise_pa, q, running[st.name], strict=True)]
        station_kwh[st.name] = float(np.sum(power_w) * dt / 3.6e6)
    energy = float(sum(station_kwh.values()))
    delivered = float(np.sum(np.clip(q, 0.0, None)) * dt)
    return {"energy_kwh": energy, "delivered_m3": delivered,
            "specific_energy_kwh_m3": energy / delivered if delivered > 0.0 else None,
            "station_energy_kwh": station_kwh}


def trip_surge_cycles(rec: RunRecord) -> np.ndarray:
    """Per cycle: inside a station trip's surge, from the trip until its drive has run down (and, on the MOC plant,
    the surge has crossed the line and back, 2 L / c). No controller can stop the pressure change a trip causes:
    its speeds move at their rate limit, the surge at the tripped drive's."""
    t = rec.column("t_s")
    out = np.zeros(len(t), dtype=bool)
    cfg = rec.plant
    travel = 2.0 * cfg.pipeline.length_m / cfg.pipeline.wave_speed_m_s if cfg.plant_model == "moc" else 0.0
    for ev in rec.scenario.events:
        if not isinstance(ev, StationTripEvent) or ev.station not in [s.name for s in cfg.pipeline.stations]:
            continue
        speed = rec.column(station_tag(ev.station, "speed"))
        after = np.flatnonzero((t >= ev.t_s) & (speed <= 0.0))
        t_down = float(t[after[0]]) if len(after) else float(t[-1])
        out |= (t >= ev.t_s) & (t <= t_down + travel + rec.scenario.cycle_s + 1e-9)
    return out


def commands_rose(rec: RunRecord) -> np.ndarray:
    """Per cycle: did any station's speed command rise in the cycle before (the change that acts by now), by more
    than 1 % of the speed-rate limit (the safety layer's solution of a held speed moves by far less)?"""
    n = len(rec.rows)
    out = np.zeros(n, dtype=bool)
    tol = 0.01 * rec.plant.limits.speed_rate_max_per_cycle
    for st in rec.plant.pipeline.stations:
        cmd = rec.column(station_tag(st.name, "speed_cmd"))
        rose = np.concatenate([[False], np.diff(cmd) > tol])  # decided at k, applied by k + 1
        out[1:] |= rose[:-1]
    return out


def limit_violations(rec: RunRecord, rate: np.ndarray, dp_bar: np.ndarray, running: dict[str, np.ndarray],
                     op: np.ndarray) -> np.ndarray:
    """Per cycle: is any limit broken? The set of limits is the one documented in docs/physics.md.

    ``running``: each station's running flag per cycle, by name."""
    cfg = rec.plant
    lim = cfg.limits
    tol = 1e-9
    bad = rec.column("max_pressure_bar") > lim.pressure_max_bar + tol
    bad |= dp_bar > lim.station_dp_max_mpa * 10.0 + tol
    bad |= rate > lim.pressure_rate_max_bar_s + tol
    for st in cfg.pipeline.stations[1:]:
        if st.suction_pressure_min_bar is not None:
            bad |= running[st.name] & (rec.column(station_tag(st.name, "suction_bar")) < st.suction_pressure_min_bar - tol)
    # P_min: the operating minimum in operation, the transient one while starting; a line that is
    # stopping or stopped comes to rest, which drains its high points whatever the speeds.
    starting = np.array([md == "Starting" for md in rec.strings("mode")])
    p_min = np.where(op, lim.line_pressure_min_bar, np.where(starting, lim.line_pressure_min_transient_bar, -np.inf))
    bad |= rec.column("min_line_bar") < p_min - tol
    # A station that starts or stops (a start-up, a change of line-up) passes below its lowest speed.
    changing = np.array([s == "lineup_change" for s in rec.strings("status")])
    for st in cfg.pipeline.stations:
        n = rec.column(station_tag(st.name, "speed_cmd"))
        bad |= n > st.speed_max + tol
        bad |= op & ~changing & (n > 0.0) & (n < st.speed_min - tol)
        # The rate limit binds a running drive; a stop command (setpoint 0) is the drive's own ramp-down.
        both_on = np.concatenate([[False], (n[1:] > 0.0) & (n[:-1] > 0.0)])
        bad |= both_on & (m.max_rate(n, 1.0) > lim.speed_rate_max_per_cycle + tol)
    return bad


def station_columns(names: Sequence[str]) -> tuple[str, ...]:
    """The stations' columns of the time series, in its order."""
    out = [station_tag(n, "speed_cmd") for n in names] + [station_tag(n, "running") for n in names]
    out += [station_tag(n, "speed") for n in names]
    for n in names:
        out += [station_tag(n, "suction_bar"), station_tag(n, "discharge_bar")]
    return tuple(out)


TIMESERIES_HEAD = ("t_s", "flow_true_m3_s", "flow_measured_m3_s", "setpoint_m3_s")
TIMESERIES_COLUMNS = (
    "min_line_bar", "max_pressure_bar", "viscosity_m2_s", "flow_estimate_m3_s",
    "disturbance_estimate_m3_s", "a_hat", "nis", "viscosity_estimate_m2_s", "target_flow_m3_s", "slack_max",
    "setpoint_reachable", "qp_status", "fallback_rung", "mode", "status", "compute_ms",
    "line_flow_estimate_m3_s", "sensor_faults", "substituted", "safety_intervened", "safety_binding",
    "safety_degraded", "verdicts", "setpoint_unreachable", "lineup", "lineup_advice", "lineup_change",
    "line_viscosity_m2_s", "fallback_reason",
)
"""The fixed columns after the head and the stations' (``station_columns``); after them every station's state
(``nps1_state``, ...) and a verdict per validated tag (``verdict_flow_m3_s``, ...), as many as the line has."""


def timeseries_columns(records: list[RunRecord]) -> tuple[str, ...]:
    """The head, the stations', the fixed columns, then the line's own: station states and per-tag verdicts, in
    first-seen order."""
    names = [s.name for s in records[0].plant.pipeline.stations] if records else []
    extra: dict[str, None] = {}
    for rec in records:
        for r in rec.rows[:1]:
            extra.update((k, None) for k in r if k.endswith("_state") and k not in TIMESERIES_COLUMNS)
    for rec in records:
        for r in rec.rows[:1]:
            extra.update((k, None) for k in r if k.startswith("verdict_"))
    return (*TIMESERIES_HEAD, *station_columns(names), *TIMESERIES_COLUMNS, *extra)


def write_timeseries(records: list[RunRecord], path: Path) -> None:
    columns = timeseries_columns(records)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(("controller", *columns))
        for rec in records:
            for r in rec.rows:
                w.writerow((rec.controller, *(_fmt(r.get(c, "")) for c in columns)))


def _fmt(v) -> str:
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.9g}"
    return str(v)


def write_outputs(records: list[RunRecord], out_dir: Path, report: bool = True) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    doc = {
        "scenario": records[0].scenario.name,
        "plant_model": records[0].plant.plant_model,
        "dt_s": records[0].scenario.cycle_s,
        "wall_s": sum(r.wall_s for r in records),
        "controllers": {r.controller: evaluate(r) for r in records},
        "transitions": {r.controller: r.transitions for r in records},
    }
    (out_dir / "metrics.json").write_text(json.dumps(doc, indent=2, allow_nan=False, default=_json_default))
    write_timeseries(records, out_dir / "timeseries.csv")
    if report:
        from oilpipe.report import write_report

        write_report(records, doc, out_dir)
    return doc


def _json_default(v):
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"not JSON serialisable: {type(v)}")


def terminal_progress(label: str) -> Progress | None:
    """A progress bar on stderr when it is a terminal; nothing otherwise."""
    if not sys.stderr.isatty():
        return None
    last = [-1]

    def show(done: int, total: int) -> None:
        pct = done * 100 // total
        if pct != last[0]:
            last[0] = pct
            bar = "#" * (pct // 4)
            sys.stderr.write(f"\r{label:>12} [{bar:<25}] {pct:3d}%")
            if done == total:
                sys.stderr.write("\n")
            sys.stderr.flush()

    return show
