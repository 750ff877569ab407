"""The MPC on lines of 1, 3 and 5 stations: its pressure map against the line's own profile, and its closed loop.

The pressure map is the MPC's model of every limited pressure, affine in the stations' rises; the profile
(oilline.hydraulics.line.pressure_profile) integrates the same line from the tank farm back, with friction
and the column's acceleration. They must agree at any state, steady or not, because in the rigid column
friction and inertia are spread along the line and cancel out of the map.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_steady_n_stations import LINES

from controller.mpc.design_model import PressureMap
from oilline.hydraulics.line import BAR, flow_derivative_m3_s2, pressure_profile
from oilline.hydraulics.steady import feasible_flow_range, steady_point_for_flow


@pytest.mark.parametrize("stations", [1, 2, 3, 5])
def test_the_pressure_map_is_the_profile_at_any_state(stations):
    line = LINES[stations]()
    pmap = PressureMap(line)
    names = [s.name.lower() for s in line.pipeline.stations]
    n_rows = 1 + 2 * (stations - 1) + stations
    assert len(pmap.station_rows) == n_rows
    assert all(len(r.coef) == stations for r in (*pmap.station_rows, *pmap.node_rows))
    lo, hi = feasible_flow_range(line, 4e-6)
    rng = np.random.default_rng(stations)
    checked = 0
    for _ in range(40):
        q = float(rng.uniform(lo, hi))
        speeds = np.asarray(steady_point_for_flow(line, q, 4e-6).speeds) + rng.normal(0.0, 0.02, stations)
        profile = pressure_profile(line, q, flow_derivative_m3_s2(line, q, speeds, 4e-6), speeds, 4e-6)
        if profile.floored:
            continue
        rises = np.array(line.station_rises_pa(speeds, q)) / BAR
        for row in pmap.station_rows:
            station, side = row.name.rsplit("_", 1)
            k = names.index(station)
            truth = {"discharge": profile.discharge_bar[k], "suction": profile.suction_bar[k],
                     "dp": profile.discharge_bar[k] - profile.suction_bar[k]}[side]
            assert row.value_bar(*rises) == pytest.approx(truth, abs=1e-9)
        nodes = {round(x, 6): p for x, p in zip(profile.x_km, profile.pressure_bar, strict=True)}
        for row in pmap.node_rows:
            assert row.value_bar(*rises) == pytest.approx(nodes[round(row.x_km, 6)], abs=1e-9)
        checked += 1
    assert checked >= 30
