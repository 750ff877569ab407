"""The tag table, its register-map document and the tag codec (pure, no I/O)."""

from __future__ import annotations

import math
import struct
import tomllib
from pathlib import Path

import pytest

from oilline.config import ConfigError, PlantConfig, load_plant_config
from oilline.scenarios import FAULT_KINDS
from oilline.signals import measurement_names
from oilline.tagcodec import (
    NAN_REGISTERS,
    OVER_RANGE_REGISTERS,
    UNDER_RANGE_REGISTERS,
    CodecError,
    TagCodec,
    counter_newer,
    decode_value,
    encode_measurement,
    encode_value,
    next_counter,
    validate_command,
)
from oilline.tags import TagTable, load_tag_table, main, render_register_map
from plant_sim.admin import SensorFaultRequest
from plant_sim.process import check_tag_table

ROOT = Path(__file__).resolve().parents[1]
TAGS = ROOT / "config" / "tags.toml"
DOC = ROOT / "docs" / "register-map.md"


@pytest.fixture(scope="module")
def table() -> TagTable:
    return load_tag_table(TAGS)


@pytest.fixture(scope="module")
def codec(table) -> TagCodec:
    return TagCodec(table)


def _raw() -> dict:
    with open(TAGS, "rb") as fh:
        return tomllib.load(fh)


def _write(tmp_path, data: dict) -> Path:
    """Minimal TOML writer for the table's shapes (tables of scalars, arrays, inline dicts)."""

    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace('"', '\\"') + '"'
        if isinstance(v, list | tuple):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + " }"
        return repr(v)

    lines = []
    for section in ("encoding", "modbus", "opcua"):
        if section in data:
            lines.append(f"[{section}]")
            lines += [f"{k} = {val(v)}" for k, v in data[section].items()]
    for t in data["tags"]:
        lines.append("[[tags]]")
        lines += [f"{k} = {val(v)}" for k, v in t.items()]
    path = tmp_path / "tags.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


# ---------------------------------------------------------------- the table


def test_table_fits_the_plant_config(table):
    cfg = load_plant_config()
    check_tag_table(table, cfg)  # raises on any mismatch
    assert [t.name for t in table.measurements] == measurement_names(cfg.pipeline)
    # Every measurement has its own quality bit, all inside the quality word(s).
    bits = sorted(t.quality_bit for t in table.measurements)
    assert bits == list(range(len(bits)))
    assert len(table.quality_words) * 16 > max(bits)


def test_every_block_is_one_request(table):
    # Modbus limits: 125 registers, 2000 bits per read. The controller reads each table in one request.
    for name, limit in (("input_register", 125), ("holding_register", 123), ("discrete_input", 2000), ("coil", 1968)):
        start, count = table.block(name)
        assert 0 < count <= limit, name
        used = sum(t.width for t in table.in_table(name))
        assert used == count, f"{name}: the block has gaps"


def test_a_table_that_lacks_a_route_point_is_refused(table):
    cfg = load_plant_config()
    two_points = cfg.model_copy(
        update={"pipeline": cfg.pipeline.model_copy(update={"route_points_km": (76.0, 150.0)})}
    )
    with pytest.raises(ConfigError, match="route_150km_pressure_bar"):
        check_tag_table(table, two_points)


def test_setpoint_range_above_the_drive_limit_is_refused(table):
    cfg = PlantConfig()
    slow = cfg.model_copy(
        update={
            "pipeline": cfg.pipeline.model_copy(
                update={"stations": tuple(s.model_copy(update={"speed_max": 1.0}) for s in cfg.pipeline.stations)}
            )
        }
    )
    with pytest.raises(ConfigError, match="nps1_speed_setpoint.range upper end 1.1 exceeds NPS1.speed_max"):
        check_tag_table(table, slow)


def test_misspelt_key_names_the_field(tmp_path):
    data = _raw()
    data["tags"][0] = dict(data["tags"][0], adress=3)
    with pytest.raises(ConfigError, match=r"tags\.0\.adress"):
        load_tag_table(_write(tmp_path, data))


def test_overlapping_addresses_are_refused(tmp_path):
    data = _raw()
    data["tags"][1] = dict(data["tags"][1], address=1)  # overlaps flow_m3_s (0-1)
    with pytest.raises(ConfigError, match="overlaps flow_m3_s at input_register address 1"):
        load_tag_table(_write(tmp_path, data))


def test_out_of_range_address_names_the_bound(tmp_path):
    data = _raw()
    data["tags"][0] = dict(data["tags"][0], address=70000)
    with pytest.raises(ConfigError, match=r"tags\.0\.address = 70000.*le 65535"):
        load_tag_table(_write(tmp_path, data))


def test_measurement_without_quality_bit_is_refused(tmp_path):
    data = _raw()
    tag = dict(data["tags"][0])
    del tag["quality_bit"]
    data["tags"][0] = tag
    with pytest.raises(ConfigError, match="flow_m3_s: a measurement needs a range and a quality_bit"):
        load_tag_table(_write(tmp_path, data))


def test_register_map_document_is_fresh(table):
    assert DOC.exists(), "docs/register-map.md missing: python -m oilline.tags --write docs/register-map.md"
    assert DOC.read_text(encoding="utf-8") == render_register_map(table), (
        "docs/register-map.md is stale: python -m oilline.tags --write docs/register-map.md"
    )
    assert main(["--check", str(DOC)]) == 0


def test_stale_document_is_detected(tmp_path, table):
    stale = tmp_path / "map.md"
    stale.write_text(render_register_map(table).replace("| 0-1 | 30001 |", "| 0-1 | 30002 |"))
    assert main(["--check", str(stale)]) == 1
    assert main(["--write", str(stale)]) == 0
    assert main(["--check", str(stale)]) == 0


def test_document_lists_every_tag(table):
    text = render_register_map(table)
    for t in table.tags:
        assert f"`{t.name}`" in text and f"`{t.opcua}`" in text


def test_admin_fault_kinds_match_the_scenarios():
    assert set(SensorFaultRequest.model_fields["fault"].annotation.__args__) == set(FAULT_KINDS)


# ---------------------------------------------------------------- the codec


def test_float32_is_big_endian_high_word_first(table):
    t = table.tag("nps1_speed_setpoint")
    assert encode_value(t, 1.0) == [0x3F80, 0x0000]  # IEEE-754 1.0f = 0x3F800000
    assert encode_value(t, -2.5) == [0xC020, 0x0000]
    assert decode_value(t, [0x3F80, 0x0000]) == 1.0


def test_uint32_scaled_sim_time(table):
    t = table.tag("sim_time_s")
    regs = encode_value(t, 9000.002)  # 9 000 002 ms = 0x0089_5442
    assert regs == [0x0089, 0x5442]
    assert decode_value(t, regs) == pytest.approx(9000.002, abs=1e-9)
    assert decode_value(t, [0xFFFF, 0xFFFF]) == pytest.approx(4294967.295)


def test_every_register_tag_round_trips(table):
    for t in table.tags:
        if t.type == "bool":
            continue
        lo, hi = t.engineering_range()
        for v in (lo, hi, lo + 0.37 * (hi - lo)):
            if t.type != "float32":
                v = round(v / t.scale) * t.scale
            back = decode_value(t, encode_value(t, v))
            tol = abs(v) * 2**-23 if t.type == "float32" else 1e-9
            assert back == pytest.approx(v, abs=tol), t.name


def test_measurement_encoding_rules(table, codec):
    t = table.tag("flow_m3_s")
    band = codec.bands["flow_m3_s"]
    assert band == pytest.approx((0.0 - 0.0125 * 2.0, 2.0 + 0.03125 * 2.0))
    assert encode_measurement(t, 0.55, None, band) == ([*struct.unpack(">HH", struct.pack(">f", 0.55))], True)
    assert encode_measurement(t, math.nan, None, band) == (NAN_REGISTERS, False)
    assert encode_measurement(t, math.inf, None, band) == (OVER_RANGE_REGISTERS, False)
    assert encode_measurement(t, 2.07, None, band) == (OVER_RANGE_REGISTERS, False)
    assert encode_measurement(t, -0.03, None, band) == (UNDER_RANGE_REGISTERS, False)
    assert encode_measurement(t, -0.02, None, band)[1] is True  # inside the NAMUR margin
    assert encode_measurement(t, None, [1, 2], band) == ([1, 2], False)  # no reading: last value kept


def test_input_image_and_decode_with_quality(codec, table):
    meas = {t.name: 1.0 for t in table.measurements}
    meas["flow_m3_s"] = math.nan
    meas["tank_pressure_bar"] = None
    meas["nps2_speed"] = 5.0  # above 1.2 + margin
    first = codec.encode_input_image({**meas, "tank_pressure_bar": 1.5}, {"sim_time_s": 2.0, "step_ack": 1})
    image = codec.encode_input_image(meas, {"sim_time_s": 4.0, "step_ack": 2}, previous=first)
    start, count = codec.block("input_register")
    assert len(image) == count
    d = codec.decode_registers("input_register", start, image)
    assert d["flow_m3_s"].status == "nan" and not d["flow_m3_s"].good and math.isnan(d["flow_m3_s"].value)
    assert d["tank_pressure_bar"].status == "no_reading" and d["tank_pressure_bar"].value == 1.5
    assert d["nps2_speed"].status == "out_of_range" and d["nps2_speed"].value == math.inf
    assert d["nps1_speed"] == type(d["nps1_speed"])(1.0, True, "good")
    q = d["quality_word"].value
    assert q == 0b1111111111 & ~(1 << 0) & ~(1 << 8) & ~(1 << 6)  # 10 measurements: the head meter is bit 9
    assert d["sim_time_s"].value == pytest.approx(4.0) and d["step_ack"].value == 2


def test_decode_write_refuses_bad_values(codec):
    f = codec.tag("nps1_speed_setpoint")
    ok = codec.decode_write("holding_register", 0, encode_value(f, 0.8) + encode_value(f, 0.6) + [7, 1, 0, 3])
    assert ok["nps1_speed_setpoint"] == pytest.approx(0.8) and ok["nps2_mode_request"] == 0
    assert ok["heartbeat"] == 7 and ok["step_request"] == 3
    cases = [
        (0, encode_value(f, 1.2), "out_of_range"),  # above 1.1
        (0, encode_value(f, -0.1), "out_of_range"),
        (0, NAN_REGISTERS, "malformed"),
        (1, [0], "malformed"),  # low word of a float alone
        (0, [0x3F80], "malformed"),  # high word alone
        (5, [2], "out_of_range"),  # mode request: 0 local, 1 remote only
        (8, [0], "unknown_address"),
    ]
    for address, regs, reason in cases:
        with pytest.raises(CodecError) as exc:
            codec.decode_write("holding_register", address, regs)
        assert exc.value.reason == reason, (address, regs)
    assert codec.decode_write("coil", 0, [True, False, True, True]) == {
        "nps1_run": True, "nps1_trip_reset": False, "nps2_run": True, "nps2_trip_reset": True}
    with pytest.raises(CodecError, match="not in the map"):
        codec.decode_write("coil", 3, [True, True])


def test_encode_holding_merges_adjacent_tags(codec):
    groups = codec.encode_holding(
        {"heartbeat": 5, "nps1_speed_setpoint": 0.5, "nps2_speed_setpoint": 0.25, "step_request": 9,
         "nps1_mode_request": "remote"}
    )
    assert groups == [(0, [0x3F00, 0, 0x3E80, 0, 5, 1]), (7, [9])]
    with pytest.raises(CodecError, match="outside"):
        codec.encode_holding({"nps2_speed_setpoint": 1.5})
    with pytest.raises(CodecError, match="not writable"):
        validate_command(codec.tag("flow_m3_s"), 1.0)
    assert codec.encode_coils({"nps2_run": True, "nps2_trip_reset": False, "nps1_run": True}) == [
        (0, [True]), (2, [True, False])]


def test_helpers(codec):
    assert next_counter(65535) == 0 and next_counter(41) == 42
    # Serial-number order of the uint16 heartbeat: newer iff 0 < (new - old) mod 65536 < 32768.
    assert counter_newer(42, 41) and counter_newer(0, 65535) and counter_newer(5, 65530)
    assert not counter_newer(41, 41) and not counter_newer(40, 41) and not counter_newer(65535, 0)
    assert counter_newer(32767 + 7, 7) and not counter_newer(32768 + 7, 7) and not counter_newer(7, 32768 + 7)
    assert codec.word_bits("nps1_status_word", 0b110011) == {
        "running": True, "tripped": True, "local_mode": False, "cutback_active": False, "run_command": True,
        "stopped_locally": True}
    assert codec.enum_name("nps2_trip_cause", 1) == "suction_low"
    assert codec.enum_name("nps2_trip_cause", 9) == "unknown(9)"


def test_range_ends_are_compared_as_float32(codec):
    f = codec.tag("nps1_speed_setpoint")
    top = encode_value(f, 1.1)  # float32(1.1) = 1.10000002 > 1.1, still the range's end on the wire
    assert codec.decode_write("holding_register", 0, top)["nps1_speed_setpoint"] == pytest.approx(1.1)
    above = [top[0], top[1] + 1]  # the next float32 up
    with pytest.raises(CodecError, match="outside"):
        codec.decode_write("holding_register", 0, above)


def test_the_table_says_which_stations_of_a_line_it_lacks():
    table = load_tag_table()
    table.require_stations(["NPS1", "NPS2"])  # the study's line: every signal of both stations
    with pytest.raises(ConfigError, match=r"no signals for station\(s\) NPS3 of lines/x.toml \(3 stations; it "
                                          r"describes NPS1, NPS2\)"):
        table.require_stations(["NPS1", "NPS2", "NPS3"], "lines/x.toml")
    # One signal short is short: a table without NPS2's run coil does not describe NPS2.
    short = TagTable.model_validate(table.model_dump() | {"tags": [t.model_dump() for t in table.tags
                                                                    if t.name != "nps2_run"]})
    with pytest.raises(ConfigError, match=r"station\(s\) NPS2 "):
        short.require_stations(["NPS1", "NPS2"])
