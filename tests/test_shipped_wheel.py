"""The package as a user installs it: a wheel built from this tree, installed (not editable) into a fresh
venv, run from a directory outside the repository with no OILPIPE_CONFIG_DIR. The config defaults and
the built-in scenarios come with the package. The wheel goes in without its dependencies: they come from
the test's own environment by a path entry after the venv's site-packages (not the editable install: a
path entry's .pth files are not run), so the test checks the package and not PyPI's files again."""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

from shipped_support import ROOT


def _run(argv, cwd, env, timeout=900) -> subprocess.CompletedProcess:
    return subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def test_an_installed_wheel_works_without_the_repository(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("OILPIPE_CONFIG_DIR", "PYTHONPATH", "VIRTUAL_ENV")}
    dist = tmp_path / "dist"
    built = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-w", str(dist),
                  str(ROOT)], tmp_path, env)
    assert built.returncode == 0, built.stdout[-3000:] + built.stderr[-3000:]
    [wheel] = dist.glob("oilpipe-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = {f"oilline/defaults/{p.relative_to(ROOT / 'config')}" for p in (ROOT / "config").rglob("*.toml")}
    assert shipped <= names, sorted(shipped - names)
    assert "oilline/defaults/scenarios/paper.toml" in names and not any(n.startswith("bench/") for n in names)

    venv = tmp_path / "venv"
    assert _run([sys.executable, "-m", "venv", str(venv)], tmp_path, env).returncode == 0
    py = venv / "bin" / "python"
    inst = _run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--disable-pip-version-check", str(wheel)],
                tmp_path, env)
    assert inst.returncode == 0, inst.stdout[-3000:] + inst.stderr[-3000:]
    site = _run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], tmp_path, env)
    deps = sysconfig.get_paths()["purelib"]  # this environment's: numpy, asyncua, ... (and the editable oilpipe,
    (Path(site.stdout.strip()) / "zz_test_deps.pth").write_text(deps + "\n")  # whose finder is not run from here)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    oilpipe = str(venv / "bin" / "oilpipe")

    where = _run([str(py), "-c", "import oilline.config as c; print(c.default_config_dir(), c.__file__)"],
                 elsewhere, env)
    assert where.returncode == 0 and "defaults" in where.stdout, where.stdout + where.stderr
    assert all(part.startswith(str(venv)) for part in where.stdout.split()), where.stdout  # not the repository's
    listed = _run([oilpipe, "scenarios"], elsewhere, env)
    assert listed.returncode == 0, listed.stderr
    got = {line.split()[0] for line in listed.stdout.splitlines() if line.strip()}
    assert got == {p.stem for p in (ROOT / "config" / "scenarios").glob("*.toml")}
    version = _run([oilpipe, "--version"], elsewhere, env)
    assert version.returncode == 0 and version.stdout.startswith("oilpipe "), version.stdout + version.stderr
    study = _run([oilpipe, "study", "--scenario", "paper", "--controllers", "pid", "--out", "out"], elsewhere, env)
    assert study.returncode == 0, study.stderr[-3000:]
    assert (elsewhere / "out" / "metrics.json").exists() and (elsewhere / "out" / "report.html").exists()
    assert "pid: IAE" in study.stdout
    bench = _run([oilpipe, "bench"], elsewhere, env)
    assert bench.returncode == 2  # removed: the benchmarks are scripts of the repository (bench/)
