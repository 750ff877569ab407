"""Service configuration, command line, the deadline tick and the metrics page (no plant needed)."""

from __future__ import annotations

import asyncio
import subprocess
import sys

import pytest

from controller.modes import Mode
from controller.service.config import ServiceConfig, load_service_config
from controller.service.cycle import DeadlineTicker
from controller.service.telemetry import ServiceMetrics
from oilline.config import ConfigError, default_config_dir
from oilpipe.cli import build_parser

ROOT = default_config_dir().parent


def test_shipped_service_toml_is_the_defaults():
    cfg = load_service_config(default_config_dir() / "service.toml")
    assert cfg == ServiceConfig()
    assert cfg.plant.timeout_s * (cfg.plant.retries + 1) < cfg.cycle.cycle_s / 2  # far from pymodbus' 12 s


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("[plant]\ntimeout = 0.5\n", "plant.timeout"),  # misspelt key
        ("[plant]\ntimeout_s = 10.0\n", "plant.timeout_s = 10.0"),
        ("[plant]\nreconnect_min_s = 20.0\nreconnect_max_s = 5.0\n", "reconnect_min_s (20.0) must not exceed"),
        ('io = "profibus"\n', "io = 'profibus'"),
        ("[cycle]\ncompute_budget_s = 2.5\n", "must be shorter than the wall period"),
        ("[cycle]\ncycle_s = 0.0\n", "cycle.cycle_s = 0.0"),
        ("[plant]\ntimeout_s = 2.0\n", "must fit in the wall period 2 s"),
    ],
)
def test_bad_config_names_the_field(tmp_path, text, expected):
    path = tmp_path / "service.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_service_config(path)
    assert expected in str(err.value)
    assert str(path) in str(err.value)


def test_timeout_error_states_the_allowed_range(tmp_path):
    path = tmp_path / "service.toml"
    path.write_text("[plant]\ntimeout_s = 10.0\n")
    with pytest.raises(ConfigError, match=r"plant\.timeout_s = 10\.0: .*\(allowed: le 5\.0\)"):
        load_service_config(path)


def test_overrides_are_validated_like_the_file():
    cfg = load_service_config(None, {"cycle.lockstep": True, "plant.port": 1502, "io": "opcua"})
    assert (cfg.cycle.lockstep, cfg.plant.port, cfg.io) == (True, 1502, "opcua")
    with pytest.raises(ConfigError, match="plant.port"):
        load_service_config(None, {"plant.port": 70000})
    with pytest.raises(ValueError, match="frozen"):
        cfg.plant.port = 1
    assert ServiceConfig(cycle={"lockstep": True, "compute_budget_s": 5.0}).cycle.compute_budget_s == 5.0


def test_controller_command_is_registered_and_rejects_a_bad_config(tmp_path):
    parser = build_parser()
    args = parser.parse_args(["controller", "--config", "x.toml", "--lockstep", "--io", "opcua"])
    assert args.command == "controller" and args.lockstep is True and args.io == "opcua"
    bad = tmp_path / "bad.toml"
    bad.write_text("[historian]\nsynchronous = \"sometimes\"\n")
    out = subprocess.run([sys.executable, "-m", "oilpipe.cli", "controller", "--config", str(bad)],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 2
    assert "historian.synchronous" in out.stderr
    out = subprocess.run([sys.executable, "-m", "controller.service.main", "--config", str(bad)],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 2 and "historian.synchronous" in out.stderr


_REAL_SLEEP = asyncio.sleep


class FakeClock:
    """A monotonic clock that moves only when the code under test sleeps or the test says so."""

    def __init__(self, t0: float = 100.0):
        self.now = t0

    def __call__(self) -> float:
        return self.now

    def work(self, seconds: float) -> None:
        self.now += seconds

    async def sleep(self, seconds: float) -> None:
        self.now += max(seconds, 0.0)
        await _REAL_SLEEP(0)  # still a suspension point, as the real sleep is


def test_deadline_ticker_does_not_drift_and_skips_missed_ticks(monkeypatch):
    """On an injected clock: the grid, the skip of missed ticks and the overrun verdicts exactly."""
    period = 0.05
    clock = FakeClock()
    monkeypatch.setattr("controller.service.cycle.asyncio.sleep", clock.sleep)

    async def run():
        ticker = DeadlineTicker(period, clock=clock)
        starts, lags, overruns = [], [], []
        for k in range(25):
            lag, over = await ticker.wait()
            starts.append(clock())
            lags.append(lag)
            overruns.append(over)
            clock.work(0.01)  # work inside the cycle: must not shift the grid
            if k == 10:
                clock.work(0.16)  # one long cycle: the next start is late, then back on the grid
        return ticker, starts, lags, overruns

    ticker, starts, lags, overruns = asyncio.run(run())
    t0 = ticker.t0
    assert t0 == 100.0
    grid = [round((s - t0) / period) for s in starts]
    # Every start is on a grid point (j increases), never before it; only the one after the long cycle is late.
    assert all(s >= t0 + j * period - 1e-12 for s, j in zip(starts, grid, strict=True))
    late = [k for k, lag in enumerate(lags) if lag > 1e-9]
    assert late == [11] and overruns == [k == 11 for k in range(25)]
    # The long cycle ended 0.17 s after its start, 0.12 s past the next deadline: 2 ticks skipped whole, and
    # the start counted 0.02 s late against the grid point it took.
    assert ticker.skipped == 2 and lags[11] == pytest.approx(0.17 - period - 2 * period, abs=1e-9)
    assert grid == list(range(11)) + [j + 2 for j in range(11, 25)]  # 25 starts over the grid with the skipped ticks
    assert starts[-1] - t0 == pytest.approx(grid[-1] * period, abs=1e-9)  # no accumulated drift
    assert ticker.overruns == 1


def test_metrics_page_has_the_figures():
    m = ServiceMetrics()
    m.cycles, m.overruns, m.fallback_entries, m.mode, m.link_up = 12, 2, 1, str(Mode.FALLBACK), True
    m.fallback_kind = "hold"
    m.link_failures = {"timeout": 3}
    for v in (0.010, 0.012, 0.011):
        m.observe(v, v / 2, 0.001)
    text = m.render()
    assert "oilpipe_controller_cycles_total 12" in text
    assert "oilpipe_controller_overruns_total 2" in text
    assert "oilpipe_controller_fallback_total 1" in text
    assert 'oilpipe_controller_mode{mode="Fallback"} 1' in text
    assert 'oilpipe_controller_mode{mode="Auto"} 0' in text
    assert 'oilpipe_controller_fallback_active{kind="hold"} 1' in text
    assert 'oilpipe_controller_link_failures_total{category="timeout"} 3' in text
    # Histograms with cumulative buckets (prometheus_client's exposition, parsed by its own parser).
    from prometheus_client.parser import text_string_to_metric_families

    families = {f.name: f for f in text_string_to_metric_families(text)}
    cycle = families["oilpipe_controller_cycle_duration_seconds"]
    assert cycle.type == "histogram"
    buckets = {s.labels["le"]: s.value for s in cycle.samples if s.name.endswith("_bucket")}
    assert buckets["0.01"] == 1 and buckets["0.025"] == 3 and buckets["+Inf"] == 3  # 0.010 <= 0.01 < 0.011, 0.012
    assert list(buckets.values()) == sorted(buckets.values())  # cumulative
    jitter = families["oilpipe_controller_start_jitter_seconds"]
    assert {s.labels.get("le"): s.value for s in jitter.samples if s.name.endswith("_bucket")}["0.001"] == 3
    assert families["oilpipe_controller_cycles"].type == "counter"
    build = families["oilpipe_build_info"].samples[0]  # an info metric: a gauge of 1 in the text format
    assert build.value == 1 and build.labels["version"] == __import__("importlib.metadata").metadata.version("oilpipe")
    # Names follow the Prometheus conventions: base units, _total counters, no summaries.
    for f in families.values():
        assert f.type in ("counter", "gauge", "histogram"), f.name
        assert not any(u in f.name for u in ("_ms", "_milliseconds", "_bar", "_mib")), f.name


def test_warm_restart_state_round_trip_and_age(tmp_path):
    from controller.core import ControlCore
    from controller.service.persist import capture_state, load_state, save_state
    from controller.settings import ControllerSettings
    from oilline.config import PlantConfig

    core = ControlCore(PlantConfig(), ControllerSettings(), 2.0, 0.6, operating="pid")
    core.take_over((0.8, 0.55), (True, True), Mode.AUTO, 10.0)
    path = tmp_path / "state.json"
    save_state(path, capture_state(core, 10.0, heartbeat=4711))
    state, why = load_state(path, max_age_s=60.0, operating="pid")
    assert state is not None and "old" in why
    assert (state["mode"], state["heartbeat"], state["setpoint_m3_s"], state["applied"]) == ("Auto", 4711, 0.6,
                                                                                               [0.8, 0.55])
    assert load_state(path, 60.0, "pid", now_wall=state["saved_wall"] + 61.0)[0] is None  # too old
    assert load_state(path, 60.0, "mpc")[0] is None  # written for another controller
    path.write_text("{not json")
    state, why = load_state(path, 60.0, "pid")
    assert state is None and "unreadable" in why
    assert not list(tmp_path.glob("*.tmp"))  # the atomic write leaves no temporary file


def test_operator_requests_reach_the_event_log_with_the_user(tmp_path):
    from controller.service.handle import RequestRefused
    from controller.service.historian import read_events
    from controller.service.main import ControllerService

    cfg = load_service_config(None, {"historian.path": str(tmp_path / "h.sqlite"), "telemetry.port": 0,
                                     "control.operating_controller": "pid", "state.enabled": False})

    async def run():
        service = ControllerService(cfg)
        await service.start()
        with pytest.raises(RequestRefused):
            service.handle.request("auto", "alice")  # not allowed while Stopped
        service.handle.set_setpoint(0.6, "bob")
        await service.close()

    asyncio.run(run())
    events = read_events(tmp_path / "h.sqlite", "operator_write")
    assert [(e["user"], e["data"]["action"], e["data"]["accepted"]) for e in events] == [
        ("alice", "command", False), ("bob", "setpoint", True)]
