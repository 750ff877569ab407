"""The fast cycle's parts against their specifications: the condensed QP against the builders' composition,
the persistent DAQP workspace against a fresh solve, the fast row selection against its definition."""

import math

import numpy as np
import pytest

from controller.base import ProcessValues
from controller.mpc.adaptive import AdaptiveMpc
from controller.mpc.design_model import PressureMap, linearise_exact
from controller.mpc.mpc import StationMpc
from controller.mpc.qp import QpData, QpSolver, RiseLinearisation, solve_qp
from controller.mpc.settings import AdaptiveMpcSettings, MpcSettings
from oilline.hydraulics.steady import steady_point_for_flow
from plant_sim.model import LumpedPlant

DT = 2.0


def _assert_same_qp(fast: QpData, ref: QpData) -> None:
    assert fast.slack_names == ref.slack_names
    assert fast.G.shape == ref.G.shape and fast.P.shape == ref.P.shape
    for name in ("P", "q", "G", "h", "lb", "ub"):
        a, b = getattr(fast, name), getattr(ref, name)
        scale = max(float(np.max(np.abs(b[np.isfinite(b)]), initial=0.0)), 1.0)
        assert np.array_equal(np.isfinite(a), np.isfinite(b)), name
        fin = np.isfinite(b)
        assert float(np.max(np.abs(a[fin] - b[fin]), initial=0.0)) <= 1e-12 * scale, name
    np.testing.assert_allclose(fast.prediction.q_free, ref.prediction.q_free, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(fast.prediction.Phi, ref.prediction.Phi, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("horizons,split", [((10, 3), 1e-3), ((1, 1), 1e-3), ((24, 6), 0.0), ((5, 5), 0.05)])
def test_condensed_qp_equals_the_builders_composition(line, horizons, split):
    """Random points, estimates, biases and targets, at the edges of the speed range too: the same QP, row for
    row, whatever the horizons and with or without the split term."""
    hp, hu = horizons
    s = MpcSettings(prediction_horizon=hp, control_horizon=hu, split_weight=split)
    pmap = PressureMap(line, s.pressure_margin_bar, s.suction_margin_bar)
    mpc = StationMpc(pmap, s, (0.5, 0.5), (1.1, 1.1), 0.02, 0.8, 1e-5)
    rng = np.random.default_rng(7)
    rows_seen = set()
    for k in range(60):
        q = float(rng.uniform(0.3, 0.75))
        st = steady_point_for_flow(line, q, 4e-6)
        steady = k % 3 != 0
        model = linearise_exact(line, q, st.speeds, 4e-6, DT, steady=steady)
        if k % 4 == 1:
            model = model.with_a(float(rng.uniform(0.5, 0.95)))
        now = np.clip(np.asarray(st.speeds) + rng.normal(0, 0.05, 2), 0.45, 1.12)
        applied = np.clip(now + rng.normal(0, 0.01, 2), 0.45, 1.12)
        lin = RiseLinearisation.at(line, now, q + float(rng.normal(0, 0.01)))
        bias = {} if k % 2 else {"nps1_discharge": float(rng.normal(0, 0.5)), "nps2_suction": float(rng.normal(0, 0.5))}
        args = (model, float(rng.normal(0, 0.02)), float(rng.normal(0, 0.002)), q + float(rng.normal(0, 0.01)),
                tuple(now), tuple(applied), float(rng.normal(0, 0.03)), tuple(np.asarray(st.speeds) + 0.01), lin, bias)
        fast, ref = mpc.build(*args), mpc.reference_build(*args)
        _assert_same_qp(fast, ref)
        rows_seen.add(tuple(fast.slack_names))
    assert len(rows_seen) >= 3  # several row sets, so the per-set structure was built and reused


def _brute_force_rows(pmap: PressureMap, r1: float, r2: float, spread) -> list[str]:
    """select's definition: every station row by its reach, every node at the centre and all eight corners."""
    sp = np.broadcast_to(np.asarray(spread, dtype=float), (2,))
    out = [r.name for r in pmap.station_rows
           if r.value_bar(r1, r2) - r.lower_bar <= abs(r.coef[0]) * sp[0] + abs(r.coef[1]) * sp[1]
           or r.upper_bar - r.value_bar(r1, r2) <= abs(r.coef[0]) * sp[0] + abs(r.coef[1]) * sp[1]]
    d1 = np.array([0.0, -1.0, 1.0, 0.0, 0.0, -1.0, -1.0, 1.0, 1.0]) * sp[0]
    d2 = np.array([0.0, 0.0, 0.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0]) * sp[1]
    nodes = pmap.node_rows
    c = np.array([r.const_bar for r in nodes])
    a = np.array([r.coef[0] for r in nodes])
    b = np.array([r.coef[1] for r in nodes])
    v = c[:, None] + a[:, None] * (r1 + d1[None, :]) + b[:, None] * (r2 + d2[None, :])
    reach = np.abs(a) * sp[0] + np.abs(b) * sp[1]
    chosen: set[int] = set()
    lower = np.array([r.lower_bar for r in nodes])
    upper = np.array([r.upper_bar for r in nodes])
    for lim, margin in ((lower, v - lower[:, None]), (upper, upper[:, None] - v)):
        if not np.isfinite(lim).any():
            continue
        can_bind = margin.min(axis=1) <= reach
        if can_bind.any():
            chosen.update(int(i) for i in np.argmin(np.where(can_bind[:, None], margin, np.inf), axis=0))
    return out + [nodes[i].name for i in sorted(chosen)]


def test_fast_row_selection_chooses_what_the_definition_chooses(line):
    pmap = PressureMap(line, 0.3, 0.5)
    rng = np.random.default_rng(3)
    with_nodes = 0
    for i in range(3000):
        r1, r2 = float(rng.uniform(0.0, 80.0)), float(rng.uniform(0.0, 80.0))
        # Scalars, pairs and one-element arrays; now and then a spread below zero (no caller makes one, but
        # the choice must still be the definition's).
        spread = (rng.uniform(0.1, 30.0, size=2) if i % 3 == 0 else float(rng.uniform(0.1, 30.0)) if i % 3 == 1
                  else rng.uniform(0.1, 30.0, size=1))
        if i % 10 == 0:
            spread = -np.atleast_1d(spread)
        fast = [r.name for r in pmap.select((r1, r2), spread)]
        assert fast == _brute_force_rows(pmap, r1, r2, spread), (r1, r2, spread)
        with_nodes += any(n.startswith("line_") for n in fast)
    assert with_nodes > 500  # the node part was exercised, not only the station rows


def _closed_loop_qps(cycles: int, seed: int = 2) -> list[QpData]:
    """The QPs of a closed-loop run with a setpoint step and a viscosity jump (the lumped plant)."""
    from oilline.config import PlantConfig
    from oilline.hydraulics.line import Line

    cfg = PlantConfig()
    line = Line.from_config(cfg)
    st = steady_point_for_flow(line, 0.55, 4e-6)
    plant = LumpedPlant(cfg, flow_m3_s=0.55, speeds=st.speeds)
    ctl = AdaptiveMpc(cfg, AdaptiveMpcSettings(), DT)
    rng = np.random.default_rng(seed)
    applied, out, qps = st.speeds, plant.outputs, []
    for k in range(cycles):
        if k == cycles // 2:
            plant.set_viscosity(5.5e-6)
        pv = ProcessValues(t_s=DT * k, flow_m3_s=out.flow_m3_s + 0.005 * rng.standard_normal(), speeds=out.speeds,
                           suction_bar=out.suction_bar, discharge_bar=out.discharge_bar,
                           route_pressure_bar=out.route_pressure_bar)
        o = ctl.step(pv, 0.55 if k < 40 else 0.62, applied)
        if ctl.mpc.last_data is not None and ctl.last_solution is not None:
            qps.append(ctl.mpc.last_data)
        applied = o.speeds
        out = plant.step(applied, DT)
    return qps


def test_persistent_daqp_solves_what_a_fresh_solve_does():
    """One workspace over a run (set up again only when the row set changes shape), warm-started each cycle:
    the same optimum as Clarabel from scratch, within the interior-point solver's tolerance."""
    qps = _closed_loop_qps(120)
    solver = QpSolver("daqp", 1e-5)
    worst = 0.0
    for data in qps:
        warm = solver.solve(data)
        cold = solve_qp(data, "clarabel", 1e-5)
        assert warm.ok and cold.ok
        worst = max(worst, float(np.max(np.abs(warm.x[: data.n_moves] - cold.x[: data.n_moves]))))
        assert warm.cost == pytest.approx(cold.cost, rel=1e-5, abs=1e-9)
    shapes = {(d.q.size, d.G.shape[0]) for d in qps}
    changes = sum(1 for a, b in zip(qps, qps[1:], strict=False) if (a.q.size, a.G.shape[0]) != (b.q.size, b.G.shape[0]))
    assert worst < 1e-5
    assert solver.setups == changes + 1  # never more set-ups than shape changes: the workspace was reused
    assert len(qps) > 10 * len(shapes)


def test_a_failed_daqp_solve_is_reported_and_the_next_one_starts_cold():
    qps = _closed_loop_qps(30)
    data = qps[-1]
    solver = QpSolver("daqp", 1e-5)
    assert solver.solve(data).ok
    # Contradictory bounds: x0 <= -1 and x0 >= 1.
    lb, ub = data.lb.copy(), data.ub.copy()
    lb[0], ub[0] = 1.0, -1.0
    bad = QpData(data.P, data.q, data.G, data.h, lb, ub, data.n_moves, list(data.slack_names))
    res = solver.solve(bad)
    assert not res.ok and res.x is None and res.status.startswith("failed")
    setups = solver.setups
    again = solver.solve(data)
    assert again.ok and solver.setups == setups + 1
    nan = QpData(data.P, np.full_like(data.q, math.nan), data.G, data.h, data.lb, data.ub, data.n_moves,
                 list(data.slack_names))
    res = solver.solve(nan)
    assert not res.ok and res.x is None


def test_warm_daqp_solves_what_a_cold_one_does():
    """The warm start changes where the active set search begins, never where it ends."""
    qps = _closed_loop_qps(80)
    warm = QpSolver("daqp", 1e-5)
    for data in qps:
        a, b = warm.solve(data), QpSolver("daqp", 1e-5).solve(data)
        assert a.ok and b.ok
        np.testing.assert_allclose(a.x, b.x, rtol=0.0, atol=1e-9)


def test_daqp_solves_the_target_qp_as_clarabel_does(line):
    """The steady target's QP (the shortcut off) with the kept DAQP workspace, over a sweep of setpoints."""
    from controller.mpc.target import steady_target

    s = MpcSettings()
    pmap = PressureMap(line, s.pressure_margin_bar, s.suction_margin_bar)
    daqp_qp, clarabel_qp = QpSolver("daqp", 1e-6), QpSolver("clarabel", 1e-6)
    kw = dict(split_weight=1.0, flow_penalty=1e4, slack_penalty=1e5, slack_quadratic=1e-2, shortcut=False)
    for setpoint in np.linspace(0.40, 0.76, 13):  # the last ones beyond the line's range: limits active
        sp = steady_point_for_flow(line, 0.55, 4e-6)
        m = linearise_exact(line, 0.55, sp.speeds, 4e-6, DT)
        lin = RiseLinearisation.at(line, sp.speeds, 0.55)
        a = steady_target(m, -5e-4, float(setpoint), sp.speeds, lin, pmap, (0.5, 0.5), (1.1, 1.1), {}, qp=daqp_qp, **kw)
        b = steady_target(m, -5e-4, float(setpoint), sp.speeds, lin, pmap, (0.5, 0.5), (1.1, 1.1), {},
                          qp=clarabel_qp, **kw)
        assert a.ok and b.ok and a.status == b.status == "solved"
        np.testing.assert_allclose(a.speeds, b.speeds, atol=1e-5)
        assert a.flow_m3_s == pytest.approx(b.flow_m3_s, abs=1e-6)


def test_daqp_takes_read_only_arrays_and_problems_without_rows():
    solver = QpSolver("daqp", 1e-8)
    P = np.diag([2.0, 4.0])
    P.flags.writeable = False
    q = np.array([-2.0, -4.0])
    box = QpData(P, q, np.zeros((0, 2)), np.zeros(0), np.array([-1.0, -1.0]), np.array([0.5, 2.0]), 2)
    for _ in range(3):  # set up afresh each time: DAQP cannot update a problem with no rows in place
        res = solver.solve(box)
        assert res.ok
        np.testing.assert_allclose(res.x, [0.5, 1.0], atol=1e-9)


def test_the_solution_check_is_not_blinded_by_one_nan_limit():
    """A NaN (or a -inf) right-hand side leaves its own row unchecked, never the others."""
    from controller.mpc.qp import check_solution

    G = np.array([[1.0, 0.0], [0.0, 1.0]])
    x = np.array([0.0, 5.0])
    for bad in (math.nan, -math.inf):
        data = QpData(np.eye(2), np.zeros(2), G, np.array([bad, 0.0]), np.full(2, -10.0), np.full(2, 10.0), 2)
        assert check_solution(data, x, 1e-6) is not None  # row 2 is broken by 5
    data = QpData(np.eye(2), np.zeros(2), G, np.zeros(2), np.array([math.nan, -10.0]), np.array([10.0, 1.0]), 2)
    assert check_solution(data, x, 1e-6) == "bounds"  # x2 = 5 above its bound 1, whatever x1's NaN bound
