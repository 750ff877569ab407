"""The stations' heartbeat watchdog is a timer on a clock: max(watchdog_cycles cycles, watchdog_min_s).

At 60x real time (the HIL demo's clock) 3 cycles are 0.1 s of wall time, less than a loaded
machine's hiccup; the wall-time floor (``[plc] watchdog_min_s``) keeps a hiccup from taking the
stations to local mode, while a controller that is really gone (hung, killed) still loses them.
In lockstep the watchdog counts cycles alone. Pure tests with an injected clock, then the real
processes: a plant on its clock, the controller started as shipped, hung and killed.
"""

from __future__ import annotations

import signal
import sys

import pytest
from shipped_support import Proc, free_port, read_jsonl, steady_scenario, wait_until

from oilline.config import PlantConfig
from plant_sim.plc import (
    PlcConfig,
    StationCommand,
    StationInputs,
    StationPlcs,
    SupervisorCommands,
    load_plc_config,
)

CFG = PlantConfig()
DT = 2.0


def inputs():
    return (StationInputs(0.8, 1.0, 28.0), StationInputs(0.5, 10.0, 17.0))


def cmds(hb):
    return SupervisorCommands(hb, (StationCommand(True, False, 0.8, True), StationCommand(True, False, 0.5, True)))


def plcs(**kw) -> StationPlcs:
    kw = {"speed_rate_max_per_s": 10.0, "pressure_overrides": False, "watchdog_cycles": 3,
          "watchdog_min_s": 0.5} | kw
    return StationPlcs(PlcConfig(**kw), CFG, (True, True), (0.8, 0.5))


def local(p: StationPlcs) -> bool:
    return all(s.local_mode for s in p.status())


def test_the_shipped_floor():
    plc = load_plc_config()
    assert plc.watchdog_cycles == 3 and plc.watchdog_min_s == 0.5


def test_at_60x_three_stale_cycles_are_not_enough_the_floor_decides():
    p = plcs()
    wall0 = 1000.0
    p.scan_commands(0.0, DT, cmds(1), inputs(), wall0)
    p.take_events()
    period = DT / 60.0  # 1/30 s of wall time per cycle
    k = 0
    while (k + 1) * period < 0.5 - 1e-9:  # stale scans short of the floor: remote
        k += 1
        p.scan_commands(k * DT, DT, cmds(1), inputs(), wall0 + k * period)
        assert not p.watchdog_expired and not local(p), k
    assert k >= 3 and p.heartbeat_age_cycles == k  # well past watchdog_cycles
    k += 1
    p.scan_commands(k * DT, DT, cmds(1), inputs(), wall0 + k * period)  # 0.5 s without a new heartbeat
    assert p.watchdog_expired and local(p)
    events = [(e.kind, e.detail.get("reason")) for e in p.take_events()]
    assert events == [("local_mode", "watchdog"), ("local_mode", "watchdog")]


def test_a_new_heartbeat_restarts_the_timer():
    p = plcs()
    p.scan_commands(0.0, DT, cmds(1), inputs(), 0.0)
    for k, (hb, wall) in enumerate([(1, 0.2), (1, 0.4), (2, 0.45), (2, 0.6), (2, 0.9), (2, 0.94)], start=1):
        p.scan_commands(k * DT, DT, cmds(hb), inputs(), wall)
        assert not local(p), (hb, wall)  # 0.49 s since heartbeat 2 at most
    p.scan_commands(7 * DT, DT, cmds(2), inputs(), 0.95)
    assert local(p)


def test_at_real_time_the_cycles_decide():
    p = plcs()  # 3 cycles = 6 s of wall time, above the 0.5 s floor
    p.scan_commands(0.0, DT, cmds(1), inputs(), 0.0)
    for k in (1, 2):
        p.scan_commands(k * DT, DT, cmds(1), inputs(), k * DT)
        assert not local(p)
    p.scan_commands(3 * DT, DT, cmds(1), inputs(), 3 * DT)
    assert local(p)


def test_without_a_clock_lockstep_counts_cycles_only():
    p = plcs(watchdog_min_s=3600.0)
    p.scan_commands(0.0, DT, cmds(1), inputs())
    for k in (1, 2):
        p.scan_commands(k * DT, DT, cmds(1), inputs())
        assert not local(p)
    p.scan_commands(3 * DT, DT, cmds(1), inputs())
    assert local(p) and p.heartbeat_age_s == float("inf")


def test_the_floor_is_validated():
    with pytest.raises(ValueError, match="watchdog_min_s"):
        PlcConfig(watchdog_min_s=-1.0)


def _watchdog_local(events: list[dict], after: int) -> bool:
    got = [e for e in events[after:] if e.get("kind") == "local_mode" and e["detail"].get("reason") == "watchdog"]
    return {e["station"] for e in got} == {"NPS1", "NPS2"}


def test_a_hung_or_killed_controller_still_loses_the_stations(tmp_path):
    """Plant at 20x (3 cycles = 0.3 s < the 0.5 s floor), the controller as shipped; hang it, then kill it."""
    scale = "20"
    events = tmp_path / "plant-events.jsonl"
    port = free_port()
    plant = Proc([sys.executable, "-m", "oilpipe.cli", "plant", "--port", str(port), "--admin-port", "0",
                  "--scenario", str(steady_scenario(tmp_path / "steady.toml")), "--time-scale", scale,
                  "--event-log", str(events)], cwd=tmp_path)
    ctl = None
    try:
        plant.json_event("ready")
        # The shipped config/service.toml with --time-scale 20: its real-time budgets are scaled.
        ctl = Proc([sys.executable, "-m", "oilpipe.cli", "controller", "--time-scale", scale, "--port", str(port),
                    "--metrics-port", "0", "--historian", str(tmp_path / "historian.sqlite"),
                    "--state", str(tmp_path / "state.json"), "--controller", "pid"], cwd=tmp_path)
        ctl.json_event("ready")
        assert "divided by 20" in ctl.stderr()
        def remote_after(n: int) -> bool:  # both stations went back to remote after event n, and are there
            evs = read_jsonl(events)
            last = {e["station"]: e["kind"] for e in evs if e.get("kind") in ("local_mode", "remote_mode")}
            again = {e["station"] for e in evs[n:] if e.get("kind") == "remote_mode"}
            return again == {"NPS1", "NPS2"} and set(last.values()) == {"remote_mode"}

        # the shipped watchdog is armed at the plant's start: it took the stations to local before the
        # controller came; the controller takes them back
        wait_until(lambda: remote_after(0), 60, what="the controller taking the stations to remote")
        n0 = len(read_jsonl(events))
        ctl.signal(signal.SIGSTOP)  # hung
        wait_until(lambda: _watchdog_local(read_jsonl(events), n0), 60, what="local mode by the watchdog (hung)")
        n_hung = len(read_jsonl(events))
        ctl.signal(signal.SIGCONT)
        wait_until(lambda: remote_after(n_hung), 60, what="the stations back in remote")
        n1 = len(read_jsonl(events))
        ctl.signal(signal.SIGKILL)  # killed
        ctl.wait(10)
        try:
            wait_until(lambda: _watchdog_local(read_jsonl(events), n1), 60, what="local mode by the watchdog (killed)")
        except AssertionError as exc:
            raise AssertionError(f"{exc}; events since the kill: {read_jsonl(events)[n1 - 3:]}") from None
        assert plant.alive
    finally:
        if ctl is not None:
            ctl.close()
        plant.close()
