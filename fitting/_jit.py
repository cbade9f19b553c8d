"""numba set-up for the fitting kernels (kinematics, refinement, prior).

``njit`` = ``numba.njit(cache=True, fastmath=False, nogil=True)`` (the kernels touch no
Python object, so the daemon's other stage threads run while a fit computes): compiled
code is cached on disk, in
``__pycache__`` beside the module when that is writable, else (a read-only install) in
``<mocapd cache dir>/numba`` (``mocapd.daemon.datasets.cache_dir()``); a user's
``NUMBA_CACHE_DIR`` wins. Without any writable place the kernels are compiled in memory
(no warning). First calls compile (or load from the cache): the owners warm their kernels
when they are built (:meth:`Refiner.__init__`), never on a live frame.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numba
import numpy as np
from numba.core.errors import NumbaWarning

__all__ = ["njit", "carray"]


def _cache_dir_setup() -> None:
    if os.environ.get("NUMBA_CACHE_DIR") or numba.config.CACHE_DIR:
        return
    here = Path(__file__).resolve().parent
    pyc = here / "__pycache__"
    if os.access(pyc if pyc.is_dir() else here, os.W_OK):
        return
    try:
        from mocapd.daemon.datasets import cache_dir

        d = cache_dir() / "numba"
        d.mkdir(parents=True, exist_ok=True)
    except OSError:
        return
    numba.config.CACHE_DIR = str(d)


_cache_dir_setup()
# a cache that cannot be written (read-only everywhere) falls back to in-memory compiling
warnings.filterwarnings("ignore", message=r"Cannot cache compiled function", category=NumbaWarning)


def njit(fn):
    """``numba.njit(cache=True, fastmath=False, nogil=True)``; in-memory only when no cache
    place exists."""
    try:
        return numba.njit(cache=True, fastmath=False, nogil=True)(fn)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return numba.njit(cache=False, fastmath=False, nogil=True)(fn)


def carray(x, dtype=np.float64) -> np.ndarray:
    """``x`` as a C-contiguous, writable array of ``dtype`` (a copy only when needed).

    numba compiles one specialisation per array type, and layout and read-only-ness are part
    of it: normalising the kernels' inputs keeps them at the one warmed specialisation (a
    read-only BodyPose array would otherwise compile anew, seconds, on a live frame)."""
    return np.require(x, dtype=dtype, requirements=("C", "W"))
