import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAPPED = {"daemon": "mocapd.daemon", "drivers": "mocapd.drivers", "fitting": "mocapd.fitting",
          "calibration": "mocapd.calibration", "models": "mocapd.models", "config": "mocapd.configs"}


def test_every_package_folder_is_listed():
    # every folder that ships, code or data (setuptools drops a data folder that is not a
    # listed package, and warns that it will): listed, and nothing else
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = set()
    for folder, pkg in MAPPED.items():
        for d in [ROOT / folder, *(ROOT / folder).rglob("*")]:
            if d.is_dir() and d.name != "__pycache__" and "__pycache__" not in d.parts:
                found.add(".".join([pkg, *d.relative_to(ROOT / folder).parts]))
    assert found == listed


def test_every_listed_data_folder_has_package_data():
    st = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    folder_of = {pkg: folder for folder, pkg in MAPPED.items()}
    for pkg in st["packages"]:
        top, _, sub = pkg.partition(".")[2].partition(".")
        folder = ROOT / folder_of["mocapd." + top] / Path(*sub.split(".") if sub else ())
        if not (folder / "__init__.py").exists():
            assert st["package-data"].get(pkg), f"{pkg}: a data folder with no package-data would ship empty"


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


@pytest.mark.slow
def test_the_wheel_ships_data_licences_and_builds_without_warnings(tmp_path):
    # the build runs here, offline, on this environment's setuptools (>= 77: SPDX licence)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-v",
                        "-w", str(tmp_path), str(ROOT)], capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    log = r.stdout + r.stderr
    assert "Warning" not in log and "is absent from the `packages`" not in log, log[-4000:]
    import zipfile

    (whl,) = tmp_path.glob("mocapd-*.whl")
    names = set(zipfile.ZipFile(whl).namelist())
    for folder, pkg in [("config/examples", "mocapd/configs/examples"), ("daemon/static", "mocapd/daemon/static")]:
        shipped = {f"{pkg}/{p.name}" for p in (ROOT / folder).iterdir() if p.is_file()}
        assert shipped and shipped <= names, shipped - names
    for f in ("blazepose_full.onnx", "blazepose_detector.onnx", "open_body.npz", "BLAZEPOSE.md", "OPEN_BODY.md"):
        assert f"mocapd/models/{f}" in names
    assert "mocapd/configs/default.toml" in names
    meta = next(n for n in names if n.endswith(".dist-info/METADATA"))
    text = zipfile.ZipFile(whl).read(meta).decode()
    assert "License-Expression: Apache-2.0" in text and any(n.endswith("licenses/LICENSE") for n in names)
