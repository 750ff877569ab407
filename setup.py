"""Build hook: the defaults of config/ (TOML files and built-in scenarios) become package data.

``config/`` stays the one source in the repository; a wheel carries a copy as ``oilline/defaults/``,
which :func:`oilline.config.default_config_dir` uses when there is neither ``OILPIPE_CONFIG_DIR`` nor a
``config/`` beside the packages (an installed package, outside the repository). Everything else
is in pyproject.toml.
"""

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent


class build_py_with_defaults(build_py):  # noqa: N801 - setuptools' naming
    def run(self):
        super().run()
        src = HERE / "config"
        if not src.is_dir():  # an sdist without config/ cannot carry the defaults
            raise SystemExit("setup.py: config/ is missing: the package's defaults come from it")
        dst = Path(self.build_lib) / "oilline" / "defaults"
        if dst.exists():
            shutil.rmtree(dst)
        for f in sorted(src.rglob("*.toml")):
            target = dst / f.relative_to(src)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(f, target)


setup(cmdclass={"build_py": build_py_with_defaults})
