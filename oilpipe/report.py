"""report.html: what ran, the metrics with their units, the run's timeline and the study's Fig. 2-11.

The page says what produced it (the offline study, or a HIL run with its protocol, clock and
operator path: ``RunRecord.run_info``, set by :mod:`oilpipe.hil`), lists the run's events in
time order (mode changes, operator actions, alarms, the plant's and the scenario's events:
``RunRecord.timeline`` where the runner kept one, otherwise from the scenario, the mode
transitions and the record's status columns) and marks them on the flow figure. Each figure has
a caption.
"""

from __future__ import annotations

import html
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from oilline.signals import station_tag  # noqa: E402

__all__ = ["write_report"]

BAND = 0.02
MAX_TIMELINE_ROWS = 400
TIMELINE_STYLE = {  # kind -> (colour, label) on the flow figure and in the table
    "mode": ("tab:purple", "mode change"),
    "operator": ("tab:green", "operator"),
    "alarm": ("tab:red", "alarm"),
    "fault": ("tab:orange", "fault / scenario"),
    "plant": ("tab:brown", "plant / station PLC"),
    "service": ("tab:gray", "service"),
}
UNITS = {
    "iae_m3": "m3", "ise_m6_s": "m6/s", "itae_m3_s": "m3 s", "max_abs_error_l_s": "l/s",
    "time_outside_band_s": "s", "overshoot_pct": "%", "settling_time_s": "s", "k_dist": "-",
    "min_line_pressure_bar": "bar", "max_pressure_bar": "bar",
    "max_station_dp_mpa": "MPa", "max_pressure_rate_bar_s": "bar/s", "limit_violation_cycles": "cycles",
    "cycle_compute_ms": "ms", "disturbance_response_s": "s", "a_hat_error_pct_before_jump": "%",
    "qp_failures": "cycles", "fallback_cycles": "cycles", "setpoint_unreachable_s": "s",
    "safety_interventions": "cycles", "safety_degraded_cycles": "cycles", "sensor_faults_flagged": "tags",
    "energy_kwh": "kWh", "delivered_m3": "m3", "specific_energy_kwh_m3": "kWh/m3", "station_energy_kwh": "kWh",
}


def _unit(key: str) -> str:
    if key in UNITS:
        return UNITS[key]
    for suffix, unit in (("_ms", "ms"), ("_bar_s", "bar/s"), ("_bar", "bar"), ("_pct", "%"), ("_cycles", "cycles"),
                         ("_l_s", "l/s"), ("_m3_s", "m3/s"), ("_s", "s")):
        if key.endswith(suffix):
            return unit
    return ""


# ---------------------------------------------------------------- the run's story


def scenario_timeline(scenario) -> list[dict]:
    """The scenario's own events: operator side (``operator``) and plant side (``fault``), on its clock."""
    from oilline.scenarios import (
        CommandEvent,
        LocalStopEvent,
        ManualSpeedEvent,
        ModeEvent,
        PlantFaultEvent,
        SensorFaultEvent,
        StationTripEvent,
    )

    out: list[dict] = []

    def add(t, kind, text, source="scenario"):
        out.append({"t_s": float(t), "kind": kind, "source": source, "text": text})

    for step in scenario.setpoint[1:]:
        add(step.t_s, "operator", f"setpoint {step.flow_m3_s:g} m3/s")
    for v in scenario.viscosity[1:]:
        add(v.t_s, "fault", f"viscosity {v.m2_s:.3g} m2/s (oil change)")
    for e in scenario.events:
        if isinstance(e, SensorFaultEvent):
            end = "" if e.end_s is None else f" until {e.end_s / 60:.0f} min"
            add(e.t_s, "fault", f"sensor fault {e.fault} on {e.tag} (magnitude {e.magnitude:g}){end}")
        elif isinstance(e, StationTripEvent):
            add(e.t_s, "fault", f"{e.station} trips")
        elif isinstance(e, LocalStopEvent):
            add(e.t_s, "fault", f"{e.station} stopped locally")
            if e.end_s is not None:
                add(e.end_s, "fault", f"{e.station} released locally")
        elif isinstance(e, PlantFaultEvent):
            add(e.t_s, "fault", f"plant communication fault {e.fault}")
        elif isinstance(e, ModeEvent):
            add(e.t_s, "operator", f"mode {e.mode}")
        elif isinstance(e, ManualSpeedEvent):
            add(e.t_s, "operator", f"{e.station} manual speed {e.speed:g}")
        elif isinstance(e, CommandEvent):
            add(e.t_s, "operator", f"{e.command}")
    if scenario.start_from_rest:
        add(0.0, "operator", "start")
    return out


ALARM_OFF_DELAY_CYCLES = 5
"""A derived alarm clears only after its condition has been absent this many cycles (no chatter)."""


def _status_changes(rec) -> list[dict]:
    """Alarms an offline run has no historian for: changes of the record's status columns.

    Raised when the condition appears (or its value changes), cleared after it has been absent for
    ``ALARM_OFF_DELAY_CYCLES`` cycles, as an alarm system's off-delay would.
    """
    out: list[dict] = []
    t = rec.column("t_s") if rec.rows else []
    watched = (("status", "setpoint_unreachable", "setpoint unreachable"),
               ("sensor_faults", None, "transmitters flagged by the cross-check"),
               ("safety_degraded", None, "safety layer degraded"))
    for col, value, label in watched:
        active, absent = "", 0
        for i, r in enumerate(rec.rows):
            cur = str(r[col])
            if value is not None:
                cur = value if cur == value else ""
            elif cur in ("0", "0.0", "nan", ""):
                cur = ""
            if cur:
                absent = 0
                if cur != active:
                    text = f"{label}: {cur}" if col == "sensor_faults" else label
                    out.append({"t_s": float(t[i]), "kind": "alarm", "source": "controller", "text": text})
                    active = cur
            elif active:
                absent += 1
                if absent >= ALARM_OFF_DELAY_CYCLES:
                    out.append({"t_s": float(t[i - absent + 1]), "kind": "alarm", "source": "controller",
                                "text": f"cleared: {label}"})
                    active, absent = "", 0
    return out


def run_timeline(rec) -> list[dict]:
    """The events of one run, in time order (the runner's own list if it kept one)."""
    kept = rec.timeline
    if kept is not None:
        return list(kept)
    out = scenario_timeline(rec.scenario)
    out += [{"t_s": float(tr["t_s"]), "kind": "mode",
             "source": "controller" if tr.get("by") in (None, "", "controller") else f"controller ({tr['by']})",
             "text": f"{tr['from']} -> {tr['to']}: {tr.get('reason', '')}"} for tr in rec.transitions]
    out += _status_changes(rec)
    return sorted(out, key=lambda e: (e["t_s"], e["kind"]))


def run_title(records) -> tuple[str, str]:
    """(title, one-line description of how the run was made)."""
    info = records[0].run_info or {"kind": "study"}
    sc = records[0].scenario
    if info.get("kind") == "hil":
        proto = {"modbus": "Modbus TCP", "opcua": "OPC UA"}.get(str(info.get("io")), str(info.get("io")))
        clock = "lockstep" if info.get("lockstep") else f"time scale {info.get('time_scale', 1):g}x"
        how = (f"hardware-in-the-loop: plant and controller as two processes on {proto}, {clock}, "
               f"operator actions via {'the OPC UA dispatch server' if info.get('operator') == 'opcua' else 'the controller scenario script'}")
        return f"oilpipe HIL: {sc.name} ({proto}, {clock})", how
    how = "offline study: plant, instruments and controller in one process, one cycle after another"
    return f"oilpipe study: {sc.name} (offline, {', '.join(r.controller for r in records)})", how


def _save(fig, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


def _minutes(rec) -> np.ndarray:
    return rec.column("t_s") / 60.0


def _fig_flow(records, out: Path, timeline: list[dict]) -> str:
    fig, ax = plt.subplots(figsize=(10, 4.6))
    for rec in records:
        ax.plot(_minutes(rec), rec.column("flow_true_m3_s"), label=f"{rec.controller} (true flow)", lw=1.2)
    sp = records[0].column("setpoint_m3_s")
    t = _minutes(records[0])
    ax.plot(t, sp, "k--", lw=0.8, label="setpoint")
    ax.fill_between(t, sp * (1 - BAND), sp * (1 + BAND), color="0.85", label="+-2 % band")
    # The timeline: a tick per event at the top of the axes, numbered as in the table below the figure.
    seen: set[str] = set()
    ymax = float(np.nanmax([np.nanmax(r.column("flow_true_m3_s")) for r in records] + [np.nanmax(sp)]))
    y0 = ymax * 1.04 if np.isfinite(ymax) and ymax > 0 else 1.0
    for i, ev in enumerate(timeline[:MAX_TIMELINE_ROWS], start=1):
        if not np.isfinite(ev["t_s"]):
            continue
        colour, label = TIMELINE_STYLE.get(ev["kind"], ("k", ev["kind"]))
        ax.axvline(ev["t_s"] / 60.0, color=colour, lw=0.6, alpha=0.35)
        ax.plot([ev["t_s"] / 60.0], [y0], marker="v", color=colour, ms=5, ls="none",
                label=None if label in seen else label)
        seen.add(label)
        if len(timeline) <= 40:
            ax.annotate(str(i), (ev["t_s"] / 60.0, y0), xytext=(0, 4), textcoords="offset points", fontsize=6,
                        ha="center", color=colour)
    ax.set_ylim(top=y0 * 1.06)
    ax.set(xlabel="time [min]", ylabel="flow [m3/s]", title="Flow, setpoint and the run's events (Fig. 2)")
    ax.legend(loc="lower right", fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    return _save(fig, out / "fig_flow.png")


def _fig_pressures(records, out: Path) -> str:
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, which in zip(axes, ("discharge", "suction"), strict=True):
        for rec in records:
            for st in rec.plant.pipeline.stations:
                ax.plot(_minutes(rec), rec.column(station_tag(st.name, f"{which}_bar")), lw=1,
                        label=f"{rec.controller} {st.name}")
        ax.set(xlabel="time [min]", ylabel="pressure [bar abs]", title=f"Station {which} (Fig. 3-4)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return _save(fig, out / "fig_station_pressures.png")


def _fig_integrals(records, out: Path) -> str:
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for rec in records:
        t = rec.column("t_s")
        e = rec.column("flow_true_m3_s") - rec.column("setpoint_m3_s")
        op = t >= rec.scenario.operation_start_s
        dt = rec.scenario.cycle_s
        axes[0].plot(t[op] / 60, np.cumsum(np.abs(e[op])) * dt, label=rec.controller)
        axes[1].plot(t[op] / 60, np.cumsum(e[op] ** 2) * dt, label=rec.controller)
    axes[0].set(xlabel="time [min]", ylabel="IAE [m3]", title="IAE growth, operating phase (Fig. 5)")
    axes[1].set(xlabel="time [min]", ylabel="ISE [m6/s]", title="ISE growth, operating phase (Fig. 6)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend()
    return _save(fig, out / "fig_iae_ise.png")


def _fig_profiles(records, out: Path) -> str:
    rec = records[-1]
    fig, ax = plt.subplots(figsize=(9, 4))
    for t, x, p in rec.profiles:
        ax.plot(x, p, label=f"t = {t / 60:.0f} min")
    if not rec.profiles:
        ax.text(0.5, 0.5, "no pressure profile in this record", transform=ax.transAxes, ha="center", color="r")
    lim = rec.plant.limits
    ax.axhline(lim.pressure_max_bar, color="r", ls=":", label="P_max")
    ax.axhline(lim.line_pressure_min_bar, color="b", ls=":", label="P_min (operation)")
    ax.set(xlabel="x [km]", ylabel="pressure [bar abs]", title=f"Pressure profile, {rec.controller} (Fig. 7)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, out / "fig_profiles.png")


def _fig_disturbance(records, out: Path) -> str | None:
    have = [r for r in records if np.isfinite(r.column("disturbance_estimate_m3_s")).any()]
    if not have:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for rec in have:
        axes[0].plot(_minutes(rec), rec.column("disturbance_estimate_m3_s") * 1e3, label=rec.controller)
        axes[1].plot(_minutes(rec), rec.column("a_hat"), label=rec.controller)
    axes[0].set(xlabel="time [min]", ylabel="d_hat [l/s]", title="Disturbance estimate (Fig. 8)")
    axes[1].set(xlabel="time [min]", ylabel="a_hat [-]", title="Identified dynamics parameter (Fig. 11)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend()
    return _save(fig, out / "fig_estimates.png")


def _fig_error(records, out: Path) -> str:
    fig, ax = plt.subplots(figsize=(9, 4))
    for rec in records:
        t = rec.column("t_s")
        op = t >= rec.scenario.operation_start_s
        e = (rec.column("flow_true_m3_s") - rec.column("setpoint_m3_s")) * 1e3
        ax.plot(t[op] / 60, e[op], lw=1, label=rec.controller)
    sp = records[0].column("setpoint_m3_s")
    band = BAND * float(np.median(sp)) * 1e3
    ax.axhline(band, color="r", ls="--", lw=0.8)
    ax.axhline(-band, color="r", ls="--", lw=0.8, label="+-2 %")
    ax.set(xlabel="time [min]", ylabel="error [l/s]", title="Flow error in the +-2 % band (Fig. 9)")
    ax.legend()
    ax.grid(alpha=0.3)
    return _save(fig, out / "fig_error.png")


def _fig_min_pressure(records, out: Path) -> str:
    fig, ax = plt.subplots(figsize=(9, 4))
    for rec in records:
        ax.plot(_minutes(rec), rec.column("min_line_bar"), lw=1, label=rec.controller)
    ax.axhline(records[0].plant.limits.line_pressure_min_bar, color="r", ls="--", lw=0.8, label="P_min")
    ax.set(xlabel="time [min]", ylabel="pressure [bar abs]", title="Lowest line pressure where P_min applies (Fig. 10)")
    ax.legend()
    ax.grid(alpha=0.3)
    return _save(fig, out / "fig_min_pressure.png")


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return "-" if math.isnan(v) else f"{v:.4g}"
    if isinstance(v, dict):
        return ", ".join(f"{k} {_fmt(x)}" for k, x in v.items())
    return html.escape(str(v))


def _table(doc: dict) -> str:
    ctrls = list(doc["controllers"])
    keys: list[str] = []
    for c in ctrls:
        keys += [k for k in doc["controllers"][c] if k not in keys]
    head = "".join(f"<th>{html.escape(c)}</th>" for c in ctrls)
    rows = "".join(
        f"<tr><td>{html.escape(k)}</td><td class=unit>{html.escape(_unit(k))}</td>"
        + "".join(f"<td>{_fmt(doc['controllers'][c].get(k))}</td>" for c in ctrls) + "</tr>"
        for k in keys
    )
    return f"<table id=metrics><tr><th>metric</th><th>unit</th>{head}</tr>{rows}</table>"


def _timeline_table(timeline: list[dict]) -> str:
    if not timeline:
        return "<p id=timeline>No events: no mode change, operator action, alarm or fault in this run.</p>"
    rows = []
    for i, ev in enumerate(timeline[:MAX_TIMELINE_ROWS], start=1):
        colour, label = TIMELINE_STYLE.get(ev["kind"], ("black", ev["kind"]))
        t = ev["t_s"]
        when = f"{t / 60:.1f}" if isinstance(t, float) and math.isfinite(t) else "-"
        rows.append(f"<tr><td>{i}</td><td>{when}</td><td style=\"color:{colour.removeprefix('tab:')}\">"
                    f"{html.escape(label)}</td><td>{html.escape(str(ev.get('source', '')))}</td>"
                    f"<td class=text>{html.escape(str(ev.get('text', '')))}</td></tr>")
    more = len(timeline) - MAX_TIMELINE_ROWS
    note = f"<p>... and {more} more events (the historian and the plant's event log have all of them).</p>" if more > 0 else ""
    return ("<table id=timeline><tr><th>#</th><th>t [min]</th><th>what</th><th>source</th><th>event</th></tr>"
            + "".join(rows) + "</table>" + note)


CAPTIONS = {
    "fig_flow.png": "Fig. 2. True flow at the meter against the setpoint and its +-2 % band. The triangles at the top "
                    "mark the run's events (numbered as in the timeline table): mode changes, operator actions, "
                    "alarms, faults and the station PLCs' events.",
    "fig_station_pressures.png": "Fig. 3-4. Discharge and suction pressure of both stations (absolute).",
    "fig_iae_ise.png": "Fig. 5-6. Growth of the integral of the absolute and of the squared flow error over the "
                       "operating phase (the metrics' IAE and ISE).",
    "fig_profiles.png": "Fig. 7. Pressure along the line at five moments of the run, with P_max and the operating "
                        "P_min; each station's suction is drawn just before its discharge.",
    "fig_estimates.png": "Fig. 8, 11. The adaptive controller's disturbance estimate and its identified dynamics "
                         "parameter a_hat.",
    "fig_error.png": "Fig. 9. Flow error over the operating phase against the +-2 % band.",
    "fig_min_pressure.png": "Fig. 10. Lowest line pressure on the nodes where P_min applies, against P_min.",
}


def write_report(records, doc: dict, out: Path) -> Path:
    timeline = run_timeline(records[-1])
    figs = [
        _fig_flow(records, out, timeline),
        _fig_pressures(records, out),
        _fig_integrals(records, out),
        _fig_profiles(records, out),
        _fig_disturbance(records, out),
        _fig_error(records, out),
        _fig_min_pressure(records, out),
    ]
    imgs = "\n".join(
        f'<figure><img src="{f}" alt="{html.escape(CAPTIONS.get(f, f))}">'
        f"<figcaption>{html.escape(CAPTIONS.get(f, f))}</figcaption></figure>"
        for f in figs if f
    )
    sc = records[0].scenario
    title, how = run_title(records)
    whose = f", of the {records[-1].controller} run" if len(records) > 1 else ""
    info = records[0].run_info or {}
    extra = ""
    if info.get("kind") == "hil":
        extra = (f" Station watchdog events: {info.get('watchdog_events', 0)}; controller cycles "
                 f"{info.get('cycles', '-')}, of which {info.get('unmatched_cycles', 0)} without a matching plant "
                 "state (not in the record).")
    page = f"""<!doctype html>
<html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>body{{font-family:sans-serif;max-width:1150px;margin:auto}}table{{border-collapse:collapse}}
td,th{{border:1px solid #bbb;padding:3px 8px;text-align:right}}td:first-child{{text-align:left}}
td.unit,td.text{{text-align:left}}img{{max-width:100%}}figure{{margin:1em 0}}
figcaption{{font-size:90%;color:#333}}</style>
</head><body>
<h1>{html.escape(title)}</h1>
<p>{html.escape(sc.description)}</p>
<p id=run>{html.escape(how)}. Plant model: {html.escape(doc['plant_model'])}; cycle {doc['dt_s']} s;
{sc.cycles} cycles planned, {len(records[0].rows)} recorded; wall time {doc['wall_s']:.2f} s.{html.escape(extra)}</p>
<h2>Metrics</h2>
{_table(doc)}
<p>Definitions: docs/metrics.md. Error integrals use the true flow over the operating phase; pressure figures cover the whole run.</p>
<h2>Timeline</h2>
<p>Mode changes, operator actions, alarms, faults and the station PLCs' events, in time order
(the triangles in Fig. 2){html.escape(whose)}.</p>
{_timeline_table(timeline)}
<h2>Figures</h2>
{imgs}
</body></html>
"""
    path = out / "report.html"
    path.write_text(page)
    return path
