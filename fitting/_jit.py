"""numba set-up for the fitting kernels (kinematics, refinement, prior).

``njit`` = ``numba.njit(cache=True, fastmath=False, nogil=True)`` (the kernels touch no
Python object, so the daemon's other stage threads run while a fit computes): compiled
code is cached on disk, in ``numba-<key>`` under ``__pycache__`` beside the modules when
that is writable, else (a read-only install) under ``<mocapd cache dir>/numba``
(``mocapd.daemon.datasets.cache_dir()``); under a user's ``NUMBA_CACHE_DIR`` when one is
set. Without any writable place the kernels are compiled in memory (no warning). First
calls compile (or load from the cache): the owners warm their kernels when they are built
(:meth:`Refiner.__init__`), never on a live frame.

``<key>`` is a hash of every fitting module that holds kernels (:data:`KERNEL_MODULES`).
numba invalidates a cached kernel only when its own source file changes, while the kernels
of ``_fused.py`` compile in those of ``kinematics.py``, ``prior.py`` and ``kama.py``: an
update (a ``git pull``, an edit) that changed only ``prior.py`` would have kept running the
old prior's compiled code. A new key is a new folder, so such code is never loaded. Other
keys' folders are removed (:func:`_prune`): at once in this source tree's ``__pycache__``,
after a week unused in a folder other installs may share.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import time
import types
import warnings
from pathlib import Path

import numba
import numpy as np
from numba.core.errors import NumbaWarning

__all__ = ["njit", "carray", "python_twin", "cache_location"]


#: the fitting modules whose compiled kernels call one another (``_fused`` compiles in the
#: others' kernels): their sources together key the cache folder
KERNEL_MODULES = ("_jit", "_fused", "kama", "kinematics", "prior", "refine")
_KEY_PREFIX = "numba-"


def kernels_key(folder: Path | None = None) -> str:
    """A hash of the kernel modules' sources in ``folder`` (default: this package's)."""
    folder = Path(__file__).resolve().parent if folder is None else folder
    h = hashlib.sha256()
    for name in KERNEL_MODULES:
        h.update(name.encode() + b"\0")
        try:
            h.update((folder / f"{name}.py").read_bytes())
        except OSError:
            h.update(b"(missing)")
    return h.hexdigest()[:16]


#: in a cache folder that other installs may share (``NUMBA_CACHE_DIR``, the mocapd cache
#: dir) another key's folder is removed only once it has not been written for this long
SHARED_KEEP_S = 7 * 86400.0


def _cache_dir_setup() -> None:
    here = Path(__file__).resolve().parent
    set_dir = numba.config.CACHE_DIR  # NUMBA_CACHE_DIR, as numba read it
    if set_dir and Path(set_dir).name.startswith(_KEY_PREFIX):
        return  # already keyed (this module imported again)
    own = not set_dir
    if set_dir:
        base = Path(set_dir).expanduser()
    else:
        base = here / "__pycache__"
        if not os.access(base if base.is_dir() else here, os.W_OK):
            own = False
            try:
                from mocapd.daemon.datasets import cache_dir

                base = cache_dir() / "numba"
            except OSError:
                return
    d = base / f"{_KEY_PREFIX}{kernels_key(here)}"
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # nowhere to write: numba compiles in memory
    numba.config.CACHE_DIR = str(d)
    _prune(base, d, own)


def _prune(base: Path, keep: Path, own: bool) -> None:
    """Other keys' folders under ``base`` (their code can never load again): at once in this
    source tree's own ``__pycache__``; in a shared folder once unused for SHARED_KEEP_S. Also
    the unkeyed cache files an older mocapd left in ``__pycache__``."""
    now = time.time()
    for old in base.glob(f"{_KEY_PREFIX}*"):
        try:
            if old == keep or not old.is_dir():
                continue
            if own or now - max((f.stat().st_mtime for f in old.iterdir()), default=0.0) > SHARED_KEEP_S:
                shutil.rmtree(old, ignore_errors=True)
        except OSError:
            continue
    if own:
        for name in KERNEL_MODULES:
            for f in base.glob(f"{name}.*.nb[ci]"):
                try:
                    f.unlink()
                except OSError:
                    pass


_cache_dir_setup()
# a cache that cannot be written (read-only everywhere) falls back to in-memory compiling
warnings.filterwarnings("ignore", message=r"Cannot cache compiled function", category=NumbaWarning)


def cache_location() -> str:
    """Where numba keeps the fitting kernels' compiled code: the ``numba-<key>`` folder
    (module docstring), or ``__pycache__`` beside these modules when none could be made."""
    d = numba.config.CACHE_DIR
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
