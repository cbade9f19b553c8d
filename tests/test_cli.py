import subprocess
import sys

import pytest

from mocapd.daemon.cli import VERBS

REQUIRED = {"run", "replay", "record", "demo", "calibrate", "fit", "keypoints", "refine", "bench",
            "status", "check-config"}


def mocapd(*args):
    return subprocess.run([sys.executable, "-m", "mocapd.daemon.cli", *args], capture_output=True, text=True)


def test_top_help_lists_every_verb():
    r = mocapd("--help")
    assert r.returncode == 0
    assert REQUIRED <= set(VERBS)
    for verb in VERBS:
        assert verb in r.stdout


@pytest.mark.parametrize("verb", sorted(VERBS))
def test_verb_help(verb):
    r = mocapd(verb, "--help")
    assert r.returncode == 0, r.stderr
    assert f"mocapd {verb}" in r.stdout


def test_no_verb_prints_help_and_fails():
    r = mocapd()
    assert r.returncode == 2 and "VERB" in r.stdout


def test_console_script_installed():
    import shutil
    from pathlib import Path
    exe = Path(sys.executable).parent / "mocapd"
    assert exe.exists() or shutil.which("mocapd")


def test_cli_pins_blas_to_one_thread_unless_told_otherwise():
    import os
    code = "import mocapd.daemon.cli, os; print(os.environ['OPENBLAS_NUM_THREADS'])"
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert r.stdout.strip() == "1", r.stderr
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**env, "OPENBLAS_NUM_THREADS": "4"})
    assert r.stdout.strip() == "4"


def test_keypoints_verb_matches_the_calibration_camera_by_name():
    """`cam1` took `cam10`'s calibration (a substring match came before the exact one), and
    an input matching no camera silently took the first (audit)."""
    from mocapd.daemon.errors import ConfigError
    from mocapd.fitting.cli_keypoints import _match_camera

    cams = {"cam10": 0, "cam1": 1, "cam2": 2}
    assert _match_camera(cams, "cam1", "c.toml") == "cam1"
    assert _match_camera(cams, "cam2_take3", "c.toml") == "cam2"
    with pytest.raises(ConfigError, match="could be camera 'cam10' or 'cam1'"):
        _match_camera(cams, "cam10_cam1", "c.toml")
    with pytest.raises(ConfigError, match="no camera matches input 'front'.*--camera"):
        _match_camera(cams, "front", "c.toml")
    assert _match_camera({"only": 0}, "front", "c.toml") == "only"


def test_output_into_a_closed_pipe_ends_quietly(tmp_path):
    """`mocapd status | head -5` ended in a BrokenPipeError traceback (audit)."""
    import numpy as np

    from mocapd.calibration.camera import CameraModel
    from mocapd.calibration.formats import save_calibration

    K = np.array([[1000.0, 0, 960], [0, 1000, 540], [0, 0, 1]])
    cams = {f"cam{i:03d}": CameraModel(f"cam{i:03d}", K, np.zeros(5), (1920, 1080)) for i in range(600)}
    path = tmp_path / "calib.toml"
    save_calibration(cams, path)
    cmd = f"{sys.executable} -m mocapd.daemon.cli calibrate show {path} --json | head -c 20"
    r = subprocess.run(cmd, shell=True, capture_output=True, text=True, timeout=60)
    assert len(r.stdout) == 20 and "Traceback" not in r.stderr and "BrokenPipe" not in r.stderr, r.stderr
