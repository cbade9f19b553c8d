import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAPPED = {"daemon": "mocapd.daemon", "drivers": "mocapd.drivers", "fitting": "mocapd.fitting",
          "calibration": "mocapd.calibration", "models": "mocapd.models", "config": "mocapd.configs"}


def test_every_package_folder_is_listed():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = set()
    for folder, pkg in MAPPED.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            found.add(".".join([pkg, *rel.parts]))
    assert found == listed


@pytest.mark.parametrize("name", ["daemon", "drivers", "fitting", "calibration", "models", "config"])
def test_no_generic_top_level_module(name):
    # run outside the repository so the working directory does not shadow site-packages
    r = subprocess.run([sys.executable, "-c", f"import {name}"], capture_output=True, text=True, cwd="/")
    assert r.returncode != 0 and "No module named" in r.stderr


def test_subpackages_import_as_mocapd():
    r = subprocess.run([sys.executable, "-c", "import mocapd.daemon, mocapd.drivers, mocapd.fitting, "
                        "mocapd.calibration, mocapd.models, mocapd.configs; print('ok')"],
                       capture_output=True, text=True, cwd="/")
    assert r.stdout.strip() == "ok", r.stderr
