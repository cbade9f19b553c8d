"""An exclusive, non-blocking lock on a file (flock), held for a ``with`` block."""

from __future__ import annotations

import contextlib
import fcntl
from collections.abc import Callable, Iterator
from pathlib import Path


@contextlib.contextmanager
def exclusive_lock(path: Path, busy: Callable[[Path], Exception]) -> Iterator[None]:
    """Hold ``path`` (created if missing) locked for the block; raise ``busy(path)`` at once
    when another process holds it. The kernel drops the lock when the holder dies."""
    fh = open(path, "a+")  # noqa: SIM115 - closed below
    try:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as e:
            raise busy(path) from e
        yield
    finally:
        fh.close()
