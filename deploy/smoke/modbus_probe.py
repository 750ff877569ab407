"""Smoke probe: read the plant's input registers over Modbus TCP, twice, and check them.

Run inside the oilpipe image (it has pymodbus):  python modbus_probe.py HOST PORT
Prints one line with the decoded values; exits 1 when the plant does not answer, a read
fails, or the simulation clock does not advance between the two reads.
Addresses: docs/register-map.md (input registers, unit id 1, FLOAT32/UINT32 high word first).
"""

from __future__ import annotations

import struct
import sys
import time

from pymodbus.client import ModbusTcpClient

UNIT = 1
IR_COUNT = 31  # input register block: address 0, count 31


def f32(regs: list[int], i: int) -> float:
    return struct.unpack(">f", struct.pack(">HH", regs[i], regs[i + 1]))[0]


def u32(regs: list[int], i: int) -> int:
    return (regs[i] << 16) | regs[i + 1]


def read(client: ModbusTcpClient) -> list[int]:
    rr = client.read_input_registers(0, count=IR_COUNT, device_id=UNIT)
    if rr.isError():
        raise RuntimeError(f"read_input_registers failed: {rr}")
    return list(rr.registers)


def main(argv: list[str]) -> int:
    host = argv[1] if len(argv) > 1 else "127.0.0.1"
    port = int(argv[2]) if len(argv) > 2 else 5020
    client = ModbusTcpClient(host, port=port, timeout=3)
    deadline = time.monotonic() + 30
    while not client.connect():
        if time.monotonic() > deadline:
            print(f"modbus: no answer on {host}:{port}", file=sys.stderr)
            return 1
        time.sleep(1)
    try:
        first = read(client)
        time.sleep(2.5)
        second = read(client)
    except Exception as exc:  # noqa: BLE001 - report any client failure as a smoke failure
        print(f"modbus: {exc}", file=sys.stderr)
        return 1
    finally:
        client.close()
    t0, t1 = u32(first, 20) / 1000.0, u32(second, 20) / 1000.0
    print(
        f"modbus {host}:{port} unit {UNIT}: {IR_COUNT} input registers;"
        f" sim_time {t0:.1f} s -> {t1:.1f} s,"
        f" flow {f32(second, 0):.3f} m3/s,"
        f" NPS-1 discharge {f32(second, 4):.1f} bar,"
        f" NPS-2 suction {f32(second, 8):.1f} bar,"
        f" quality_word 0x{second[18]:04x}"
    )
    if not t1 > t0:
        print("modbus: the simulation clock did not advance", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
