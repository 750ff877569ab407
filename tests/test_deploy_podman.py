"""The Kubernetes manifests as shipped, rendered by kustomize, run under `podman kube play`: the plant and
the controller as two pods on podman's bridge network, checked with the smoke test's probes.

First `deploy/smoke.sh` builds the image on its local base (no registry here) and runs its own checks.
Then the rendered manifests are played, changed only where podman 4.3 (Debian bookworm) cannot do
what Kubernetes does, each change named here:

- ``StatefulSet`` is not a kind podman 4.3 plays (it is skipped without a word): its pod template runs
  as a ``Deployment``, its ``volumeClaimTemplates`` as a ``PersistentVolumeClaim`` (a podman volume);
- a ``secret`` volume with ``items`` crashes podman 4.3 (nil dereference in ``VolumeFromSecret``): the
  same files, laid out as the items say, come from a host directory;
- podman 4.3 does not create the subdirectory of a ConfigMap item's path (``scenarios/paper.toml``):
  the volume is created first with ``scenarios/`` and ``lines/`` in it;
- there are no Services (no cluster DNS): the controller's pod gets ``hostAliases`` ``plant`` -> the
  plant pod's address; NetworkPolicies are not enforced by podman (their content is checked in
  tests/test_deploy.py), nor are probes run on a machine without systemd (the test probes instead).

Needs root, podman, runc and debootstrap (``.ci/run`` installs them), and Debian's mirror and PyPI for
the first image build; without podman it is skipped with the install command as the reason.
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import pytest
import yaml
from shipped_support import ROOT

NEEDS = ("podman", "runc", "debootstrap")
pytestmark = pytest.mark.skipif(
    os.geteuid() != 0 or not all(shutil.which(t) for t in NEEDS),
    reason="needs root and podman: apt-get install podman runc debootstrap",
)
IMAGE = "localhost/oilpipe:0.1.0"
K8S = ROOT / "deploy" / "kubernetes"


class Podman:
    def __init__(self, work: Path):
        conf = work / "containers.conf"
        conf.write_text('[containers]\ndefault_ulimits = ["nofile=4096:4096", "nproc=4096:4096"]\n'
                        '[engine]\nruntime = "runc"\ncgroup_manager = "cgroupfs"\nevents_logger = "file"\n')
        self.env = dict(os.environ, CONTAINERS_CONF=str(conf))
        self.opts: list[str] = []
        if self.run("info", check=False).returncode != 0:  # as deploy/smoke.sh: vfs in a store of its own
            self.opts = ["--storage-driver", "vfs", "--root", "/var/lib/containers/storage-vfs"]

    def run(self, *args: str, check: bool = True, timeout: float = 180) -> subprocess.CompletedProcess:
        proc = subprocess.run(["podman", *self.opts, *args], capture_output=True, text=True, env=self.env,
                              timeout=timeout)
        if check and proc.returncode != 0:
            raise AssertionError(f"podman {' '.join(args[:3])}: {proc.stderr[-3000:]}")
        return proc


def _render() -> list[dict]:
    if shutil.which("kubectl"):
        out = subprocess.run(["kubectl", "kustomize", str(K8S)], capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        return [d for d in yaml.safe_load_all(out.stdout) if d]
    from test_deploy import _kustomize_py

    return _kustomize_py(K8S)


def _as_podman_plays(docs: list[dict], pki: Path, secrets: dict[str, bytes]) -> tuple[list[dict], list[dict], dict]:
    """(plant documents, controller documents, the ConfigMap), changed as the module docstring says."""
    [cm] = [d for d in docs if d["kind"] == "ConfigMap"]
    plant = [d for d in docs if d["kind"] == "Deployment"]
    [sts] = [d for d in docs if d["kind"] == "StatefulSet"]
    ctl = {"apiVersion": "apps/v1", "kind": "Deployment", "metadata": sts["metadata"],
           "spec": {"replicas": 1, "selector": sts["spec"]["selector"],
                    "template": copy.deepcopy(sts["spec"]["template"])}}
    extra = []
    pod = ctl["spec"]["template"]["spec"]
    for t in sts["spec"]["volumeClaimTemplates"]:
        claim = f"oilpipe-test-{t['metadata']['name']}"
        extra.append({"apiVersion": "v1", "kind": "PersistentVolumeClaim", "metadata": {"name": claim},
                      "spec": t["spec"]})
        pod["volumes"].append({"name": t["metadata"]["name"], "persistentVolumeClaim": {"claimName": claim}})
    for v in pod["volumes"]:
        if "secret" in v:
            for item in v["secret"]["items"]:
                target = pki / item["path"]
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_bytes(secrets[item["key"]])
            v.pop("secret")
            v["hostPath"] = {"path": str(pki), "type": "Directory"}
    return plant, [*extra, ctl], cm


def _secret_files() -> dict[str, bytes]:
    """What the documented `kubectl create secret generic oilpipe-secrets` takes: users, server and client certs."""
    from asyncua.crypto import cert_gen
    from cryptography import x509
    from cryptography.hazmat.primitives.serialization import Encoding
    from cryptography.x509.oid import ExtendedKeyUsageOID

    from controller.service.dispatch.users import UserRecord, hash_password, write_users

    def cert(cn: str, uri: str, ekus) -> tuple[bytes, bytes]:
        key = cert_gen.generate_private_key()
        c = cert_gen.generate_self_signed_app_certificate(
            key, cn, {}, [x509.UniformResourceIdentifier(uri), x509.DNSName("localhost")], extended=ekus, days=2)
        return c.public_bytes(Encoding.DER), cert_gen.dump_private_key_as_pem(key)

    server_cert, server_key = cert("oilpipe-controller", "urn:oilpipe:controller:dispatch",
                                   [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH])
    client_cert, _ = cert("operator", "urn:oilpipe:test:operator", [ExtendedKeyUsageOID.CLIENT_AUTH])
    with tempfile.TemporaryDirectory() as tmp:
        users = Path(tmp) / "users.toml"
        write_users(users, {"alice": UserRecord("alice", "operator", hash_password("alice-password-1"))})
        return {"users.toml": users.read_bytes(), "server_cert.der": server_cert, "server_key.pem": server_key,
                "operator-client.der": client_cert}


def _wait_log(pm: Podman, container: str, text: str, timeout_s: float = 120) -> str:
    deadline = time.monotonic() + timeout_s
    while True:
        logs = pm.run("logs", container, check=False)
        out = logs.stdout + logs.stderr
        if text in out:
            return out
        state = pm.run("inspect", "--format", "{{.State.Status}}", container, check=False).stdout.strip()
        if state not in ("running", "created", "configured", "initialized") or time.monotonic() > deadline:
            raise AssertionError(f"{container} ({state}): no {text!r} in its log:\n{out[-3000:]}")
        time.sleep(0.5)


def _probe(pm: Podman, pod: str, *args: str) -> str:
    """A smoke probe in a throwaway container of ``pod`` (its network namespace: 127.0.0.1 is the pod)."""
    proc = pm.run("run", "--rm", "--pull=never", "--pod", pod, "--read-only", "--cap-drop", "ALL",
                  "-v", f"{ROOT / 'deploy' / 'smoke'}:/smoke:ro", "--entrypoint", "python", IMAGE, *args,
                  check=False)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return proc.stdout


def test_rendered_manifests_run_under_podman_kube_play(tmp_path):
    smoke = subprocess.run(["bash", str(ROOT / "deploy" / "smoke.sh")], capture_output=True, text=True,
                           timeout=1800, env=dict(os.environ, OILPIPE_SMOKE_LOG_DIR=str(tmp_path / "smoke")))
    assert smoke.returncode == 0 and "== RESULT: PASS ==" in smoke.stdout, smoke.stdout[-4000:] + smoke.stderr[-3000:]

    pm = Podman(tmp_path)
    pki = tmp_path / "pki"
    plant_docs, ctl_docs, cm = _as_podman_plays(_render(), pki, _secret_files())
    subprocess.run(["chown", "-R", "10001:10001", str(pki)], check=True)
    (pki / "server_key.pem").chmod(0o600)
    volume = cm["metadata"]["name"]
    pods = [f"{d['metadata']['name']}-pod-0" for d in plant_docs + ctl_docs if d["kind"] == "Deployment"]
    claims = [d["metadata"]["name"] for d in ctl_docs if d["kind"] == "PersistentVolumeClaim"]

    def clean() -> None:
        pm.run("pod", "rm", "-f", "--ignore", *pods, check=False)
        pm.run("volume", "rm", "-f", volume, *claims, check=False)

    clean()
    try:
        pm.run("volume", "create", volume)
        mount = Path(pm.run("volume", "inspect", "--format", "{{.Mountpoint}}", volume).stdout.strip())
        for sub in ("scenarios", "lines"):  # the items' subdirectories (podman 4.3 creates none)
            (mount / sub).mkdir()
        (tmp_path / "plant.yaml").write_text(yaml.safe_dump_all([cm, *plant_docs]))
        pm.run("kube", "play", str(tmp_path / "plant.yaml"))
        plant_pod, ctl_pod = pods
        plant_ctr = f"{plant_pod}-plant"
        ready = json.loads(next(ln for ln in _wait_log(pm, plant_ctr, '"event": "ready"').splitlines()
                                if '"event": "ready"' in ln))
        assert ready["modbus"] == {"host": "0.0.0.0", "port": 5020} and ready["scenario"] == "paper"
        assert ready["allowed_writers"] == ["10.0.0.0/8"]
        infra = pm.run("pod", "inspect", "--format", "{{.InfraContainerID}}", plant_pod).stdout.strip()
        ip = pm.run("inspect", "--format", "{{range .NetworkSettings.Networks}}{{.IPAddress}}{{end}}",
                    infra).stdout.strip()
        assert ip, "the plant pod has no address on podman's network"
        for d in ctl_docs:
            if d["kind"] == "Deployment":
                d["spec"]["template"]["spec"]["hostAliases"] = [{"ip": ip, "hostnames": ["plant"]}]
        (tmp_path / "controller.yaml").write_text(yaml.safe_dump_all(ctl_docs))
        (tmp_path / "configmap.yaml").write_text(yaml.safe_dump(cm))
        pm.run("kube", "play", "--configmap", str(tmp_path / "configmap.yaml"), str(tmp_path / "controller.yaml"))
        ctl_ctr = f"{ctl_pod}-controller"
        _wait_log(pm, ctl_ctr, "dispatch server up")

        # The smoke test's checks against the two pods.
        out = _probe(pm, plant_pod, "/smoke/modbus_probe.py", "127.0.0.1", "5020", "--heartbeat")
        assert "31 input registers" in out and "controller heartbeat" in out, out  # the controller's writes arrive
        out = _probe(pm, ctl_pod, "/smoke/http_probe.py", "http://127.0.0.1:9108", "/healthz", "/readyz", "?/metrics")
        assert "GET /healthz -> 200" in out and "GET /readyz -> 200" in out, out
        assert '"link_up": true' in out
        for ctr in (plant_ctr, ctl_ctr):
            assert pm.run("exec", ctr, "id", "-u").stdout.strip() == "10001"
            assert pm.run("inspect", "--format", "{{.HostConfig.ReadonlyRootfs}}", ctr).stdout.strip() == "true"
            assert pm.run("inspect", "--format", "{{.State.Status}}", ctr).stdout.strip() == "running"
        listed = pm.run("exec", ctl_ctr, "oilpipe", "scenarios").stdout
        assert "paper" in listed and "pump-trip" in listed  # the ConfigMap's scenarios/ items
    finally:
        for ctr in (f"{p}-{c}" for p, c in zip(pods, ("plant", "controller"), strict=True)):
            logs = pm.run("logs", ctr, check=False)
            (tmp_path / f"{ctr}.log").write_text(logs.stdout + logs.stderr)
        clean()
