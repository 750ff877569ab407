"""The layers of docs/architecture.md, as import-linter contracts (pyproject.toml, ``[tool.importlinter]``):
the real tool on the real tree, a tree with the rules broken to show that they bite, and every module of the
controller and the plant placed on one side of its package's rule."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("oilline", "oilpipe", "controller", "plant_sim")
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"
TYPED = ("oilline", "plant_sim", "controller", "oilpipe")
"""The packages mypy checks (pyproject.toml, ``[tool.mypy]``; the modules not yet typed clean are named there)."""


def _contracts() -> dict[str, dict]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    return {c["id"]: c for c in config["contracts"]}


def _lint(cwd: Path) -> subprocess.CompletedProcess:
    # The tree under test first on the path: an installed copy of the packages must not be the one read.
    env = dict(os.environ, PYTHONPATH=str(cwd))
    return subprocess.run([str(LINT_IMPORTS), "--no-cache"], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=120)


def _modules(package: str) -> set[str]:
    """The modules and subpackages right under ``package`` (a path under the root)."""
    files = {p.stem for p in (ROOT / package).glob("*.py") if p.stem != "__init__"}
    subpackages = {p.parent.name for p in (ROOT / package).glob("*/__init__.py")}
    return {f"{package.replace('/', '.')}.{name}" for name in files | subpackages}


def test_the_tree_keeps_every_contract():
    out = _lint(ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    n = len(_contracts())
    assert f"Contracts: {n} kept, 0 broken." in out.stdout, out.stdout


def test_a_climbing_import_and_an_event_loop_in_the_numerics_break_them(tmp_path):
    """An import inside a function counts as much as one at the top: the ground reaching for the study
    in a helper breaks the layers, and asyncio reached from the control core through a module it
    imports breaks the numerics' purity."""
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    with open(tmp_path / "oilline" / "signals.py", "a") as fh:
        fh.write("\n\ndef _helper():\n    from oilpipe.study import run_scenario\n\n    return run_scenario\n")
    with open(tmp_path / "controller" / "split.py", "a") as fh:
        fh.write("\n\ndef _later():\n    import asyncio\n\n    return asyncio\n")
    out = _lint(tmp_path)
    assert out.returncode != 0, out.stdout
    assert f"Contracts: {len(_contracts()) - 2} kept, 2 broken." in out.stdout, out.stdout
    assert "oilline.signals -> oilpipe.study" in out.stdout
    assert "controller.split -> asyncio" in out.stdout
    assert "controller.core -> controller.split" in out.stdout  # found through the module that imports it


def test_every_module_is_placed_by_the_contracts():
    """A new module of the controller or of the plant cannot slip past its package's rule unnamed."""
    c = _contracts()
    numerics = set(c["control-numerics"]["source_modules"])
    assert numerics == _modules("controller") - {"controller.service"}
    assert set(c["control-numerics"]["forbidden_modules"]) == {"controller.service"}
    models = set(c["plant-models"]["source_modules"])
    servers = set(c["plant-models"]["forbidden_modules"])
    assert models.isdisjoint(servers)
    assert models | servers == _modules("plant_sim")
    pure = set(c["pure-numerics"]["source_modules"])
    assert numerics <= pure and "oilline" in pure
    # The plant's event log and input guard write files and read the clock: models, not pure numerics.
    assert models - pure == {"plant_sim.eventlog", "plant_sim.guard"}
    assert c["layers"]["layers"] == ["oilpipe", "controller | plant_sim", "oilline"]
    # The dispatch package: the cycle's side, the OPC UA server's side, and the config both read.
    cycle_side = set(c["dispatch-cycle-side"]["source_modules"])
    server_side = {m for m in c["dispatch-cycle-side"]["forbidden_modules"] if m.startswith("controller.")}
    assert cycle_side.isdisjoint(server_side)
    assert cycle_side | server_side | {"controller.service.dispatch.config"} == _modules("controller/service/dispatch")
    assert set(c["cycle-dispatch-hook"]["forbidden_modules"]) == {"controller.service.dispatch", "asyncua"}


def _mypy(cwd: Path, cache: Path) -> subprocess.CompletedProcess:
    # No PYTHONPATH: mypy reads the packages from the tree it runs in, and follows their imports there.
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return subprocess.run([sys.executable, "-m", "mypy", "--cache-dir", str(cache), *TYPED], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


def test_the_typed_packages_type_check_and_a_type_error_fails_them(tmp_path):
    out = _mypy(ROOT, tmp_path / "cache")
    assert out.returncode == 0, out.stdout + out.stderr
    assert "no issues found in" in out.stdout
    broken = tmp_path / "tree"
    for pkg in TYPED:
        shutil.copytree(ROOT / pkg, broken / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    # A wrong type in the control core is found as well as in the ground.
    with open(broken / "controller" / "split.py", "a") as fh:
        fh.write("\n\ndef _station_count(plant: PlantConfig) -> str:\n    return len(plant.pipeline.stations)\n")
    shutil.copy(ROOT / "pyproject.toml", broken / "pyproject.toml")
    with open(broken / "oilline" / "signals.py", "a") as fh:
        fh.write("\n\ndef _speed_of(name: str) -> float:\n    return name\n")
    out = _mypy(broken, tmp_path / "cache-broken")
    assert out.returncode != 0
    assert 'oilline/signals.py' in out.stdout and "Incompatible return value type" in out.stdout, out.stdout
    assert "controller/split.py" in out.stdout, out.stdout


def test_both_mpc_designs_stand_on_one_base_and_copy_none_of_it():
    """The machinery the lumped and the wave design share lives once, in MpcBase: neither design carries a
    copy of it (they had drifted: one range cache capped, the other growing without bound)."""
    from controller.mpc.adaptive import AdaptiveMpc
    from controller.mpc.base import MpcBase
    from controller.mpc.wave_mpc import WaveMpc

    shared = {"step", "track", "_estimator_fault", "_feasible_range", "_operating_point", "_measured_speeds",
              "_measured_pressures", "_reference_speeds", "_steady_target", "_plausible_viscosity"}
    assert shared <= set(vars(MpcBase))
    for design in (AdaptiveMpc, WaveMpc):
        assert issubclass(design, MpcBase)
        assert shared.isdisjoint(vars(design)), (design.__name__, shared & set(vars(design)))
        hooks = {"_observe", "_plan", "_reinitialise", "_diagnostics", "_flow_estimate"}
        assert hooks <= set(vars(design)), (design.__name__, hooks - set(vars(design)))
