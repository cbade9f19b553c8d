"""``mocapd warm``: compile the fitting kernels into numba's disk cache now (once per machine
and install), so that no later run pays for it: the daemon's first frame, ``mocapd fit``,
replay and the tests then load them in about a second."""

from __future__ import annotations

import sys
import time


def add_arguments(p) -> None:
    p.add_argument("--config", "-c", metavar="FILE", default=None,
                   help="config TOML whose [fitting] section says what to compile "
                        "(default: the shipped config/default.toml)")  # fmt: skip
    p.add_argument("--all", action="store_true",
                   help="both solvers (lm and adam), not only the configured one")


def main(args) -> int:
    from mocapd.daemon.config import load_config
    from mocapd.daemon.errors import MocapError

    try:
        fcfg = load_config(args.config).fitting
    except MocapError as e:
        print(f"mocapd warm: {e}", file=sys.stderr)
        return 2
    from mocapd.fitting import load_body_model
    from mocapd.fitting._jit import cache_location
    from mocapd.fitting.refine import Refiner
    from mocapd.fitting.streaming import StreamingFitter

    where = cache_location()
    print(f"numba cache: {where}")
    t0 = time.perf_counter()
    try:
        body = load_body_model(fcfg.body)
    except MocapError as e:
        print(f"mocapd warm: {e}", file=sys.stderr)
        return 2
    t1 = time.perf_counter()
    f = StreamingFitter(body, fcfg, compile="wait")
    what = f"KAMA, {fcfg.solver}" + (", shape information" if fcfg.fit_shape else "")
    if args.all:
        Refiner(body, kin=f.kama.kin, fit_shape=True, warm="all")
        Refiner(body, kin=f.kama.kin, fit_shape=False, warm="all")
        what = "KAMA, lm, adam, shape information"
    dt = time.perf_counter() - t1
    print(f"fitting kernels ({what}) ready in {dt:.1f} s "
          f"(body model {t1 - t0:.1f} s; a second run loads them from the cache)")  # fmt: skip
    return 0
