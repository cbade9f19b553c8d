"""The one log handler the ``mocapd`` command puts on the root logger: stderr.

:class:`StderrHandler` writes to ``sys.stderr`` as it is when a record is written, not as it
was when the handler was made. A handler made with ``logging.StreamHandler(sys.stderr)`` (or
``logging.basicConfig``) keeps the stream object it was given: a process that swaps
``sys.stderr`` (a test harness capturing each test's output, closing the stream after it)
ends up with a handler on a closed stream, and every later record, from any thread, printed
"--- Logging error ---" instead. :func:`install` replaces a handler an earlier call put on the
root logger (a CLI main run twice in one process holds one, not two: each line once) and
leaves other handlers alone; :func:`uninstall` takes it off again.
"""

from __future__ import annotations

import logging
import sys

__all__ = ["StderrHandler", "install", "uninstall"]


class StderrHandler(logging.StreamHandler):
    """A StreamHandler whose stream is the ``sys.stderr`` of the moment; nothing is written
    while there is none (``pythonw``, the very end of interpreter shutdown)."""

    def __init__(self, level: int = logging.NOTSET) -> None:
        logging.Handler.__init__(self, level)  # (StreamHandler's would bind a stream)

    @property
    def stream(self):
        return sys.stderr

    def emit(self, record: logging.LogRecord) -> None:
        if sys.stderr is not None:
            super().emit(record)


def install(formatter: logging.Formatter) -> StderrHandler:
    """Make a :class:`StderrHandler` with ``formatter`` the root logger's stderr handler,
    in place of one an earlier call installed; returns it."""
    uninstall()
    h = StderrHandler()
    h.setFormatter(formatter)
    logging.getLogger().addHandler(h)
    return h


def uninstall() -> None:
    """Remove the :class:`StderrHandler` (if any) from the root logger."""
    root = logging.getLogger()
    for h in [h for h in root.handlers if isinstance(h, StderrHandler)]:
        root.removeHandler(h)
