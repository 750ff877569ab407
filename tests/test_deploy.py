"""Deployment files: Dockerfile lint, compose and Kubernetes schemas, commands that parse."""

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from oilpipe.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
K8S = ROOT / "deploy" / "kubernetes"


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
    assert not re.search(r"^COPY\s+config", text, flags=re.M)  # config is mounted, not baked in
    assert 'ENTRYPOINT ["oilpipe"]' in final


def test_compose_validates_against_the_compose_spec():
    proc = _run(str(BIN / "check-jsonschema"), "--builtin-schema", "vendor.compose-spec", "deploy/compose.yaml")
    assert proc.returncode == 0, proc.stdout + proc.stderr


def _resource_files() -> list[Path]:
    kust = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    return [K8S / r for r in kust["resources"]]


def test_kubernetes_manifests_validate_strictly():
    files = _resource_files()
    assert all(f.exists() for f in files)
    proc = _run(str(BIN / "kubernetes-validate"), "--strict", *map(str, files))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    kinds = {d["kind"] for f in files for d in yaml.safe_load_all(f.read_text()) if d}
    assert {"StatefulSet", "Service", "ConfigMap", "Secret"} <= kinds
    sts = next(d for f in files for d in yaml.safe_load_all(f.read_text()) if d and d["kind"] == "StatefulSet")
    container = sts["spec"]["template"]["spec"]["containers"][0]
    assert "readinessProbe" in container and "livenessProbe" in container
    assert sts["spec"]["volumeClaimTemplates"]
    assert sts["spec"]["replicas"] == 1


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


def test_container_configs_validate_and_fit_the_probes():
    from controller.service.config import load_service_config
    from controller.service.dispatch_config import load_dispatch_config

    svc = load_service_config(ROOT / "deploy" / "config" / "service.toml")
    assert svc.telemetry.host == "0.0.0.0" and svc.telemetry.port == 9100  # what the probes and Prometheus hit
    assert str(svc.historian.path).startswith("/var/lib/oilpipe/data")  # the volume, not the read-only root
    disp = load_dispatch_config(ROOT / "deploy" / "config" / "dispatch.container.toml")
    assert disp.endpoint.endswith(":4840/oilpipe/controller")
    assert str(disp.security.rejected_dir).startswith("/var/lib/oilpipe/data")  # pki is a read-only secret
    assert "9100/healthz" in (ROOT / "Dockerfile").read_text()
