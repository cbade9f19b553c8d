"""File sinks never overwrite a take.

A BVH or AMASS sink whose ``path`` already exists (the take before a SIGHUP reload, a
restart of the service, yesterday's session) writes beside it instead: ``walk.bvh`` ->
``walk-2.bvh``, ``walk-3.bvh``, ... (the first free number), and says so in the log.
"""

from __future__ import annotations

import logging
from pathlib import Path

log = logging.getLogger(__name__)


def take_path(path: Path) -> Path:
    """``path`` when nothing is there yet, else the first free ``<stem>-<n><suffix>`` (n >= 2)."""
    if not path.exists():
        return path
    n = 2
    while (p := path.with_name(f"{path.stem}-{n}{path.suffix}")).exists():
        n += 1
    log.warning("%s exists (an earlier take): this take goes to %s", path, p.name)
    return p
