"""The tag table: every signal of the station PLCs, its unit, range, encoding and address.

``config/tags.toml`` is the single source; plant and controller both load it
with :func:`load_tag_table`. :func:`render_register_map` turns it into
``docs/register-map.md``::

    python -m oilline.tags --write docs/register-map.md   # regenerate
    python -m oilline.tags --check docs/register-map.md   # exit 1 when stale

Addresses are Modbus protocol (PDU) addresses counted from 0. The models are
frozen pydantic models with ``extra="forbid"``; a wrong file raises
:class:`oilline.config.ConfigError` naming the field.
"""

from __future__ import annotations

import argparse
import math
import sys
from functools import cached_property
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from oilline.config import ConfigError, Frozen, default_config_dir, load_toml_model
from oilline.signals import station_tag

__all__ = [
    "TableName",
    "TagType",
    "TagKind",
    "EncodingConfig",
    "ModbusConfig",
    "OpcuaConfig",
    "Tag",
    "TagTable",
    "REGISTER_WIDTH",
    "STATION_ROLES",
    "station_tag",
    "load_tag_table",
    "render_register_map",
    "main",
]

TableName = Literal["coil", "discrete_input", "input_register", "holding_register"]
TagType = Literal["bool", "uint16", "uint32", "float32"]
TagKind = Literal["measurement", "quality", "status", "state", "command"]

REGISTER_WIDTH: dict[str, int] = {"bool": 1, "uint16": 1, "uint32": 2, "float32": 2}
"""Number of table entries (bits or 16-bit registers) a value of each type occupies."""

STATION_ROLES = (
    "suction_pressure_bar", "discharge_pressure_bar", "speed", "status_word", "trip_cause", "speed_target",
    "running", "tripped", "local_mode", "cutback_active", "stopped_locally", "run", "trip_reset",
    "speed_setpoint", "mode_request",
)
"""The signals every station's PLC offers (``<station>_<role>``): the plant process and the controller service
need all of them for each station of the line they serve."""

_INT_MAX = {"uint16": 0xFFFF, "uint32": 0xFFFF_FFFF}
_BIT_TABLES = ("coil", "discrete_input")
_REFERENCE_BASE = {"coil": 1, "discrete_input": 10001, "input_register": 30001, "holding_register": 40001}
_TABLE_TITLE = {
    "input_register": "Input registers (function code 4)",
    "holding_register": "Holding registers (function codes 3, 6, 16)",
    "discrete_input": "Discrete inputs (function code 2)",
    "coil": "Coils (function codes 1, 5, 15)",
}


class EncodingConfig(Frozen):
    word_order: Literal["big"] = Field(
        "big", description="32-bit values: high word first; each register big-endian (ABCD)"
    )
    underrange_fraction: float = Field(0.0125, ge=0.0, le=0.5, description="valid margin below the range, share of span")
    overrange_fraction: float = Field(0.03125, ge=0.0, le=0.5, description="valid margin above the range, share of span")


class ModbusConfig(Frozen):
    unit_id: int = Field(1, ge=0, le=255, description="Modbus unit (device) id of the station PLCs")


class OpcuaConfig(Frozen):
    namespace_uri: str = Field("urn:oilpipe:plant", min_length=1)
    endpoint: str = Field("opc.tcp://127.0.0.1:4841/oilpipe/plant", pattern=r"^opc\.tcp://")


class Tag(Frozen):
    """One signal: name, meaning, engineering range, encoding and addresses."""

    name: str = Field(min_length=1, max_length=64, pattern=r"^[a-z][a-z0-9_]*$")
    description: str = ""
    kind: TagKind
    table: TableName
    address: int = Field(ge=0, le=65535, description="Modbus protocol address, from 0")
    type: TagType
    unit: str = "-"
    range: tuple[float, float] | None = Field(
        None, description="engineering range: transmitter range (measurements) or accepted writes (commands)"
    )
    scale: float = Field(1.0, gt=0.0, description="integer types: engineering value = raw * scale")
    quality_bit: int | None = Field(None, ge=0, le=255)
    bits: tuple[str, ...] = Field((), description="uint16 status words: name of bit 0, 1, ...")
    enum: dict[str, int] = Field(default_factory=dict, description="uint16 codes: name -> value")
    opcua: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_.]+$", description="OPC UA string node id (dotted path)")

    @model_validator(mode="after")
    def _consistent(self) -> Tag:
        bit_table = self.table in _BIT_TABLES
        if bit_table != (self.type == "bool"):
            raise ValueError(f"tag {self.name}: type {self.type} does not fit table {self.table}")
        if self.kind == "measurement":
            if self.table != "input_register" or self.type != "float32":
                raise ValueError(f"tag {self.name}: a measurement is a float32 input register")
            if self.range is None or self.quality_bit is None:
                raise ValueError(f"tag {self.name}: a measurement needs a range and a quality_bit")
        elif self.quality_bit is not None:
            raise ValueError(f"tag {self.name}: only measurements have a quality_bit")
        if self.kind == "quality" and (self.table != "input_register" or self.type != "uint16"):
            raise ValueError(f"tag {self.name}: a quality word is a uint16 input register")
        if self.kind == "command" and self.table not in ("coil", "holding_register"):
            raise ValueError(f"tag {self.name}: commands live in coils or holding registers")
        if self.kind in ("state",) and self.table != "discrete_input":
            raise ValueError(f"tag {self.name}: states live in discrete inputs")
        if self.kind in ("measurement", "quality", "status") and self.table != "input_register":
            raise ValueError(f"tag {self.name}: {self.kind} tags live in input registers")
        if self.range is not None:
            lo, hi = self.range
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"tag {self.name}: range {self.range} must be finite with lo < hi")
        if self.scale != 1.0 and self.type not in _INT_MAX:
            raise ValueError(f"tag {self.name}: scale applies to integer types only")
        if (self.bits or self.enum) and self.type != "uint16":
            raise ValueError(f"tag {self.name}: bits and enum apply to uint16 tags only")
        if len(self.bits) > 16:
            raise ValueError(f"tag {self.name}: at most 16 bits in a word")
        for code in self.enum.values():
            if not 0 <= code <= 0xFFFF:
                raise ValueError(f"tag {self.name}: enum code {code} outside 0..65535")
        return self

    @property
    def width(self) -> int:
        """Registers (or bits) the value occupies."""
        return REGISTER_WIDTH[self.type]

    @property
    def end(self) -> int:
        """One past the last address."""
        return self.address + self.width

    @property
    def writable(self) -> bool:
        return self.kind == "command"

    @property
    def reference(self) -> int:
        """Classic 1-based reference number (40001 + address for holding registers, ...)."""
        return _REFERENCE_BASE[self.table] + self.address

    def raw_limits(self) -> tuple[int, int] | None:
        """Integer range of the raw value (integer types)."""
        top = _INT_MAX.get(self.type)
        return None if top is None else (0, top)

    def engineering_range(self) -> tuple[float, float] | None:
        """Range for validation: the configured one, else the raw integer range times scale."""
        if self.range is not None:
            return self.range
        raw = self.raw_limits()
        return None if raw is None else (raw[0] * self.scale, raw[1] * self.scale)


class TagTable(Frozen):
    """The whole table; names, OPC UA ids, addresses and quality bits are unique."""

    encoding: EncodingConfig = EncodingConfig()
    modbus: ModbusConfig = ModbusConfig()
    opcua: OpcuaConfig = OpcuaConfig()
    tags: tuple[Tag, ...] = Field(min_length=1)

    @model_validator(mode="after")
    def _unique(self) -> TagTable:
        for attr in ("name", "opcua"):
            seen: set[str] = set()
            for t in self.tags:
                v = getattr(t, attr)
                if v in seen:
                    raise ValueError(f"tags: {attr} {v!r} appears twice")
                seen.add(v)
        for table in _REFERENCE_BASE:
            used: dict[int, str] = {}
            for t in self.tags:
                if t.table != table:
                    continue
                for a in range(t.address, t.end):
                    if a in used:
                        raise ValueError(f"tags: {t.name} overlaps {used[a]} at {table} address {a}")
                    used[a] = t.name
        bits = [t.quality_bit for t in self.tags if t.quality_bit is not None]
        if len(set(bits)) != len(bits):
            raise ValueError(f"tags: quality bits {sorted(bits)} must be unique")
        words = [t for t in self.tags if t.kind == "quality"]
        if bits and max(bits) >= 16 * len(words):
            raise ValueError(
                f"tags: quality bit {max(bits)} needs {max(bits) // 16 + 1} quality word(s), found {len(words)}"
            )
        return self

    @cached_property
    def by_name(self) -> dict[str, Tag]:
        return {t.name: t for t in self.tags}

    def tag(self, name: str) -> Tag:
        try:
            return self.by_name[name]
        except KeyError:
            raise KeyError(f"no tag {name!r} in the tag table") from None

    def in_table(self, table: TableName) -> tuple[Tag, ...]:
        """Tags of one Modbus table, by address."""
        return tuple(sorted((t for t in self.tags if t.table == table), key=lambda t: t.address))

    def block(self, table: TableName) -> tuple[int, int]:
        """``(start, count)`` spanning every tag of a table: one request reads them all."""
        tags = self.in_table(table)
        if not tags:
            return (0, 0)
        start = tags[0].address
        return start, max(t.end for t in tags) - start

    def require_stations(self, station_names, line: str = "the line") -> None:
        """A :class:`ConfigError` unless the table offers every station's signals (``STATION_ROLES``)."""
        missing = [n for n in station_names if any(station_tag(n, r) not in self.by_name for r in STATION_ROLES)]
        if missing:
            described = [n for n in station_names if n not in missing]
            raise ConfigError(
                f"the tag table has no signals for station(s) {', '.join(missing)} of {line} "
                f"({len(station_names)} stations; it describes {', '.join(described) or 'none of them'}): the plant "
                "process, the controller service and the HIL run serve a line whose every station the tag table "
                "describes (config/tags.toml: the study's NPS1 and NPS2); run this line offline with oilpipe study "
                "(docs/lines.md)"
            )

    @property
    def measurements(self) -> tuple[Tag, ...]:
        return tuple(t for t in self.in_table("input_register") if t.kind == "measurement")

    @property
    def quality_words(self) -> tuple[Tag, ...]:
        """Quality words by address: word i holds quality bits 16 i .. 16 i + 15."""
        return tuple(t for t in self.in_table("input_register") if t.kind == "quality")

    @property
    def commands(self) -> tuple[Tag, ...]:
        return tuple(t for t in self.tags if t.kind == "command")


def load_tag_table(path: Path | str | None = None) -> TagTable:
    """Load ``config/tags.toml`` (or the given file)."""
    path = Path(path) if path is not None else default_config_dir() / "tags.toml"
    return load_toml_model(TagTable, path)


# ---------------------------------------------------------------- register map document


def _fmt_range(t: Tag) -> str:
    if t.range is None:
        return ""
    lo, hi = t.range
    return f"{lo:g} .. {hi:g}"


def _fmt_encoding(t: Tag) -> str:
    if t.type == "bool":
        return "bit"
    text = t.type.upper()
    if t.scale != 1.0:
        text += f", x {t.scale:g}"
    if t.enum:
        text += "; " + ", ".join(f"{v} = {k}" for k, v in sorted(t.enum.items(), key=lambda kv: kv[1]))
    if t.bits:
        text += "; " + ", ".join(f"bit {i} {b}" for i, b in enumerate(t.bits))
    return text


def render_register_map(table: TagTable, source: str = "config/tags.toml") -> str:
    """The register map as Markdown, generated from the tag table."""
    enc = table.encoding
    out = [
        "# Register map of the station PLCs",
        "",
        f"Generated from `{source}` by `python -m oilline.tags --write docs/register-map.md`;",
        "do not edit by hand (a test fails when this file is stale).",
        "",
        "## Conventions",
        "",
        f"- Modbus TCP, unit id {table.modbus.unit_id}. Addresses are protocol (PDU) addresses counted "
        "from 0; *Ref* is the classic 1-based reference (00001 coils, 10001 discrete inputs, "
        "30001 input registers, 40001 holding registers).",
        "- FLOAT32: IEEE-754 single precision in two registers, high word first, each register "
        "big-endian (byte order ABCD). UINT32 likewise, high word first. UINT16: one register.",
        "- Integer tags with a scale carry raw x scale = engineering value (`sim_time_s` counts milliseconds).",
        "- Every measurement has a quality bit in `quality_word` (1 = good). A bad measurement is sent as: "
        "NaN (`0x7FC0 0x0000`) when the transmitter sends NaN; the out-of-range code +Inf (`0x7F80 0x0000`) "
        "above, -Inf (`0xFF80 0x0000`) below the valid band; the last good value when there is no reading.",
        f"- Valid band of a measurement: its range widened by {enc.underrange_fraction:g} of the span below "
        f"and {enc.overrange_fraction:g} above (NAMUR NE 43: 3.8 mA and 20.5 mA).",
        "- Writes: a value outside its range, a half-written 32-bit value, NaN, an unknown enum code, or a "
        "write to an address outside the map is refused (exception 3 illegal data value; 2 illegal address "
        "for an address outside the map) and never reaches the model.",
        "- Who may write: reads are open to anyone; a write (FC 5, 6, 15, 16, 22, 23) from an address outside "
        "the PLC's allowed writers, a write carrying a `heartbeat` that is not newer (serial-number order, "
        "mod 65536) than the last accepted one, and, while a controller is active (the connection that last "
        "wrote an accepted heartbeat), a write from another connection that does not carry a newer heartbeat "
        "are refused with exception 1 (illegal function) and never applied.",
        f"- OPC UA: the same tags as string node ids in namespace `{table.opcua.namespace_uri}`, "
        f"default endpoint `{table.opcua.endpoint}`.",
        "",
    ]
    for name in ("input_register", "holding_register", "discrete_input", "coil"):
        tags = table.in_table(name)
        if not tags:
            continue
        start, count = table.block(name)
        out += [
            f"## {_TABLE_TITLE[name]}",
            "",
            f"Block: address {start}, count {count}.",
            "",
            "| Address | Ref | Tag | Kind | Encoding | Unit | Range | Quality bit | OPC UA node | Description |",
            "|---:|---:|---|---|---|---|---|---:|---|---|",
        ]
        for t in tags:
            span = f"{t.address}" if t.width == 1 else f"{t.address}-{t.end - 1}"
            q = "" if t.quality_bit is None else str(t.quality_bit)
            out.append(
                f"| {span} | {t.reference} | `{t.name}` | {t.kind} | {_fmt_encoding(t)} | {t.unit} | "
                f"{_fmt_range(t)} | {q} | `{t.opcua}` | {t.description} |"
            )
        out.append("")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m oilline.tags", description=__doc__.splitlines()[0])
    parser.add_argument("--tags", default=None, help="tag table (default config/tags.toml)")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--write", metavar="FILE", help="write the register map to FILE")
    group.add_argument("--check", metavar="FILE", help="exit 1 when FILE differs from the generated map")
    args = parser.parse_args(argv)
    try:
        text = render_register_map(load_tag_table(args.tags))
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return 2
    if args.write:
        Path(args.write).write_text(text, encoding="utf-8")
        return 0
    if args.check:
        path = Path(args.check)
        current = path.read_text(encoding="utf-8") if path.exists() else ""
        if current != text:
            print(f"{path} is stale; regenerate with: python -m oilline.tags --write {path}", file=sys.stderr)
            return 1
        return 0
    sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
