"""The project's whole MPC cycle against do-mpc's ``make_step`` (CasADi + IPOPT) on the same problem, alternately.

    .venv/bin/pip install -e '.[bench]'          # do-mpc and CasADi (IPOPT ships inside CasADi's wheel)
    .venv/bin/python bench/bench_dompc.py [--cycles 600] [--solver daqp|clarabel|osqp]

The problem is the lumped design's, at the study's line and operating point:
the flow model dQ(k+1) = a dQ + b_old (n(k-1) - n_lin) + b_new (n(k) - n_lin)
+ c + d with the disturbance d as a state; both stations' speeds as inputs,
0.5..1.1 and |dn| <= the rate limit per cycle; the cost
Q_w (Q - Q_target)^2 + R_w |dn|^2 + the split term over H_p = 10 cycles;
the station rises r_k = rho g (a0 n_k^2 - a1 Q^2) and every pressure row the
project's QP holds at the operating point (discharges, NPS-2 suction, dP,
the line nodes near a limit) as soft constraints with the same exact
penalty. do-mpc states it as it is meant to be used: the rises stay
nonlinear (IPOPT handles them), the moves are free over the whole horizon
(do-mpc has no control horizon), and its discrete model is the project's
design model, rebuilt (outside the timing) whenever the project's frame
moves (start, setpoint, viscosity); the RLS's cycle-by-cycle pole is not
passed on.

Each cycle, in one process and alternately: the project's
``AdaptiveMpc.step`` (Kalman filter, RLS, steady target, QP, ladder, clamp:
the whole cycle), then do-mpc's ``make_step`` from the same state (the
filter's estimate, the speeds applied). The lumped plant moves on with the
project's speeds. Printed: the medians, p99 and the ratio of the medians, and
how far do-mpc's first move is from the project's (the same problem: they
should agree to the rounding of the differences named above). Wall time of
each call, ``time.perf_counter``; the machine is printed with it.
"""

from __future__ import annotations

import platform
import time
import warnings

import numpy as np
from bench_mpc import cli, percentiles  # bench/ is the script's own directory, first on sys.path

from controller.base import ProcessValues
from controller.mpc.adaptive import AdaptiveMpc
from controller.mpc.qp import RiseLinearisation
from controller.mpc.settings import AdaptiveMpcSettings, MpcSettings
from oilline.config import PlantConfig
from oilline.hydraulics.line import Line
from oilline.hydraulics.steady import steady_point_for_flow
from plant_sim.model import LumpedPlant

SETPOINT_M3_S = 0.55


def _dompc_controller(ctl: AdaptiveMpc, line: Line):
    """do-mpc's MPC for the design model and pressure rows ``ctl`` holds now."""
    import casadi as ca
    import do_mpc

    try:
        ca.GlobalOptions.setNumpyMode(-1)  # CasADi >= 3.8 warns once about numpy calls on its values otherwise
    except AttributeError:
        pass

    m, ms = ctl.model, ctl.settings.mpc
    n_lin = np.asarray(m.speeds, dtype=float)
    model = do_mpc.model.Model("discrete")
    dq = model.set_variable("_x", "dq")
    d = model.set_variable("_x", "d")
    u_prev = model.set_variable("_x", "n_prev", shape=(2, 1))
    n = model.set_variable("_u", "n", shape=(2, 1))
    q_target = model.set_variable("_tvp", "dq_target")
    n_target = model.set_variable("_tvp", "n_target", shape=(2, 1))
    b_old, b_new = m.b_old, m.b_new
    model.set_rhs("dq", m.a * dq + ca.dot(ca.DM(b_old), u_prev - n_lin) + ca.dot(ca.DM(b_new), n - n_lin) + m.c + d)
    model.set_rhs("d", d)
    model.set_rhs("n_prev", n)
    model.setup()
    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = ms.prediction_horizon
    mpc.settings.t_step = ctl.cycle_s
    mpc.settings.state_discretization = "discrete"
    mpc.settings.store_full_solution = False
    mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0}
    cost = ms.output_weight * (dq - q_target) ** 2
    # The split term: the rises' distance from the steady target's split, in squared bar (gains at n_lin).
    lin0 = RiseLinearisation.at(line, m.speeds, m.flow_m3_s)
    split = ms.split_weight * sum(float(lin0.gain_bar[k]) ** 2 * (n[k] - n_target[k]) ** 2 for k in range(2))
    mpc.set_objective(lterm=cost + split, mterm=cost)
    mpc.set_rterm(n=ms.move_weight)
    lim = ctl.limits
    mpc.bounds["lower", "_u", "n"] = np.asarray(lim.speed_min)
    mpc.bounds["upper", "_u", "n"] = np.asarray(lim.speed_max)
    rate = lim.rate_per_cycle
    for k in range(2):
        mpc.set_nl_cons(f"move_up_{k}", n[k] - u_prev[k], ub=rate)
        mpc.set_nl_cons(f"move_down_{k}", u_prev[k] - n[k], ub=rate)
    # The pressure rows the project's QP holds at this point, with the rises nonlinear in the speeds and flow.
    p = line.pipeline
    rho_g_bar = line.rho_g / 1e5
    q_abs = m.flow_m3_s + dq
    rises = [rho_g_bar * (st.pump.a0_m * n[k] ** 2 - st.pump.a1_s2_m5 * q_abs**2) for k, st in enumerate(p.stations)]
    lin = RiseLinearisation.at(line, m.speeds, m.flow_m3_s)
    rows, _ = ctl.mpc.select(lin)
    for r in rows:
        value = r.const_bar + sum(c * x for c, x in zip(r.coef, rises, strict=True))
        if np.isfinite(r.upper_bar):
            mpc.set_nl_cons(f"{r.name}_max", value, ub=r.upper_bar, soft_constraint=True,
                            penalty_term_cons=ms.slack_penalty)
        if np.isfinite(r.lower_bar):
            mpc.set_nl_cons(f"{r.name}_min", -value, ub=-r.lower_bar, soft_constraint=True,
                            penalty_term_cons=ms.slack_penalty)
    tvp = mpc.get_tvp_template()
    state = {"dq_target": 0.0, "n_target": n_lin}

    def tvp_fun(_t):
        tvp["_tvp", :, "dq_target"] = state["dq_target"]
        tvp["_tvp", :, "n_target"] = np.asarray(state["n_target"], dtype=float).reshape(2, 1)
        return tvp

    mpc.set_tvp_fun(tvp_fun)
    mpc.setup()
    return mpc, state, len(rows)


def run(cycles: int, solver: str, seed: int = 1) -> dict:
    cfg = PlantConfig()
    line = Line.from_config(cfg)
    st = steady_point_for_flow(line, SETPOINT_M3_S, 4e-6)
    plant = LumpedPlant(cfg, flow_m3_s=SETPOINT_M3_S, speeds=st.speeds)
    ctl = AdaptiveMpc(cfg, AdaptiveMpcSettings(mpc=MpcSettings(solver=solver)), 2.0)
    rng = np.random.default_rng(seed)
    applied, out = st.speeds, plant.outputs
    ours_ms, theirs_ms, move_gap = [], [], []
    dompc = dompc_frame = None
    rebuilds = 0
    for k in range(cycles):
        if k == cycles // 3:
            plant.set_viscosity(5.5e-6)
        setpoint = SETPOINT_M3_S + (0.03 if (k // 150) % 2 else 0.0)  # steps, so the constraints move
        pv = ProcessValues(t_s=2.0 * k, flow_m3_s=out.flow_m3_s + 0.005 * rng.standard_normal(),
                           speeds=out.speeds, suction_bar=out.suction_bar, discharge_bar=out.discharge_bar,
                           route_pressure_bar=out.route_pressure_bar)
        t0 = time.perf_counter()
        o = ctl.step(pv, setpoint, applied)
        t1 = time.perf_counter()
        if ctl.last_solution is not None and ctl.last_solution.ok:
            frame = (ctl.model.flow_m3_s, ctl.model.speeds)
            if dompc is None or frame != dompc_frame:
                # A new linearisation frame (start, setpoint, viscosity): do-mpc gets the new design model,
                # as the project's QP does; its set-up is outside the timing.
                dompc, dompc_frame = _dompc_controller(ctl, line), frame
                rebuilds += 1
                mpc, state, n_rows = dompc
                frame_q = ctl.model.flow_m3_s
                mpc.x0 = np.r_[ctl.kf.x[0], ctl.kf.x[1], applied]
                mpc.set_initial_guess()
            target = ctl.last_target
            state["dq_target"] = (target.flow_m3_s if target is not None else setpoint) - frame_q
            state["n_target"] = target.speeds if target is not None else ctl.model.speeds
            x0 = np.r_[ctl._flow_estimate() - frame_q, ctl.kf.x[1], applied].reshape(-1, 1)
            t2 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                u = mpc.make_step(x0)
            t3 = time.perf_counter()
            ours_ms.append((t1 - t0) * 1e3)
            theirs_ms.append((t3 - t2) * 1e3)
            move_gap.append(float(np.max(np.abs(np.ravel(u) - np.asarray(ctl.last_solution.speeds)))))
        applied = o.speeds
        out = plant.step(applied, 2.0)

    pct = percentiles
    return {
        "machine": f"{platform.processor() or platform.machine()}, python {platform.python_version()}",
        "cycles_compared": len(ours_ms), "solver": solver, "pressure_rows_in_do_mpc": n_rows if dompc else 0,
        "do_mpc_rebuilds": rebuilds,
        "project_whole_cycle_ms": pct(ours_ms), "do_mpc_make_step_ms": pct(theirs_ms),
        "ratio_of_medians": float(np.median(theirs_ms) / np.median(ours_ms)),
        "first_move_difference": {"p50": float(np.median(move_gap)), "max": float(np.max(move_gap))},
    }


def main() -> None:
    cli(run, 600, __doc__)


if __name__ == "__main__":
    main()
