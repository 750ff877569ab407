"""Engineering values <-> Modbus registers and bits, as the tag table specifies. Pure.

Both ends use this module: the plant to publish its tags and to validate
writes, the controller to read a whole table in one request and to encode
its commands. Nothing here does I/O.

Reading the plant in one request per table::

    codec = TagCodec(load_tag_table())
    start, count = codec.block("input_register")
    regs = (await client.read_input_registers(start, count=count, device_id=unit)).registers
    values = codec.decode_registers("input_register", start, regs)
    values["flow_m3_s"].value, values["flow_m3_s"].good

Writing the commands of one cycle::

    for address, regs in codec.encode_holding({"nps1_speed_setpoint": 0.8, "heartbeat": hb}):
        await client.write_registers(address, regs, device_id=unit)
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

from oilline.tags import TableName, Tag, TagTable

__all__ = [
    "CodecError",
    "Reading",
    "ReadingStatus",
    "NAN_REGISTERS",
    "OVER_RANGE_REGISTERS",
    "UNDER_RANGE_REGISTERS",
    "float32_to_registers",
    "registers_to_float32",
    "encode_value",
    "decode_value",
    "validate_command",
    "valid_band",
    "encode_measurement",
    "next_counter",
    "counter_newer",
    "TagCodec",
]

ReadingStatus = Literal["good", "nan", "out_of_range", "no_reading"]


class CodecError(ValueError):
    """A value does not fit its tag. ``reason`` sorts it for the Modbus exception code."""

    def __init__(self, message: str, reason: Literal["out_of_range", "malformed", "not_writable", "unknown_address"]):
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class Reading:
    """A decoded tag value with its quality (``good`` from the quality word for measurements)."""

    value: float | int | bool
    good: bool = True
    status: ReadingStatus = "good"


def float32_to_registers(value: float) -> list[int]:
    """IEEE-754 single, high word first, each word big-endian (ABCD)."""
    hi, lo = struct.unpack(">HH", struct.pack(">f", value))
    return [hi, lo]


def registers_to_float32(regs: Sequence[int]) -> float:
    return struct.unpack(">f", struct.pack(">HH", regs[0], regs[1]))[0]


def _f32(x: float) -> float:
    return struct.unpack(">f", struct.pack(">f", x))[0]


NAN_REGISTERS = float32_to_registers(math.nan)
OVER_RANGE_REGISTERS = float32_to_registers(math.inf)
UNDER_RANGE_REGISTERS = float32_to_registers(-math.inf)


def encode_value(tag: Tag, value: float | int | bool) -> list[int]:
    """Registers of a register tag's engineering value (no range check; see :func:`validate_command`)."""
    if tag.type == "float32":
        return float32_to_registers(float(value))
    if tag.type == "bool":
        raise CodecError(f"{tag.name} is a bit, not a register", "malformed")
    raw = int(round(float(value) / tag.scale))
    lo, hi = tag.raw_limits()  # type: ignore[misc]
    if not lo <= raw <= hi:
        raise CodecError(f"{tag.name} = {value} does not fit {tag.type}", "out_of_range")
    if tag.type == "uint16":
        return [raw]
    return [raw >> 16, raw & 0xFFFF]


def decode_value(tag: Tag, regs: Sequence[int]) -> float | int:
    """Engineering value of a register tag from its registers (``len(regs) == tag.width``)."""
    if tag.type == "float32":
        return registers_to_float32(regs)
    raw = regs[0] if tag.type == "uint16" else (regs[0] << 16) | regs[1]
    return raw if tag.scale == 1.0 else raw * tag.scale


def validate_command(tag: Tag, value: object) -> float | int | bool:
    """A command value checked against its tag; returns it normalised. Raises :class:`CodecError`.

    Accepts an enum tag's code by name (``"remote"``) too.
    """
    if not tag.writable:
        raise CodecError(f"{tag.name} is not writable", "not_writable")
    if tag.type == "bool":
        if isinstance(value, bool) or value in (0, 1):
            return bool(value)
        raise CodecError(f"{tag.name} = {value!r}: a bit takes 0 or 1", "malformed")
    if tag.enum and isinstance(value, str):
        if value not in tag.enum:
            raise CodecError(f"{tag.name} = {value!r}: not one of {sorted(tag.enum)}", "out_of_range")
        return tag.enum[value]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise CodecError(f"{tag.name} = {value!r}: not a number", "malformed")
    if not math.isfinite(value):
        raise CodecError(f"{tag.name} = {value!r}: not a finite number", "malformed")
    if tag.enum:
        if value not in tag.enum.values():
            codes = ", ".join(f"{v} ({k})" for k, v in sorted(tag.enum.items(), key=lambda kv: kv[1]))
            raise CodecError(f"{tag.name} = {value!r}: not one of {codes}", "out_of_range")
        return int(value)
    rng = tag.engineering_range()
    if rng is not None:
        lo, hi, v = rng[0], rng[1], value
        if tag.type == "float32":  # compare as the register carries them: 1.1 is 1.10000002 in float32
            lo, hi, v = _f32(lo), _f32(hi), _f32(value)
        if not lo <= v <= hi:
            raise CodecError(f"{tag.name} = {value!r} outside [{rng[0]:g}, {rng[1]:g}] {tag.unit}", "out_of_range")
    if tag.type == "float32":
        return float(value)
    return int(round(value / tag.scale)) * tag.scale if tag.scale != 1.0 else int(round(value))


def valid_band(tag: Tag, underrange_fraction: float, overrange_fraction: float) -> tuple[float, float]:
    """Values a measurement can carry: its range widened by the NAMUR margins."""
    lo, hi = tag.range  # type: ignore[misc]
    span = hi - lo
    return lo - underrange_fraction * span, hi + overrange_fraction * span


def encode_measurement(
    tag: Tag, reading: float | None, last: Sequence[int] | None, band: tuple[float, float]
) -> tuple[list[int], bool]:
    """Registers and quality bit of one transmitter reading.

    ``None`` (no reading) keeps the last registers, NaN stays NaN, a value
    outside the valid band (or +-inf, the transmitters' out-of-range code)
    becomes +-Inf; all three are bad quality.
    """
    if reading is None:
        return (list(last) if last is not None else list(NAN_REGISTERS)), False
    if math.isnan(reading):
        return list(NAN_REGISTERS), False
    if reading > band[1]:
        return list(OVER_RANGE_REGISTERS), False
    if reading < band[0]:
        return list(UNDER_RANGE_REGISTERS), False
    return float32_to_registers(reading), True


def next_counter(value: int) -> int:
    """The next value of a uint16 counter (heartbeat, step request), wrapping at 65536."""
    return (int(value) + 1) & 0xFFFF


def counter_newer(new: int, old: int) -> bool:
    """Serial-number order of uint16 counters (RFC 1982): is ``new`` later than ``old``?

    True iff ``0 < (new - old) mod 65536 < 32768``: 1 is newer than 65535 (the
    counter wrapped), a repeated value is not newer, nor is one up to 32768
    steps behind. Exactly half-way round (32768 apart) is neither.
    """
    return 0 < (int(new) - int(old)) % 0x10000 < 0x8000


def _measurement_status(value: float, good: bool) -> ReadingStatus:
    if good:
        return "good"
    if math.isnan(value):
        return "nan"
    if math.isinf(value):
        return "out_of_range"
    return "no_reading"


class TagCodec:
    """Block-wise encoding and decoding for one tag table."""

    def __init__(self, table: TagTable):
        self.table = table
        self._by_address: dict[str, dict[int, Tag]] = {}
        for name in ("coil", "discrete_input", "input_register", "holding_register"):
            index: dict[int, Tag] = {}
            for t in table.in_table(name):
                for a in range(t.address, t.end):
                    index[a] = t
            self._by_address[name] = index
        enc = table.encoding
        self.bands = {
            t.name: valid_band(t, enc.underrange_fraction, enc.overrange_fraction) for t in table.measurements
        }

    # ---------------------------------------------------------------- layout
    def block(self, table: TableName) -> tuple[int, int]:
        """``(start, count)`` covering every tag of a table."""
        return self.table.block(table)

    def tag(self, name: str) -> Tag:
        return self.table.tag(name)

    def tag_at(self, table: TableName, address: int) -> Tag | None:
        return self._by_address[table].get(address)

    # ---------------------------------------------------------------- client side: decode
    def decode_registers(self, table: TableName, start: int, registers: Sequence[int]) -> dict[str, Reading]:
        """Every tag wholly inside ``registers`` (read from ``start``), with measurement quality."""
        end = start + len(registers)
        tags = [t for t in self.table.in_table(table) if t.address >= start and t.end <= end]
        qual_bits = 0
        have_quality = False
        for w, qt in enumerate(self.table.quality_words):
            if qt.table == table and qt.address >= start and qt.end <= end:
                qual_bits |= registers[qt.address - start] << (16 * w)
                have_quality = True
        out: dict[str, Reading] = {}
        for t in tags:
            value = decode_value(t, registers[t.address - start : t.end - start])
            if t.kind == "measurement" and t.quality_bit is not None:  # a measurement always has one (the table's rule)
                good = bool(qual_bits >> t.quality_bit & 1) if have_quality else math.isfinite(value)
                out[t.name] = Reading(value, good, _measurement_status(float(value), good))
            else:
                out[t.name] = Reading(value)
        return out

    def decode_bits(self, table: TableName, start: int, bits: Sequence[bool]) -> dict[str, bool]:
        """Every bit tag inside ``bits`` (read from ``start``)."""
        end = start + len(bits)
        return {
            t.name: bool(bits[t.address - start])
            for t in self.table.in_table(table)
            if start <= t.address < end
        }

    def word_bits(self, name: str, word: int) -> dict[str, bool]:
        """A status word as ``{bit name: bool}``."""
        return {b: bool(int(word) >> i & 1) for i, b in enumerate(self.tag(name).bits)}

    def enum_name(self, name: str, code: int) -> str:
        for k, v in self.tag(name).enum.items():
            if v == code:
                return k
        return f"unknown({code})"

    # ---------------------------------------------------------------- client side: encode
    def _groups(self, table: TableName, items: Iterable[tuple[Tag, list]]) -> list[tuple[int, list]]:
        groups: list[tuple[int, list]] = []
        for t, payload in sorted(items, key=lambda it: it[0].address):
            if groups and groups[-1][0] + len(groups[-1][1]) == t.address:
                groups[-1][1].extend(payload)
            else:
                groups.append((t.address, list(payload)))
        return groups

    def encode_holding(self, values: Mapping[str, object]) -> list[tuple[int, list[int]]]:
        """Validated commands as ``[(address, registers)]``, adjacent tags merged into one write."""
        items = []
        for name, v in values.items():
            t = self.tag(name)
            if t.table != "holding_register":
                raise CodecError(f"{name} is not a holding register", "not_writable")
            items.append((t, encode_value(t, validate_command(t, v))))
        return self._groups("holding_register", items)

    def encode_coils(self, values: Mapping[str, object]) -> list[tuple[int, list[bool]]]:
        """Validated coil commands as ``[(address, bits)]``, adjacent coils merged."""
        items = []
        for name, v in values.items():
            t = self.tag(name)
            if t.table != "coil":
                raise CodecError(f"{name} is not a coil", "not_writable")
            items.append((t, [validate_command(t, v)]))
        return self._groups("coil", items)

    # ---------------------------------------------------------------- server side
    def decode_write(self, table: TableName, address: int, values: Sequence[int | bool]) -> dict[str, object]:
        """Validate a client's write to coils or holding registers; the engineering values it sets.

        Raises :class:`CodecError`: ``unknown_address`` for an address outside
        the map, ``malformed`` for a partly written 32-bit value or a NaN,
        ``out_of_range`` for a value outside its range.
        """
        end = address + len(values)
        index = self._by_address[table]
        out: dict[str, object] = {}
        a = address
        while a < end:
            t = index.get(a)
            if t is None:
                raise CodecError(f"{table} address {a} is not in the map", "unknown_address")
            if t.address < address or t.end > end:
                raise CodecError(
                    f"{t.name} ({t.type} at {t.address}-{t.end - 1}) only partly written by {address}-{end - 1}",
                    "malformed",
                )
            chunk = values[t.address - address : t.end - address]
            if t.type == "bool":
                value: object = bool(chunk[0])
            else:
                value = decode_value(t, [int(r) for r in chunk])
            out[t.name] = validate_command(t, value)
            a = t.end
        return out

    def encode_tags(self, table: TableName, values: Mapping[str, object]) -> list[tuple[int, list[int]]]:
        """Registers of any register tags (no command check), grouped by adjacency: the plant's publication."""
        return self._groups(table, [(self.tag(n), encode_value(self.tag(n), v)) for n, v in values.items()])  # type: ignore[arg-type]

    def encode_input_image(
        self,
        measurements: Mapping[str, float | None],
        status: Mapping[str, float | int],
        previous: Sequence[int] | None = None,
    ) -> list[int]:
        """The whole input-register block: measurements with their quality words, and status tags.

        ``previous`` is the block published last cycle: a measurement without a
        reading keeps its last registers.
        """
        start, count = self.block("input_register")
        image = list(previous) if previous is not None else [0] * count
        quality = 0
        for t in self.table.measurements:
            off = t.address - start
            last = image[off : off + 2] if previous is not None else None
            regs, good = encode_measurement(t, measurements[t.name], last, self.bands[t.name])
            image[off : off + 2] = regs
            if good:
                quality |= 1 << t.quality_bit  # type: ignore[operator]
        for w, qt in enumerate(self.table.quality_words):
            image[qt.address - start] = quality >> (16 * w) & 0xFFFF
        for name, v in status.items():
            t = self.tag(name)
            image[t.address - start : t.end - start] = encode_value(t, v)
        return image
