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
import types
import warnings
from pathlib import Path

import numba
import numpy as np
from numba.core.errors import NumbaWarning

__all__ = ["njit", "carray", "python_twin", "cache_location"]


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


def cache_location() -> str:
    """Where numba keeps the fitting kernels' compiled code: ``NUMBA_CACHE_DIR`` (or the
    mocapd cache dir chosen for a read-only install), else ``__pycache__`` beside these
    modules."""
    d = os.environ.get("NUMBA_CACHE_DIR") or numba.config.CACHE_DIR
    if d:
        return str(Path(d).resolve())
    return str(Path(__file__).resolve().parent / "__pycache__")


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


_TWINS: dict[int, types.FunctionType] = {}


def python_twin(kernel):
    """The plain-Python twin of a compiled kernel: its Python function, with every kernel it
    calls (a numba dispatcher among its globals) replaced by that kernel's twin, recursively.

    Runs the same code as the kernel without compiling anything (numba's type inference and
    LLVM never run, no compiler lock is taken): what a live fitter uses while the kernels
    compile in the background. Slow (plain Python over numpy scalars) and equal to the
    compiled kernel up to floating-point rounding (LLVM may fuse or reorder operations)."""
    disp = numba.core.registry.CPUDispatcher
    if not isinstance(kernel, disp):
        return kernel
    tw = _TWINS.get(id(kernel))
    if tw is not None:
        return tw
    fn = kernel.py_func
    glb = dict(fn.__globals__)
    tw = types.FunctionType(fn.__code__, glb, fn.__name__, fn.__defaults__, fn.__closure__)
    tw.__doc__ = fn.__doc__
    _TWINS[id(kernel)] = tw  # before the callees: recursion ends here
    for name in fn.__code__.co_names:
        v = glb.get(name)
        if isinstance(v, disp):
            glb[name] = python_twin(v)
    return tw
