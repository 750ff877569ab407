"""``oilpipe bench``: run the committed benchmark scripts in bench/ and print their figures.

The figures of the latest run, with the machine, are kept in docs/performance.md.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

__all__ = ["add_arguments", "run", "bench_scripts"]

BENCH_DIR = Path(__file__).resolve().parents[1] / "bench"


def bench_scripts() -> dict[str, Path]:
    return {p.stem.removeprefix("bench_"): p for p in sorted(BENCH_DIR.glob("bench_*.py"))}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("names", nargs="*", help=f"benchmarks to run (default: all): {', '.join(bench_scripts())}")
    parser.add_argument("--list", action="store_true", help="list the benchmarks and exit")


def run(args: argparse.Namespace) -> int:
    scripts = bench_scripts()
    if args.list:
        for name, path in scripts.items():
            doc = path.read_text().split('"""')[1].strip().splitlines()[0] if '"""' in path.read_text() else ""
            print(f"{name:12s} {doc}")
        return 0
    unknown = [n for n in args.names if n not in scripts]
    if unknown:
        print(f"oilpipe bench: unknown benchmark(s) {unknown}; available: {', '.join(scripts)}", file=sys.stderr)
        return 2
    rc = 0
    for name in args.names or list(scripts):
        print(f"== {name}", flush=True)
        rc |= subprocess.call([sys.executable, str(scripts[name])])
    return rc
