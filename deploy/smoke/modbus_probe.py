"""Smoke probe: read the plant's input registers over Modbus TCP, twice, and check them.

Run inside the oilpipe image (it has pymodbus):  python modbus_probe.py HOST PORT [--heartbeat]
Prints one line with the decoded values; exits 1 when the plant does not answer, a read
fails, or the simulation clock does not advance between the two reads. With --heartbeat it
also watches the supervisory heartbeat (holding register 4) for up to 10 s and fails unless
it changes: proof that a controller is writing to the plant.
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


def heartbeat(client: ModbusTcpClient) -> str:
    """Watch holding register 4 (heartbeat) until it changes; 5-6 are the mode requests."""

    def hr() -> list[int]:
        rr = client.read_holding_registers(0, count=8, device_id=UNIT)
        if rr.isError():
            raise RuntimeError(f"read_holding_registers failed: {rr}")
        return list(rr.registers)

    first = hr()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        time.sleep(0.5)
        now = hr()
        if now[4] != first[4]:
            return (
                f"controller heartbeat {first[4]} -> {now[4]},"
                f" mode requests NPS-1 {now[5]} NPS-2 {now[6]} (1 = remote)"
            )
    raise RuntimeError(f"heartbeat stayed at {first[4]} for 10 s: no controller writes")


def main(argv: list[str]) -> int:
    args = [a for a in argv[1:] if not a.startswith("--")]
    want_heartbeat = "--heartbeat" in argv[1:]
    host = args[0] if args else "127.0.0.1"
    port = int(args[1]) if len(args) > 1 else 5020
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
        beat = heartbeat(client) if want_heartbeat else ""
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
    if beat:
        print(beat)
    if not t1 > t0:
        print("modbus: the simulation clock did not advance", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
