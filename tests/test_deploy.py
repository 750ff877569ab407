"""Deployment files: Dockerfile lint, compose and Kubernetes schemas, commands that parse; the kustomization
rendered (ConfigMaps generated from config/, no secret), the NetworkPolicy, probes, images by digest."""

import re
import shlex
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import yaml

from oilpipe.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
K8S = ROOT / "deploy" / "kubernetes"
KUBECTL = shutil.which("kubectl")


def _run(*cmd: str) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT)


def test_dockerfile_passes_hadolint():
    proc = _run(str(BIN / "hadolint"), "Dockerfile")
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_dockerfile_shape():
    text = (ROOT / "Dockerfile").read_text()
    stages = re.findall(r"^FROM\s", text, flags=re.M)
    assert len(stages) >= 2  # multi-stage
    final = text.split("\nFROM ")[-1]
    assert re.search(r"^USER\s+10001", final, flags=re.M)  # non-root
    assert "HEALTHCHECK" in final and "/health" in final
    assert not re.search(r"apt-get|gcc|build-essential", final)  # no build tools in the final image
    # config is mounted, not baked in: config/ goes into the build stage only (the wheel's package data)
    assert not re.search(r"^COPY\s+(--from=\S+\s+)?\S*config", final, flags=re.M)
    assert re.search(r"^ARG PYTHON_IMAGE=python:3\.11-slim-bookworm@sha256:[0-9a-f]{64}$", text, flags=re.M)
    assert 'ENTRYPOINT ["oilpipe"]' in final


def test_compose_validates_against_the_compose_spec():
    proc = _run(str(BIN / "check-jsonschema"), "--builtin-schema", "vendor.compose-spec", "deploy/compose.yaml")
    assert proc.returncode == 0, proc.stdout + proc.stderr


def _kustomize_py(root: Path) -> list[dict]:
    """The kustomization under ``root`` rendered by the few rules it uses (resources, configMapGenerator with
    files and ``behavior: merge``, labels); names without the content hash. For a machine without kubectl."""
    kust = yaml.safe_load((root / "kustomization.yaml").read_text())
    docs: list[dict] = []
    for res in kust.get("resources", []):
        path = (root / res).resolve()
        if path.is_dir():
            docs += _kustomize_py(path)
        else:
            docs += [d for d in yaml.safe_load_all(path.read_text()) if d]
    for gen in kust.get("configMapGenerator", []):
        data = {}
        for f in gen.get("files", []):
            key, _, name = f.rpartition("=") if "=" in f else ("", "", f)
            data[key or Path(name).name] = (root / name).read_text()
        if gen.get("behavior") == "merge":
            cm = next(d for d in docs if d["kind"] == "ConfigMap" and d["metadata"]["name"] == gen["name"])
            cm["data"].update(data)
        else:
            labels = (kust.get("generatorOptions") or {}).get("labels", {})
            docs.append({"apiVersion": "v1", "kind": "ConfigMap",
                         "metadata": {"name": gen["name"], "labels": dict(labels)}, "data": data})
    for block in kust.get("labels", []):
        for d in docs:
            d.setdefault("metadata", {}).setdefault("labels", {}).update(block["pairs"])
    return docs


@pytest.fixture(scope="module")
def rendered() -> list[dict]:
    """``kubectl kustomize deploy/kubernetes`` (kubectl is on this project's machines), else the Python rules."""
    if KUBECTL:
        proc = _run(KUBECTL, "kustomize", str(K8S))
        assert proc.returncode == 0, proc.stderr
        return [d for d in yaml.safe_load_all(proc.stdout) if d]
    return _kustomize_py(K8S)


def _one(docs, kind, prefix=""):
    found = [d for d in docs if d["kind"] == kind and d["metadata"]["name"].startswith(prefix)]
    assert len(found) == 1, (kind, prefix, [d["metadata"]["name"] for d in found])
    return found[0]


def _pod(docs, kind):
    return _one(docs, kind)["spec"]["template"]["spec"]


def test_kubernetes_manifests_validate_strictly(rendered):
    with tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False) as fh:
        yaml.safe_dump_all(rendered, fh)
    try:
        proc = _run(str(BIN / "kubernetes-validate"), "--strict", fh.name)
    finally:
        Path(fh.name).unlink()
    assert proc.returncode == 0, proc.stdout + proc.stderr
    kinds = {d["kind"] for d in rendered}
    assert {"StatefulSet", "Deployment", "Service", "ConfigMap", "NetworkPolicy"} <= kinds
    sts = _one(rendered, "StatefulSet")
    container = sts["spec"]["template"]["spec"]["containers"][0]
    assert {"startupProbe", "readinessProbe", "livenessProbe"} <= set(container)
    assert sts["spec"]["volumeClaimTemplates"]
    assert sts["spec"]["replicas"] == 1
    assert all(d["metadata"]["labels"]["app.kubernetes.io/part-of"] == "oilpipe" for d in rendered)


def test_configmaps_are_generated_from_config(rendered):
    [cfg] = [d for d in rendered if d["kind"] == "ConfigMap"]
    for name in ("pipeline.toml", "controller.toml", "controller-moc.toml", "tags.toml", "plc.toml", "dispatch.toml"):
        assert cfg["data"][name] == (ROOT / "config" / name).read_text(), name
    # the container's service config in place of config/service.toml, the container's dispatch config beside
    assert cfg["data"]["service.toml"] == (ROOT / "deploy" / "config" / "service.toml").read_text()
    assert cfg["data"]["dispatch.container.toml"] == (ROOT / "deploy" / "config" / "dispatch.container.toml").read_text()
    scenarios = {p.name: p.read_text() for p in (ROOT / "config" / "scenarios").glob("*.toml")}
    lines = {p.name: p.read_text() for p in (ROOT / "config" / "lines").glob("*.toml")}
    for name, text in (scenarios | lines).items():  # every built-in scenario and line, as it is
        assert cfg["data"][name] == text, name
    assert not set(scenarios) & set(lines)  # flat keys: no scenario and line share a file name
    assert set(cfg["data"]) == set(scenarios) | set(lines) | {"pipeline.toml", "controller.toml", "controller-moc.toml",
                                                 "tags.toml", "plc.toml", "dispatch.toml", "service.toml",
                                                 "dispatch.container.toml"}
    # each workload mounts the generated name (hashed by kubectl kustomize: a new config rolls the pods) at
    # /etc/oilpipe, every key: the scenarios under scenarios/ (one volume, nothing mounted inside it)
    for kind in ("StatefulSet", "Deployment"):
        pod = _pod(rendered, kind)
        [vol] = [v for v in pod["volumes"] if "configMap" in v]
        assert vol["configMap"]["name"] == cfg["metadata"]["name"], kind
        items = {it["key"]: it["path"] for it in vol["configMap"]["items"]}
        assert set(items) == set(cfg["data"]), kind
        assert all(items[k] == (f"scenarios/{k}" if k in scenarios else f"lines/{k}" if k in lines else k)
                   for k in items), kind
        mounts = {m["mountPath"]: m["name"] for m in pod["containers"][0]["volumeMounts"]}
        assert mounts["/etc/oilpipe"] == vol["name"]
        assert not [m for m in mounts if m.startswith("/etc/oilpipe/")], mounts


def test_the_secret_is_created_by_a_command_not_applied(rendered):
    assert not [d for d in rendered if d["kind"] == "Secret"]  # a re-apply never wipes the real one
    secret_vols = [v for v in _pod(rendered, "StatefulSet")["volumes"] if "secret" in v]
    assert [v["secret"]["secretName"] for v in secret_vols] == ["oilpipe-secrets"]
    doc = (ROOT / "docs" / "deployment.md").read_text()
    assert "kubectl create secret generic oilpipe-secrets" in doc
    assert "kubectl create secret generic oilpipe-secrets" in (K8S / "kustomization.yaml").read_text()


def test_network_policy_lets_only_the_controller_reach_modbus(rendered):
    pols = {d["metadata"]["name"]: d["spec"] for d in rendered if d["kind"] == "NetworkPolicy"}
    plant = pols["oilpipe-plant-modbus"]
    assert plant["podSelector"]["matchLabels"]["app.kubernetes.io/component"] == "plant"
    assert plant["policyTypes"] == ["Ingress"]
    [rule] = plant["ingress"]
    assert [p["port"] for p in rule["ports"]] == [5020]
    [peer] = rule["from"]
    assert set(peer) == {"podSelector"}  # pods of this namespace ...
    assert peer["podSelector"]["matchLabels"]["app.kubernetes.io/component"] == "controller"  # ... the controller
    ctl = pols["oilpipe-controller"]
    assert ctl["podSelector"]["matchLabels"]["app.kubernetes.io/component"] == "controller"
    open_rules = [r for r in ctl["ingress"] if "from" not in r]
    assert [[p["port"] for p in r["ports"]] for r in open_rules] == [[4840]]  # only dispatch from anywhere
    metrics = [r for r in ctl["ingress"] if "from" in r]
    assert [[p["port"] for p in r["ports"]] for r in metrics] == [[9108]]
    assert metrics[0]["from"][0]["podSelector"]["matchLabels"] == {"app.kubernetes.io/name": "prometheus"}
    # every oilpipe workload is selected by one of them
    for kind in ("StatefulSet", "Deployment"):
        labels = _one(rendered, kind)["spec"]["template"]["metadata"]["labels"]
        assert any(all(labels.get(k) == v for k, v in p["podSelector"]["matchLabels"].items())
                   for p in pols.values()), kind


def test_pods_have_no_token_and_start_up_probes(rendered):
    for kind in ("StatefulSet", "Deployment"):
        pod = _pod(rendered, kind)
        assert pod["automountServiceAccountToken"] is False, kind
        c = pod["containers"][0]
        assert "startupProbe" in c and "initialDelaySeconds" not in c["livenessProbe"], kind
        assert c["securityContext"]["readOnlyRootFilesystem"] is True and c["securityContext"]["capabilities"] == {
            "drop": ["ALL"]}


def test_registry_images_by_digest():
    compose = yaml.safe_load((ROOT / "deploy" / "compose.yaml").read_text())
    for name, svc in compose["services"].items():
        image = svc["image"]
        if image.startswith("oilpipe:"):
            assert "build" in svc or any(s.get("build") for s in compose["services"].values())  # built here
        else:
            assert re.search(r"@sha256:[0-9a-f]{64}$", image), (name, image)
    assert "digest" in (ROOT / "docs" / "deployment.md").read_text()


def _resource_files() -> list[Path]:
    kust = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    return [K8S / r for r in kust["resources"] if (K8S / r).is_file()]


def _commands() -> list[list[str]]:
    cmds = []
    compose = yaml.safe_load((ROOT / "deploy" / "compose.yaml").read_text())
    for svc in compose["services"].values():
        if svc.get("image", "").startswith("oilpipe"):
            cmds.append(list(svc["command"]))
    for f in _resource_files():
        for d in yaml.safe_load_all(f.read_text()):
            if d and d["kind"] in ("Deployment", "StatefulSet"):
                cmds.append(list(d["spec"]["template"]["spec"]["containers"][0]["args"]))
    docker_cmd = re.search(r"^CMD\s+(\[.*\])", (ROOT / "Dockerfile").read_text(), flags=re.M)
    cmds.append(yaml.safe_load(docker_cmd.group(1)))
    return cmds


@pytest.mark.parametrize("argv", _commands(), ids=lambda a: shlex.join(a)[:60])
def test_deployed_commands_parse(argv):
    build_parser().parse_args(argv)  # SystemExit (exit code 2) on an unknown option or subcommand


def test_container_configs_validate_and_fit_the_probes(rendered):
    from controller.service.config import load_service_config
    from controller.service.dispatch.config import load_dispatch_config

    shipped = load_service_config(ROOT / "config" / "service.toml").telemetry.port
    svc = load_service_config(ROOT / "deploy" / "config" / "service.toml")
    assert svc.telemetry.host == "0.0.0.0" and svc.telemetry.port == shipped  # what the probes and Prometheus hit
    # the image's HEALTHCHECK, compose, Prometheus and the manifests all use the port config/service.toml listens on
    health = re.search(r"^HEALTHCHECK.*\n.*127\.0\.0\.1:(\d+)/healthz", (ROOT / "Dockerfile").read_text(), re.M)
    assert health and int(health.group(1)) == shipped
    compose = yaml.safe_load((ROOT / "deploy" / "compose.yaml").read_text())
    assert f"127.0.0.1:{shipped}/healthz" in " ".join(compose["services"]["controller"]["healthcheck"]["test"])
    assert f"controller:{shipped}" in (ROOT / "deploy" / "prometheus.yml").read_text()
    ports = {p["name"]: p["containerPort"] for p in _pod(rendered, "StatefulSet")["containers"][0]["ports"]}
    assert ports["http"] == shipped
    assert str(svc.historian.path).startswith("/var/lib/oilpipe/data")  # the volume, not the read-only root
    disp = load_dispatch_config(ROOT / "deploy" / "config" / "dispatch.container.toml")
    assert disp.endpoint.endswith(":4840/oilpipe/controller")
    assert str(disp.security.rejected_dir).startswith("/var/lib/oilpipe/data")  # pki is a read-only secret
