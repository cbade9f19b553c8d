"""Load one of the repository's scripts (tools/, bench/) as a module, for tests."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def load_script(rel_path: str, name: str):
    """Import ``ROOT/rel_path`` under module name ``name`` and return the module."""
    spec = importlib.util.spec_from_file_location(name, ROOT / rel_path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
