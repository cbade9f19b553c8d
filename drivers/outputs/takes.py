"""File sinks never overwrite a take.

A BVH or AMASS sink whose ``path`` already exists (the take before a SIGHUP reload, a
restart of the service, yesterday's session) writes beside it instead: ``walk.bvh`` ->
``walk-2.bvh``, ``walk-3.bvh``, ... (the first free number), and says so in the log. An
AMASS take also reserves its name while it is written (its journal, ``walk.npz.partial``).
"""

from __future__ import annotations

import logging
from pathlib import Path

log = logging.getLogger(__name__)


def take_path(path: Path, reserve: str = "", self_reserved: Path | None = None) -> Path:
    """``path`` when it is free, else the first free ``<stem>-<n><suffix>`` (n >= 2). Free:
    nothing there, nor (with ``reserve``) at the name + ``reserve`` (a take being written),
    unless that is ``self_reserved`` (the caller's own)."""

    def taken(p: Path) -> bool:
        if p.exists():
            return True
        if not reserve:
            return False
        r = p.with_name(p.name + reserve)
        return r.exists() and (self_reserved is None or r != Path(self_reserved))

    if not taken(path):
        return path
    n = 2
    while taken(p := path.with_name(f"{path.stem}-{n}{path.suffix}")):
        n += 1
    log.warning("%s exists (an earlier take): this take goes to %s", path, p.name)
    return p
