"""report.html with figures like the study's Fig. 2-10 and the metrics side by side."""

from __future__ import annotations

import html
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["write_report"]

BAND = 0.02


def _save(fig, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


def _minutes(rec) -> np.ndarray:
    return rec.column("t_s") / 60.0


def _fig_flow(records, out: Path) -> str:
    fig, ax = plt.subplots(figsize=(9, 4))
    for rec in records:
        ax.plot(_minutes(rec), rec.column("flow_true_m3_s"), label=f"{rec.controller} (true flow)", lw=1.2)
    sp = records[0].column("setpoint_m3_s")
    t = _minutes(records[0])
    ax.plot(t, sp, "k--", lw=0.8, label="setpoint")
    ax.fill_between(t, sp * (1 - BAND), sp * (1 + BAND), color="0.85", label="+-2 % band")
    ax.set(xlabel="time [min]", ylabel="flow [m3/s]", title="Flow (Fig. 2)")
    ax.legend(loc="lower right")
    ax.grid(alpha=0.3)
    return _save(fig, out / "fig_flow.png")


def _fig_pressures(records, out: Path) -> str:
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, which in zip(axes, ("discharge", "suction"), strict=True):
        for rec in records:
            for st in ("nps1", "nps2"):
                ax.plot(_minutes(rec), rec.column(f"{st}_{which}_bar"), lw=1, label=f"{rec.controller} {st.upper()}")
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
        f"<tr><td>{html.escape(k)}</td>" + "".join(f"<td>{_fmt(doc['controllers'][c].get(k))}</td>" for c in ctrls) + "</tr>"
        for k in keys
    )
    return f"<table><tr><th>metric</th>{head}</tr>{rows}</table>"


def write_report(records, doc: dict, out: Path) -> Path:
    figs = [
        _fig_flow(records, out),
        _fig_pressures(records, out),
        _fig_integrals(records, out),
        _fig_profiles(records, out),
        _fig_disturbance(records, out),
        _fig_error(records, out),
        _fig_min_pressure(records, out),
    ]
    imgs = "\n".join(f'<p><img src="{f}" alt="{f}"></p>' for f in figs if f)
    sc = records[0].scenario
    page = f"""<!doctype html>
<html><head><meta charset="utf-8"><title>oilpipe study: {html.escape(sc.name)}</title>
<style>body{{font-family:sans-serif;max-width:1150px;margin:auto}}table{{border-collapse:collapse}}
td,th{{border:1px solid #bbb;padding:3px 8px;text-align:right}}td:first-child{{text-align:left}}img{{max-width:100%}}</style>
</head><body>
<h1>Scenario {html.escape(sc.name)}</h1>
<p>{html.escape(sc.description)}</p>
<p>Plant model: {html.escape(doc['plant_model'])}; cycle {doc['dt_s']} s; {sc.cycles} cycles;
wall time {doc['wall_s']:.2f} s.</p>
<h2>Metrics</h2>
{_table(doc)}
<p>Definitions: docs/metrics.md. Error integrals use the true flow over the operating phase; pressure figures cover the whole run.</p>
<h2>Figures</h2>
{imgs}
</body></html>
"""
    path = out / "report.html"
    path.write_text(page)
    return path
