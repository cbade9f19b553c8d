"""``mocapd bench [NAME...]``: run the benchmarks in bench/ (each a script printing its table)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from mocapd.daemon.errors import MocapError


def bench_dir() -> Path:
    """bench/ of the source checkout (benchmarks are not installed with the package)."""
    here = Path(__file__).resolve().parent.parent / "bench"
    if not here.is_dir():
        raise MocapError(f"no bench/ folder next to the package ({here}): run from a source checkout")
    return here


def add_arguments(p) -> None:
    p.add_argument("names", nargs="*", metavar="NAME", help="benchmarks to run (file stems; default: all)")
    p.add_argument("--list", action="store_true", help="list the benchmarks and exit")


def main(args) -> int:
    d = bench_dir()
    scripts = sorted(p for p in d.glob("*.py") if not p.name.startswith("_"))
    if args.list:
        for s in scripts:
            print(s.stem)
        return 0
    if args.names:
        unknown = set(args.names) - {s.stem for s in scripts}
        if unknown:
            raise MocapError(f"unknown benchmark(s) {sorted(unknown)}; known: {[s.stem for s in scripts]}")
        scripts = [s for s in scripts if s.stem in args.names]
    rc = 0
    for s in scripts:
        print(f"== {s.name}", flush=True)
        r = subprocess.run([sys.executable, str(s)])
        rc = rc or r.returncode
    return rc
