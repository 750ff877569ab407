"""Config and scenario files: study defaults, and errors that name the field, value and range."""

import pytest

from controller.settings import ControllerSettings, load_controller_settings
from oilline.config import ConfigError, PlantConfig, load_plant_config, load_toml_model
from oilline.scenarios import Scenario, builtin_scenarios, load_scenario


def test_shipped_pipeline_file_is_the_study_default():
    assert load_plant_config() == PlantConfig()
    cfg = PlantConfig()
    assert cfg.pipeline.length_km == 200.0 and cfg.pipeline.diameter_m == 0.72
    assert [s.position_km for s in cfg.pipeline.stations] == [0.0, 100.0]
    assert cfg.pipeline.stations[1].suction_pressure_min_bar == 8.0
    assert cfg.pipeline.elevation_m(76e3) == pytest.approx(22.0, abs=0.05)  # highest point (physics-check.md)


def test_shipped_controller_file_loads():
    assert isinstance(load_controller_settings(), ControllerSettings)


def test_out_of_range_value_names_field_value_and_range(tmp_path):
    bad = tmp_path / "p.toml"
    bad.write_text("[pipeline]\ndiameter_m = -3.0\n")
    with pytest.raises(ConfigError) as exc:
        load_toml_model(PlantConfig, bad)
    msg = str(exc.value)
    assert str(bad) in msg and "pipeline.diameter_m" in msg and "-3.0" in msg and "gt 0.01" in msg


def test_misspelt_key_is_an_error(tmp_path):
    bad = tmp_path / "p.toml"
    bad.write_text("[limits]\npressure_maxx_bar = 40\n")
    with pytest.raises(ConfigError, match="limits.pressure_maxx_bar"):
        load_plant_config(bad)


def test_inconsistent_values_are_refused(tmp_path):
    bad = tmp_path / "p.toml"
    bad.write_text('[[pipeline.stations]]\nname = "A"\nposition_km = 0.0\nspeed_min = 1.2\nspeed_max = 1.1\n')
    with pytest.raises(ConfigError, match="speed_min"):
        load_plant_config(bad)


def test_broken_toml_is_reported(tmp_path):
    bad = tmp_path / "p.toml"
    bad.write_text("[pipeline\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_plant_config(bad)


def test_builtin_scenarios_load():
    names = builtin_scenarios()
    for required in ("paper", "shutdown", "setpoint-steps"):
        assert required in names
    for name in names:
        assert isinstance(load_scenario(name), Scenario)


def test_paper_scenario_is_the_study():
    sc = load_scenario("paper")
    assert sc.duration_s == 9000.0 and sc.cycle_s == 2.0 and sc.startup_s == 1800.0
    assert sc.viscosity_at(3599.0) == 4e-6 and sc.viscosity_at(3600.0) == 5.5e-6
    assert sc.noise.flow_sigma_m3_s == 0.005
    assert sc.cycles == 4500


def test_unknown_scenario_lists_the_builtin_ones():
    with pytest.raises(ConfigError, match="paper"):
        load_scenario("no-such-scenario")


def test_scenario_errors(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text('name = "x"\nduration_s = 100.0\nstartup_s = 200.0\n')
    with pytest.raises(ConfigError, match="startup_s"):
        load_scenario(f)
    f.write_text(
        'name = "x"\nduration_s = 100.0\nstart_from_rest = false\n'
        '[[events]]\nkind = "sensor_fault"\nt_s = 10.0\ntag = "flow_m3_s"\nfault = "melt"\n'
    )
    with pytest.raises(ConfigError, match="fault"):
        load_scenario(f)
    f.write_text('name = "x"\nduration_s = 100.0\nstart_from_rest = false\nsetpoint = [{ t_s = 5.0, flow_m3_s = 0.5 }]\n')
    with pytest.raises(ConfigError, match="t_s = 0"):
        load_scenario(f)
