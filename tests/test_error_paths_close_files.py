"""Refusing a bad file or an unusable socket path closes what was opened for it.

np.load opens a file itself and leaves it open when the zip turns out to be corrupt (it
hands the file to NpzFile, whose constructor then raises); a control socket whose bind fails
stayed open until the garbage collector found it. Each shows as a ResourceWarning."""

import gc
import warnings

import numpy as np
import pytest

from mocapd.daemon.errors import DeviceNotAvailable, MocapError, RecordingError
from mocapd.fitting.body_model import ModelError, load_body_model


def _unclosed(fn, exc):
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        with pytest.raises(exc):
            fn()
        gc.collect()
    return [str(x.message) for x in w if issubclass(x.category, ResourceWarning)]


@pytest.fixture
def cut_npz(tmp_path):
    np.savez(tmp_path / "ok.npz", kp3d=np.zeros((4, 26, 3)))
    b = (tmp_path / "ok.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(b[: len(b) // 2])  # a zip header, no central directory
    return tmp_path / "cut.npz"


def test_a_corrupt_body_model_is_refused_and_closed(cut_npz):
    assert _unclosed(lambda: load_body_model(cut_npz), ModelError) == []


def test_a_corrupt_fit_input_is_refused_and_closed(cut_npz):
    from mocapd.fitting.cli_fit import load_input

    assert _unclosed(lambda: load_input(cut_npz), MocapError) == []


def test_a_corrupt_refine_scene_is_refused_and_closed(cut_npz):
    from mocapd.fitting.anerf.scene import read_scene_header

    assert _unclosed(lambda: read_scene_header(cut_npz), RecordingError) == []


def test_a_control_socket_that_cannot_bind_is_closed(tmp_path):
    from mocapd.daemon.control import start_control

    class Target:  # nothing is served: the bind fails first
        sinks = []

    path = tmp_path / ("x" * 120) / "c.sock"  # longer than sun_path
    assert _unclosed(lambda: start_control(Target(), path), DeviceNotAvailable) == []
