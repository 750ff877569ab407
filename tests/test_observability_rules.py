"""Observability as shipped: the Prometheus alert rules, the Grafana dashboard and their provisioning.

- ``promtool check rules`` and ``promtool test rules`` (promtool from Debian's ``prometheus``
  package) on ``deploy/prometheus/alerts.yml`` and its unit tests ``alerts.test.yml``, and
  ``promtool check config`` on ``deploy/prometheus.yml`` (which loads the rules).
- Every metric name used by a rule or by the dashboard (panels, template variable, annotations),
  and every ``label="value"`` matcher, is found on the ``/metrics`` page of a real controller
  service: ``python -m controller.service.main`` with its dispatch server (as ``deploy/config``
  runs it), in lockstep against the real plant process, on loopback.
- The dashboard's limit lines are the limits of ``config/`` (the plant's, the alarms' margins, the
  compute budget), and ``deploy/compose.yaml`` provisions Prometheus with the rules and Grafana with
  the datasource and the dashboard, both images by digest.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path, PurePosixPath

import pytest
import yaml
from prometheus_client.parser import text_string_to_metric_families
from test_service_support import (
    ProcessSet,
    free_port,
    http_get,
    service_toml,
    wait_until,
    write_scenario,
)

from controller.service.config import load_service_config
from controller.service.dispatch.config import load_dispatch_config
from oilline.config import load_plant_config

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
RULES = DEPLOY / "prometheus" / "alerts.yml"
RULE_TESTS = DEPLOY / "prometheus" / "alerts.test.yml"
PROM_CONFIG = DEPLOY / "prometheus.yml"
DASHBOARD = DEPLOY / "grafana" / "dashboards" / "oilpipe.json"
DATASOURCES = DEPLOY / "grafana" / "provisioning" / "datasources" / "prometheus.yaml"
DASHBOARD_PROVIDERS = DEPLOY / "grafana" / "provisioning" / "dashboards" / "oilpipe.yaml"
COMPOSE = DEPLOY / "compose.yaml"

PROMTOOL = shutil.which("promtool")
needs_promtool = pytest.mark.skipif(PROMTOOL is None, reason="needs promtool: apt-get install prometheus")

# What issue 14 asks the rules to watch, by the alert that does it.
ALERTS = {
    "OilpipeStationLocalMode": "station watchdog / stations in local mode",
    "OilpipeFallbackActive": "fallback active",
    "OilpipeCycleOverruns": "cycle overruns",
    "OilpipePlantLinkDown": "plant link down",
    "OilpipeHistorianStalled": "historian stalled",
    "OilpipeSetpointUnreachable": "setpoint unreachable",
}

# PromQL words that are not metric names (functions and aggregations are recognised by their "(").
_KEYWORDS = {"by", "without", "on", "ignoring", "group_left", "group_right", "and", "or", "unless", "bool",
             "offset", "inf", "nan"}


def promtool(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([PROMTOOL, *args], capture_output=True, text=True, timeout=120, cwd=ROOT)


def rules() -> list[dict]:
    doc = yaml.safe_load(RULES.read_text())
    return [r for g in doc["groups"] for r in g["rules"]]


def dashboard() -> dict:
    return json.loads(DASHBOARD.read_text())


def selectors(expr: str) -> list[tuple[str, dict[str, str]]]:
    """``(metric name, {label: value})`` of every selector of a PromQL expression (``=`` matchers only;
    a matcher with a template variable or a regex is left out). AssertionError on a word that is no
    metric of this service (a typo, a function without its parenthesis)."""
    text = re.sub(r"\blabel_values\(\s*([A-Za-z_:][\w:]*)\s*,\s*\w+\s*\)", r"\1", expr)  # Grafana's variable
    found: list[tuple[str, dict[str, str]]] = []
    for m in re.finditer(r"([A-Za-z_:][\w:]*)\s*\{([^}]*)\}", text):
        labels = {k: v for k, op, v in re.findall(r'(\w+)\s*(=~|!~|!=|=)\s*"([^"]*)"', m.group(2))
                  if op == "=" and "$" not in v}
        found.append((m.group(1), labels))
    bare = re.sub(r"\{[^}]*\}", " ", text)  # matchers
    bare = re.sub(r"\[[^\]]*\]", " ", bare)  # ranges
    bare = re.sub(r"\b(by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)", " ", bare)  # grouping labels
    bare = re.sub(r"(?<![\w.])\d+(\.\d+)?([eE][+-]?\d+)?", " ", bare)  # numbers
    for m in re.finditer(r"([A-Za-z_:][\w:]*)(\s*\()?", bare):
        word, call = m.group(1), m.group(2)
        if call or word.lower() in _KEYWORDS:
            continue
        assert word.startswith(("oilpipe_", "process_")), f"{word!r} in {expr!r} is no metric of the service"
        if not any(name == word for name, _ in found):
            found.append((word, {}))
    return found


def dashboard_exprs(dash: dict) -> list[str]:
    out = []

    def walk(panels):
        for p in panels:
            out.extend(t["expr"] for t in p.get("targets", []) if t.get("expr"))
            walk(p.get("panels", []))

    walk(dash["panels"])
    out += [a["expr"] for a in dash["annotations"]["list"] if a.get("expr")]
    for var in dash["templating"]["list"]:
        q = var.get("query")
        out.append(q["query"] if isinstance(q, dict) else q)
    return out


def all_panels(dash: dict) -> list[dict]:
    out = []
    for p in dash["panels"]:
        out.append(p)
        out += p.get("panels", [])
    return out


def panel(dash: dict, title: str) -> dict:
    [p] = [p for p in all_panels(dash) if p["title"] == title]
    return p


def threshold_values(p: dict) -> list[float]:
    return [s["value"] for s in p["fieldConfig"]["defaults"]["thresholds"]["steps"] if s["value"] is not None]


# ---------------------------------------------------------------------------------------------- promtool


@needs_promtool
def test_promtool_check_rules():
    proc = promtool("check", "rules", str(RULES))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert f"SUCCESS: {len(rules())} rules found" in proc.stdout, proc.stdout


@needs_promtool
def test_promtool_test_rules():
    proc = promtool("test", "rules", str(RULE_TESTS))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "SUCCESS" in proc.stdout and "FAILED" not in proc.stdout, proc.stdout


@needs_promtool
def test_promtool_check_config_loads_the_rules():
    proc = promtool("check", "config", str(PROM_CONFIG))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "SUCCESS: 1 rule files found" in proc.stdout, proc.stdout
    assert f"SUCCESS: {len(rules())} rules found" in proc.stdout, proc.stdout


# ---------------------------------------------------------------------------------------------- the rules


def test_every_alert_of_the_issue_with_for_severity_and_annotations():
    rs = rules()
    assert [r["alert"] for r in rs] == list(ALERTS)
    for r in rs:
        assert re.fullmatch(r"\d+[smh]", str(r["for"])), r["alert"]
        assert r["labels"]["severity"] in ("critical", "warning"), r["alert"]
        assert r["annotations"]["summary"].strip() and len(r["annotations"]["description"]) > 80, r["alert"]


def test_every_rule_is_unit_tested_firing_and_not_firing():
    doc = yaml.safe_load(RULE_TESTS.read_text())
    assert doc["rule_files"] == [RULES.name]
    firing: dict[str, int] = {}
    silent: dict[str, int] = {}
    for case in doc["tests"]:
        for t in case["alert_rule_test"]:
            into = firing if t.get("exp_alerts") else silent
            into[t["alertname"]] = into.get(t["alertname"], 0) + 1
            for a in t.get("exp_alerts") or []:  # the whole alert: its severity and both annotations
                assert {"severity"} <= set(a["exp_labels"]) and {"summary", "description"} == set(
                    a["exp_annotations"]), t["alertname"]
    assert set(firing) == set(ALERTS), set(ALERTS) - set(firing)
    assert set(silent) == set(ALERTS), set(ALERTS) - set(silent)


def test_setpoint_unreachable_rule_has_its_metric_where_deployed():
    # oilpipe_dispatch_alarm_active exists only with [dispatch] enabled: the container's config has it on.
    assert load_service_config(DEPLOY / "config" / "service.toml").dispatch.enabled


# ---------------------------------------------------------------------------------------------- dashboard


def test_dashboard_shows_what_it_must_against_the_configured_limits():
    dash = dashboard()
    datasource = yaml.safe_load(DATASOURCES.read_text())["datasources"]
    [ds] = datasource
    assert dash["uid"] and dash["title"]
    for p in all_panels(dash):
        if p["type"] != "row":
            assert p["datasource"]["uid"] == ds["uid"] and p["targets"], p["title"]
            assert all(t["datasource"]["uid"] == ds["uid"] for t in p["targets"]), p["title"]
    used = {name for e in dashboard_exprs(dash) for name, _ in selectors(e)}
    for needed in ("oilpipe_pipeline_flow_cubic_meters_per_second",
                   "oilpipe_pipeline_flow_setpoint_cubic_meters_per_second",
                   "oilpipe_station_discharge_pressure_pascals", "oilpipe_station_suction_pressure_pascals",
                   "oilpipe_station_speed_ratio", "oilpipe_station_speed_command_ratio", "oilpipe_controller_mode",
                   "oilpipe_dispatch_alarm_active", "oilpipe_controller_service_alarms_active",
                   "oilpipe_controller_cycle_duration_seconds_bucket"):
        assert needed in used, needed

    plant = load_plant_config(ROOT / "config" / "pipeline.toml")
    margins = load_dispatch_config(ROOT / "config" / "dispatch.toml").alarms
    lim = plant.limits
    assert threshold_values(panel(dash, "Discharge pressure vs P_max")) == [
        lim.pressure_max_bar - margins.pressure_margin_bar, lim.pressure_max_bar]
    assert threshold_values(panel(dash, "Station differential vs dP max")) == [
        lim.station_dp_max_mpa * 10.0 - margins.dp_margin_bar, lim.station_dp_max_mpa * 10.0]
    [nps2] = [s for s in plant.pipeline.stations if s.suction_pressure_min_bar is not None]
    suction = panel(dash, f"{nps2.name} suction vs its minimum")
    assert threshold_values(suction) == [nps2.suction_pressure_min_bar,
                                         nps2.suction_pressure_min_bar + margins.suction_margin_bar]
    assert all(f'station="{nps2.name}"' in t["expr"] for t in suction["targets"])
    assert {s.speed_min for s in plant.pipeline.stations} | {s.speed_max for s in plant.pipeline.stations} == set(
        threshold_values(panel(dash, "Station speeds")))
    compute_budget = load_service_config(ROOT / "config" / "service.toml").cycle.compute_budget_s
    assert threshold_values(panel(dash, "Cycle time")) == [compute_budget]
    # the limit lines are drawn, in the unit the queries give (bar: pascals / 1e5)
    for title in ("Discharge pressure vs P_max", "Station differential vs dP max", suction["title"]):
        p = panel(dash, title)
        assert p["fieldConfig"]["defaults"]["custom"]["thresholdsStyle"]["mode"] == "line", title
        assert p["fieldConfig"]["defaults"]["unit"] == "pressurebar" and all(
            t["expr"].endswith("/ 1e5") for t in p["targets"]), title


# ---------------------------------------------------------------------------------------------- a real /metrics


@pytest.fixture(scope="module")
def exposition(tmp_path_factory):
    """The parsed ``/metrics`` page of a real service with its dispatch server, after its first cycles."""
    from controller.service.dispatch.security import ensure_server_certificate

    tmp = tmp_path_factory.mktemp("observability")
    procs = ProcessSet(tmp)
    try:
        plant = procs.plant(write_scenario(tmp / "long.toml", "long", 86400.0))
        pki = tmp / "pki"
        ensure_server_certificate(pki / "trusted" / "client.der", tmp / "client_key.pem", "urn:test:client",
                                  "127.0.0.1")  # one trusted client (the trust store refuses to be empty)
        dispatch = tmp / "dispatch.toml"
        dispatch.write_text(
            f'endpoint = "opc.tcp://127.0.0.1:{free_port()}/oilpipe/controller"\n[security]\n'
            f'certificate = "{pki / "cert.der"}"\nprivate_key = "{pki / "key.pem"}"\n'
            f'trusted_dir = "{pki / "trusted"}"\ncrl_dir = "{pki / "crl"}"\nrejected_dir = "{pki / "rejected"}"\n'
            f'users_file = "{pki / "users.toml"}"\n[history]\ndatabase = "{tmp / "dispatch_history.sqlite"}"\n')
        cfg = service_toml(tmp / "service.toml", tmp, plant.modbus_port)
        cfg.write_text(cfg.read_text() + f'\n[dispatch]\nenabled = true\nconfig = "{dispatch}"\n')
        ctl = procs.controller(cfg, "--controller", "mpc")
        port = ctl.info["metrics"]["port"]

        def page():  # the process values and the dispatch alarms are there once a cycle has run
            code, text = http_get(port, "/metrics")
            return text if code == 200 and "\noilpipe_pipeline_flow_cubic_meters_per_second " in text \
                and "\noilpipe_dispatch_alarm_active{" in text else None

        text = wait_until(page, 90, 0.2, "the process values and the dispatch alarms on /metrics")
        yield list(text_string_to_metric_families(text))
    finally:
        procs.close()


def _known(families) -> tuple[set[str], list]:
    names, samples = set(), []
    for fam in families:
        names.add(fam.name)
        if fam.type == "counter":
            names.add(fam.name + "_total")
        for s in fam.samples:
            names.add(s.name)
            samples.append(s)
    return names, samples


def _check(exprs: list[str], families) -> int:
    names, samples = _known(families)
    checked = 0
    for expr in exprs:
        used = selectors(expr)
        for name, labels in used:
            assert name in names, f"{name} (in {expr!r}) is not on the service's /metrics"
            if labels:
                assert any(s.name == name and all(s.labels.get(k) == v for k, v in labels.items())
                           for s in samples), f"no series {name}{labels} on the service's /metrics"
            checked += 1
        # the labels it groups by (and so the legends' {{label}}): on the series of its metrics (instance
        # and job are the scrape's own; a counter with no series yet, e.g. no link failure, cannot tell)
        series = [s for s in samples if s.name in {n for n, _ in used}]
        for group in re.findall(r"\b(?:by|without)\s*\(([^)]*)\)", expr):
            for label in filter(None, (g.strip() for g in group.split(","))):
                if label not in ("instance", "job") and series:
                    assert any(label in s.labels for s in series), f"no series of {expr!r} has the label {label!r}"
    return checked


def test_every_metric_of_the_rules_is_on_the_real_metrics_page(exposition):
    assert _check([r["expr"] for r in rules()], exposition) >= len(ALERTS)


def test_every_metric_of_the_dashboard_is_on_the_real_metrics_page(exposition):
    assert _check(dashboard_exprs(dashboard()), exposition) >= 30


def test_the_name_check_finds_a_wrong_name(exposition):
    # the check itself can fail: a misspelt metric, a label value the service never has, a stray word
    with pytest.raises(AssertionError, match="oilpipe_pipeline_flow_m3_s"):
        _check(["rate(oilpipe_pipeline_flow_m3_s[5m])"], exposition)
    with pytest.raises(AssertionError, match="no series"):
        _check(['oilpipe_station_state{state="on_fire"} == 1'], exposition)
    with pytest.raises(AssertionError, match="no metric of the service"):
        selectors("histogram_quantile(0.99, rate by (le))")
    with pytest.raises(AssertionError, match="has the label 'pump'"):
        _check(["max by (pump) (oilpipe_station_speed_ratio)"], exposition)


# ---------------------------------------------------------------------------------------------- compose


def _mounts(svc: dict) -> dict[PurePosixPath, Path]:
    """Container path -> host path of a compose service's bind mounts (relative to deploy/)."""
    out = {}
    for v in svc.get("volumes", []):
        src, dst = v.split(":")[:2]
        if src.startswith("."):
            out[PurePosixPath(dst)] = (DEPLOY / src).resolve()
    return out


def _host(mounts: dict[PurePosixPath, Path], path: PurePosixPath) -> Path | None:
    """The host file behind a container path, through the bind mounts (the longest mount that holds it)."""
    for dst in sorted(mounts, key=lambda p: len(p.parts), reverse=True):
        if path == dst or dst in path.parents:
            return mounts[dst].joinpath(*path.parts[len(dst.parts):])
    return None


def test_compose_provisions_prometheus_with_the_rules_and_grafana_with_the_dashboard():
    compose = yaml.safe_load(COMPOSE.read_text())
    svcs = compose["services"]
    prom, graf = svcs["prometheus"], svcs["grafana"]
    for svc in (prom, graf):
        assert svc["profiles"] == ["monitoring"]
        assert re.search(r"@sha256:[0-9a-f]{64}$", svc["image"]), svc["image"]
        assert all(p.startswith("127.0.0.1:") for p in svc["ports"]), svc["ports"]  # not published beyond the host

    # Prometheus: its config file, the rule files it names (relative to it) and the controller it scrapes
    pm = _mounts(prom)
    cfg_flag = next(a for a in prom["command"] if a.startswith("--config.file="))
    cfg_path = PurePosixPath(cfg_flag.split("=", 1)[1])
    assert _host(pm, cfg_path) == PROM_CONFIG
    cfg = yaml.safe_load(PROM_CONFIG.read_text())
    rule_hosts = [_host(pm, cfg_path.parent / r) for r in cfg["rule_files"]]
    assert rule_hosts == [RULES]
    targets = [t for sc in cfg["scrape_configs"] for s in sc["static_configs"] for t in s["targets"]]
    port = load_service_config(DEPLOY / "config" / "service.toml").telemetry.port
    assert targets == [f"controller:{port}"] and "controller" in svcs

    # Grafana: provisioning dir -> datasource (this compose's Prometheus) and dashboard provider -> the JSON
    gm = _mounts(graf)
    prov = PurePosixPath(graf["environment"].get("GF_PATHS_PROVISIONING", "/etc/grafana/provisioning"))
    assert _host(gm, prov / "datasources" / DATASOURCES.name) == DATASOURCES
    assert _host(gm, prov / "dashboards" / DASHBOARD_PROVIDERS.name) == DASHBOARD_PROVIDERS
    [ds] = yaml.safe_load(DATASOURCES.read_text())["datasources"]
    assert ds["type"] == "prometheus" and ds["url"] == "http://prometheus:9090"
    assert {s["datasource"]["uid"] for s in all_panels(dashboard()) if "datasource" in s} == {ds["uid"]}
    [provider] = yaml.safe_load(DASHBOARD_PROVIDERS.read_text())["providers"]
    assert provider["type"] == "file"
    assert _host(gm, PurePosixPath(provider["options"]["path"]) / DASHBOARD.name) == DASHBOARD
    home = graf["environment"].get("GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH")
    assert home is None or _host(gm, PurePosixPath(home)) == DASHBOARD
    assert "prometheus" in graf["depends_on"]
    assert set(prom["networks"]) == set(graf["networks"]) == set(svcs["controller"]["networks"])
