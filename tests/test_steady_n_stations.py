"""Steady states and the load split of lines with 1, 2, 3 and 5 stations, against independent numbers.

The rows of the feasible set are checked against the pressure profile itself (a split is in the set
exactly when its profile meets every limit), the friction and the balance against a Colebrook solution
written here from scratch, and each split rule against a brute-force search over the set.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from oilline.config import (
    ConfigError,
    PipelineConfig,
    PlantConfig,
    PumpCurve,
    Station,
    line_config_path,
    load_plant_config,
)
from oilline.hydraulics.line import BAR, Line, pressure_profile
from oilline.hydraulics.split import (
    choose_split,
    largest_margin_pa,
    rise_set,
    split_power_w,
    station_power_w,
)
from oilline.hydraulics.steady import feasible_flow_range, steady_flow, steady_point_for_flow

G = 9.81
NU = 4e-6
RULES = ("centre", "upstream", "downstream", "energy")


def _colebrook_gradient(q, nu, d, eps, rho):
    """Friction gradient [Pa/m] of turbulent flow by the Colebrook-White equation, fixed-point on 1/sqrt(lambda)."""
    v = q / (math.pi * d * d / 4.0)
    re = v * d / nu
    x = 8.0  # 1/sqrt(lambda)
    for _ in range(200):
        x = -2.0 * math.log10(eps / d / 3.7 + 2.51 * x / re)
    lam = 1.0 / (x * x)
    return lam * rho * v * v / (2.0 * d)


def _config(stations, length_km, profile, **limits) -> PlantConfig:
    pipe = PipelineConfig(
        length_km=length_km, stations=tuple(stations), elevation_profile=profile,
        flow_meter_position_km=length_km, route_points_km=(),
    )
    lim = {"line_pressure_min_to_km": length_km - 10.0, **limits}
    return PlantConfig(pipeline=pipe, limits=lim)


def _line_one() -> Line:
    st = [Station(name="HEAD", position_km=0.0, speed_min=0.4, speed_max=1.2, pump=PumpCurve(a0_m=700.0, a1_s2_m5=120.0))]
    return Line.from_config(_config(st, 120.0, ((0.0, 0.0), (120.0, 30.0)), station_dp_max_mpa=6.0, pressure_max_bar=64.0))


def _line_three() -> Line:
    st = [
        Station(name=f"PS{k + 1}", position_km=100.0 * k, suction_pressure_min_bar=None if k == 0 else 4.0,
                speed_min=0.5, speed_max=1.1)
        for k in range(3)
    ]
    return Line.from_config(_config(st, 300.0, ((0.0, 0.0), (300.0, 0.0))))


def _line_five() -> Line:
    """The shipped longer line (config/lines/trunk-520.toml): two pumps in series per station, a surveyed crest."""
    return Line.from_config(load_plant_config(line_config_path("trunk-520")))


LINES = {1: _line_one, 2: lambda: Line.from_config(PlantConfig()), 3: _line_three, 5: _line_five}


def _profile_meets_limits(line: Line, flow: float, rises, margin_bar: float) -> bool:
    """Every limit checked on the profile of a split, independently of the rows."""
    p, lim = line.pipeline, line.limits
    rho_g = p.density_kg_m3 * G
    speeds = []
    for st, r in zip(p.stations, rises, strict=True):
        head = r / rho_g
        n = math.sqrt(max(head + st.pump.a1_s2_m5 * flow * flow, 0.0) / st.pump.a0_m)
        if not st.speed_min - 1e-12 <= n <= st.speed_max + 1e-12 or r > lim.station_dp_max_mpa * 1e6 + 1e-6:
            return False
        speeds.append(n)
    prof = pressure_profile(line, flow, 0.0, tuple(speeds), NU)
    if prof.floored:
        return False
    if prof.max_bar > lim.pressure_max_bar + 1e-9 or prof.min_line_bar < lim.line_pressure_min_bar - 1e-9:
        return False
    return all(
        st.suction_pressure_min_bar is None or s >= st.suction_pressure_min_bar + margin_bar - 1e-9
        for st, s in zip(p.stations[1:], prof.suction_bar[1:], strict=True)
    )


def _random_splits(line, rs, rng, count):
    """Splits with the right total: half spread over the stations' speed ranges, half near the centre (where the
    set is, when it is small against the box of speed ranges)."""
    lo = -rs.rhs[[i for i, n in enumerate(rs.names) if n.endswith("speed min")]]
    hi = rs.rhs[[i for i, n in enumerate(rs.names) if n.endswith("speed max")]]
    centre = np.asarray(choose_split(line, rs, "centre").rises_pa)
    out = []
    for i in range(count):
        if i % 2:
            r = centre + rng.normal(size=len(centre)) * rng.uniform(0.0, 8.0) * BAR
        else:
            r = rng.uniform(lo, hi)
        r[-1] = rs.total_pa - r[:-1].sum()
        out.append(r)
    return out


def test_friction_and_the_balance_against_an_independent_colebrook_solution():
    line = _line_three()
    p = line.pipeline
    for q in (0.5, 0.8, 1.1):
        mine = line.friction_gradient_pa_m(q, NU)
        assert mine == pytest.approx(_colebrook_gradient(q, NU, p.diameter_m, p.roughness_m, p.density_kg_m3), rel=1e-8)
    # Three equal stations at n = 0.8 on a flat line: 3 rho g (a0 n^2 - a1 Q^2) = grad(Q) L + (P_tank - P_in).
    rho_g = p.density_kg_m3 * G
    a0, a1 = p.stations[0].pump.a0_m, p.stations[0].pump.a1_s2_m5

    def balance(q):
        grad = _colebrook_gradient(q, NU, p.diameter_m, p.roughness_m, p.density_kg_m3)
        return 3 * rho_g * (a0 * 0.64 - a1 * q * q) - grad * p.length_m - (p.tank_pressure_bar - p.inlet_pressure_bar) * BAR

    lo, hi = 0.1, 3.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if balance(mid) > 0 else (lo, mid)
    assert steady_flow(line, (0.8, 0.8, 0.8), NU) == pytest.approx(lo, rel=1e-8)


def test_a_one_station_line_is_the_whole_balance():
    line = _line_one()
    p = line.pipeline
    st = p.stations[0]
    q = 0.7
    grad = _colebrook_gradient(q, NU, p.diameter_m, p.roughness_m, p.density_kg_m3)
    total = grad * p.length_m + (p.tank_pressure_bar - p.inlet_pressure_bar) * BAR + p.density_kg_m3 * G * 30.0
    speed = math.sqrt((total / (p.density_kg_m3 * G) + st.pump.a1_s2_m5 * q * q) / st.pump.a0_m)
    for rule in RULES:
        sp = steady_point_for_flow(line, q, NU, rule)
        assert sp.rises_bar[0] == pytest.approx(total / BAR, rel=1e-8)
        assert sp.speeds[0] == pytest.approx(speed, rel=1e-8)
        assert sp.feasible
    assert steady_flow(line, sp.speeds, NU) == pytest.approx(q, rel=1e-8)
    lo, hi = feasible_flow_range(line, NU)
    assert lo < q < hi


@pytest.mark.parametrize("stations", [1, 2, 3, 5])
def test_the_rows_are_the_profile_limits(stations):
    """A split satisfies the rows exactly when its pressure profile meets every limit (2000 random splits)."""
    line = LINES[stations]()
    rng = np.random.default_rng(stations)
    lo, hi = feasible_flow_range(line, NU, suction_margin_bar=0.5)
    agree = feasible = 0
    for flow in np.linspace(lo, hi, 5):
        rs = rise_set(line, float(flow), NU, suction_margin_bar=0.5)
        splits = [np.array([rs.total_pa])] if stations == 1 else _random_splits(line, rs, rng, 400)
        for r in splits:
            by_rows = bool(np.all(rs.slack_pa(r) >= -1e-6))
            by_profile = _profile_meets_limits(line, float(flow), r, 0.5)
            agree += by_rows == by_profile
            feasible += by_rows
    total = 5 if stations == 1 else 2000
    assert agree == total
    assert feasible > 0


@pytest.mark.parametrize("stations", [2, 3, 5])
def test_every_rule_gives_a_feasible_split_and_the_centre_the_largest_margin(stations):
    line = LINES[stations]()
    rng = np.random.default_rng(10 + stations)
    lo, hi = feasible_flow_range(line, NU, suction_margin_bar=0.5)
    for flow in np.linspace(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo), 3):
        rs = rise_set(line, float(flow), NU, suction_margin_bar=0.5)
        moves = np.any(rs.reduced()[0] != 0.0, axis=1)
        for rule in RULES:
            split = choose_split(line, rs, rule)
            assert split.feasible
            assert np.all(rs.slack_pa(split.rises_pa) >= -1e-3), rule
            assert sum(split.rises_pa) == pytest.approx(rs.total_pa, rel=1e-12)
            assert _profile_meets_limits(line, float(flow), split.rises_pa, 0.5)
        centre = choose_split(line, rs, "centre")
        assert rs.slack_pa(centre.rises_pa)[moves].min() == pytest.approx(centre.margin_pa, rel=1e-6, abs=1.0)
        best_random = max(rs.slack_pa(r)[moves].min() for r in _random_splits(line, rs, rng, 3000))
        assert centre.margin_pa >= best_random - 1.0
        assert largest_margin_pa(rs) == pytest.approx(centre.margin_pa, abs=1e-6)


@pytest.mark.parametrize("stations", [2, 3, 5])
def test_the_energy_split_uses_the_least_power(stations):
    """No rule and no feasible random split draws less power than the energy-optimal split."""
    line = LINES[stations]()
    rng = np.random.default_rng(20 + stations)
    lo, hi = feasible_flow_range(line, NU, suction_margin_bar=0.5)
    saved = []
    for flow in np.linspace(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo), 3):
        rs = rise_set(line, float(flow), NU, suction_margin_bar=0.5)
        best = split_power_w(line, choose_split(line, rs, "energy").rises_pa, float(flow))
        for rule in ("centre", "upstream", "downstream"):
            assert best <= split_power_w(line, choose_split(line, rs, rule).rises_pa, float(flow)) * (1 + 1e-9)
        feasible = [r for r in _random_splits(line, rs, rng, 4000) if np.all(rs.slack_pa(r) >= 0.0)]
        assert feasible
        assert best <= min(split_power_w(line, r, float(flow)) for r in feasible) * (1 + 1e-6)
        saved.append(split_power_w(line, choose_split(line, rs, "centre").rises_pa, float(flow)) - best)
    assert max(saved) > 0.0


def test_station_power_is_hydraulic_power_over_the_efficiencies():
    st = Station(name="A", position_km=0.0)
    rho = 870.0
    q, rise = 0.8, 30e5
    n = math.sqrt((rise / (rho * G) + st.pump.a1_s2_m5 * q * q) / st.pump.a0_m)
    x = q / n / st.pump.best_efficiency_flow_m3_s
    eta = st.pump.best_efficiency * x * (2 - x) * st.drive_efficiency
    assert station_power_w(st, rise, q, rho) == pytest.approx(q * rise / eta, rel=1e-12)
    assert station_power_w(st, 0.0, q, rho) == 0.0
    # At the best point the pump's efficiency is the best one, and it falls on both sides.
    assert st.pump.efficiency(1.0, 1.0) == pytest.approx(0.87)
    assert st.pump.efficiency(1.0, 0.7) < 0.87 and st.pump.efficiency(1.0, 1.3) < 0.87
    assert st.pump.efficiency(0.5, 0.5) == pytest.approx(0.87)
    assert st.pump.efficiency(1.0, 5.0) == st.pump.efficiency_min


@pytest.mark.parametrize("stations", [3, 5])
def test_the_feasible_flow_range_is_where_the_set_opens(stations):
    line = LINES[stations]()
    lo, hi = feasible_flow_range(line, NU, suction_margin_bar=0.5)
    assert lo < hi
    for q, inside in ((lo + 1e-4, True), (hi - 1e-4, True), (lo - 1e-3, False), (hi + 1e-3, False)):
        margin = largest_margin_pa(rise_set(line, q, NU, suction_margin_bar=0.5))
        assert (margin >= 0.0) == inside, (q, margin)
    # A steady point inside the range holds its flow.
    q = 0.5 * (lo + hi)
    sp = steady_point_for_flow(line, q, NU, "energy")
    assert sp.feasible
    assert steady_flow(line, sp.speeds, NU) == pytest.approx(q, rel=1e-6)
    assert sp.specific_energy_kwh_m3 == pytest.approx(sum(sp.power_kw) / (q * 3600.0))


def test_pumps_in_series_add_their_heads():
    unit = PumpCurve(a0_m=230.0, a1_s2_m5=60.0, best_efficiency_flow_m3_s=0.9)
    st = Station(name="A", position_km=0.0, pump_unit=unit, pumps_in_series=3)
    assert (st.pump.a0_m, st.pump.a1_s2_m5) == (690.0, 180.0)
    assert st.pump.best_efficiency_flow_m3_s == 0.9
    with pytest.raises(ValueError, match="pumps_in_series needs pump_unit"):
        Station(name="A", position_km=0.0, pumps_in_series=2)
    with pytest.raises(ValueError, match="not both"):
        Station(name="A", position_km=0.0, pump=unit, pump_unit=unit, pumps_in_series=2)


def test_a_surveyed_profile_puts_its_points_on_the_grid(tmp_path):
    line = _line_five()
    assert [s.pump.a0_m for s in line.pipeline.stations] == [500.0] * 5
    for km, m in line.pipeline.elevation_profile:
        i = int(np.argmin(np.abs(line.x_m - km * 1e3)))
        assert line.x_m[i] == pytest.approx(km * 1e3)
        assert line.z_m[i] == pytest.approx(m)
    assert line.pipeline.elevation_m(127.5e3) == pytest.approx(120.0 + (260.0 - 120.0) * 47.5 / 100.0)
    bad = tmp_path / "bad.toml"
    bad.write_text('[pipeline]\nelevation_profile = [[0.0, 10.0], [150.0, 40.0]]\n')
    with pytest.raises(ConfigError, match="elevation_profile.*length_km = 200.0"):
        load_plant_config(bad)
    both = tmp_path / "both.toml"
    both.write_text('[pipeline]\nelevation = []\nelevation_profile = [[0.0, 10.0], [200.0, 40.0]]\n')
    with pytest.raises(ConfigError, match="either elevation"):
        load_plant_config(both)
