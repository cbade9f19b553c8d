"""Device faults at the vendor seam: unplug/replug, never-opening devices, frozen frames.

The fakes (tests/camera_fakes.py) replace ``cv2.VideoCapture`` in the OpenCV
seam and the whole ``depthai`` module; the drivers above them run unchanged.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import time

import pytest

from mocapd.daemon.config import CameraConfig
from mocapd.daemon.errors import DeviceError, DeviceNotAvailable
from mocapd.drivers.cameras import open_camera
from tests.camera_fakes import FakeOakWorld, FakeV4L2World, make_fake_depthai


@pytest.fixture
def v4l2_world(monkeypatch):
    return FakeV4L2World().install(monkeypatch)


@pytest.fixture
def oak_world(monkeypatch):
    world = FakeOakWorld()
    monkeypatch.setitem(sys.modules, "depthai", make_fake_depthai(world))
    return world


def cfg(kind="v4l2", **kw):
    base = dict(name="cam", kind=kind, device=0, width=160, height=120, fps=50, read_timeout_s=0.3,
                open_timeout_s=0.5, reconnect_max_s=0.2)
    if kind == "oak":
        base["device"] = None
    base.update(kw)
    return CameraConfig(**base)


def read_frames(cam, n, timeout_s=5.0):
    got, t_end = [], time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < t_end:
        f = cam.read(0.1)
        if f is not None:
            got.append(f)
    return got


def warnings_of(caplog, text):
    return [r for r in caplog.records if r.levelno >= logging.WARNING and text in r.getMessage()]


# ------------------------------------------------------------------ unplug / replug
def test_v4l2_unplug_replug_recovers_and_reports_once(v4l2_world, caplog):
    caplog.set_level(logging.DEBUG, logger="mocapd.cameras")
    dev = v4l2_world.add(0)
    with open_camera(cfg()) as cam:
        assert len(read_frames(cam, 5)) == 5
        dev.unplug()
        t_end = time.monotonic() + 1.2          # down for > 1 s: many reconnect attempts
        deadline = t_end + 10                   # (and until the loss is seen, however slow the machine)
        during = 0
        while time.monotonic() < t_end or (time.monotonic() < deadline and not (
                cam.stats.failures >= 1 and not cam.stats.connected)):
            during += cam.read(0.05) is not None
        assert during <= 1                      # at most the frame grabbed before the unplug
        assert cam.stats.failures >= 1 and not cam.stats.connected
        dev.replug()
        back = read_frames(cam, 30, timeout_s=10.0)     # > read_timeout_s of good frames
        assert len(back) == 30, "camera did not come back on its own"
        seqs = [f.seq for f in back]
        assert seqs == sorted(seqs) and cam.stats.reconnects >= 1
        # the recovery is reported once the camera has been up read_timeout_s; on a loaded
        # machine a stall of more than read_timeout_s in those 30 frames reopens it once more
        t_end = time.monotonic() + 10.0
        while not warnings_of(caplog, "recovered") and time.monotonic() < t_end:
            cam.read(0.1)
        attempts = cam.stats.open_attempts
    # reported once (one warning for the failure, one for the recovery), not in a spin
    assert len(warnings_of(caplog, "failed")) == 1
    assert len(warnings_of(caplog, "recovered")) == 1
    # it really retried with back-off, and bounded: not hundreds of attempts in 1.2 s
    assert 4 <= attempts < 30


@pytest.mark.parametrize("loss", ["xlink", "queue_closed"])
def test_oak_device_loss_rebuilds_pipeline(oak_world, caplog, loss):
    caplog.set_level(logging.INFO, logger="mocapd.cameras")
    oak_world.loss_error = loss
    with open_camera(cfg("oak")) as cam:
        assert len(read_frames(cam, 3)) == 3
        assert oak_world.pipelines_started == 1
        oak_world.unplug()
        t_end = time.monotonic() + 0.8
        while time.monotonic() < t_end:
            cam.read(0.05)
        oak_world.replug()
        assert len(read_frames(cam, 30, timeout_s=10.0)) == 30
        assert oak_world.pipelines_started >= 2 and cam.builds >= 2
    msgs = warnings_of(caplog, "failed")
    assert len(msgs) == 1 and ("X_LINK" if loss == "xlink" else "QueueException") in msgs[0].getMessage()
    assert len(warnings_of(caplog, "recovered")) == 1


def test_oak_first_frame_of_a_rebuilt_pipeline_is_not_stale(oak_world):
    """A rebuilt pipeline numbers its frames from 0 again: after a loss right after the
    first frame (also number 0), the new pipeline's first frame equalled the last one
    before the loss and was dropped as stale (audit). Checked on the stale count: the driver
    takes the newest frame queued, so a read held up past a frame period (20 ms at 50 fps,
    a loaded machine) delivers the new pipeline's frame 1, never one counted stale."""
    with open_camera(cfg("oak")) as cam:
        first = read_frames(cam, 1)
        assert first[0].meta["device_seq"] == 0 and cam.stats.stale == 0
        oak_world.unplug()
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            cam.read(0.05)
        oak_world.replug()
        again = read_frames(cam, 1, timeout_s=10.0)
        assert cam.builds >= 2 and len(again) == 1 and cam.stats.stale == 0


# ------------------------------------------------------------------ never opens
@pytest.mark.parametrize("kind", ["v4l2", "oak"])
def test_never_opening_camera_bounded_wait_clear_error(kind, v4l2_world, oak_world):
    oak_world.plugged = False                   # no device 0 in the v4l2 world either
    cam = open_camera(cfg(kind, open_timeout_s=0.4))
    t0 = time.monotonic()
    with pytest.raises(DeviceNotAvailable) as ei:
        cam.open()
    dt = time.monotonic() - t0
    assert 0.35 <= dt < 1.5
    msg = str(ei.value)
    assert "did not open within 0.4 s" in msg and "cam" in msg and "attempt" in msg
    cam.close()
    cam.close()                                 # idempotent
    with pytest.raises(DeviceError):
        cam.read(0.1)


def test_missing_by_id_path_names_the_path(v4l2_world):
    cam = open_camera(cfg(device="/dev/v4l/by-id/usb-nothing-video-index0", open_timeout_s=0.1))
    with pytest.raises(DeviceNotAvailable, match="by-id/usb-nothing.*no such device") as ei:
        cam.open()
    assert "; no video device is present)" in str(ei.value)
    # the webcams that are there, so that a mistyped path or index is seen at once
    v4l2_world.add("/dev/v4l/by-id/usb-046d_C920-video-index0")
    v4l2_world.add("/dev/video2")
    cam = open_camera(cfg(device=0, open_timeout_s=0.1))
    with pytest.raises(DeviceNotAvailable, match="/dev/video0") as ei:
        cam.open()
    assert "present: /dev/v4l/by-id/usb-046d_C920-video-index0, /dev/video2" in str(ei.value)


# ------------------------------------------------------------------ stale frames
@pytest.mark.parametrize("timestamps", [True, False], ids=["frozen-kernel-time", "identical-pixels"])
def test_v4l2_frozen_frames_count_as_failure(v4l2_world, caplog, timestamps):
    caplog.set_level(logging.INFO, logger="mocapd.cameras")
    dev = v4l2_world.add(0)
    dev.timestamps = timestamps
    with open_camera(cfg()) as cam:
        assert len(read_frames(cam, 3)) == 3
        dev.frozen = True                      # read() keeps returning True, same buffer and time
        t_end = time.monotonic() + 0.6
        deadline = t_end + 10                  # (and until the stale frames are seen, however slow the machine)
        delivered = 0
        while time.monotonic() < t_end or (time.monotonic() < deadline and not (
                cam.stats.stale > 3 and cam.stats.failures >= 1)):
            delivered += cam.read(0.05) is not None
        assert delivered <= 1                   # frozen frames are not handed on
        assert cam.stats.stale > 3
        assert cam.stats.failures >= 1 and "stale" in cam.stats.last_error
        dev.frozen = False
        assert len(read_frames(cam, 30, timeout_s=10.0)) == 30
        assert cam.stats.reconnects >= 1
    assert len(warnings_of(caplog, "failed")) == 1
    assert len(warnings_of(caplog, "recovered")) == 1


# ------------------------------------------------------------------ lazy imports
def test_webcam_config_never_imports_depthai(tmp_path):
    code = (
        "import sys\n"
        "from mocapd.daemon.config import CameraConfig\n"
        "from mocapd.drivers.cameras import open_camera\n"
        "import mocapd.drivers.cameras.v4l2, mocapd.drivers.cameras.files, mocapd.drivers.recording\n"
        "cam = open_camera(CameraConfig(name='w', kind='v4l2', device='/dev/v4l/none', open_timeout_s=0.05))\n"
        "try:\n    cam.open()\nexcept Exception as e:\n    print(type(e).__name__)\n"
        "cam.close()\n"
        "print('depthai' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["DeviceNotAvailable", "False"]


def test_missing_depthai_is_device_not_available(monkeypatch):
    monkeypatch.setitem(sys.modules, "depthai", None)   # import depthai -> ImportError
    cam = open_camera(cfg("oak", open_timeout_s=0.1))
    with pytest.raises(DeviceNotAvailable, match="depthai"):
        cam.open()
    cam.close()


# ------------------------------------------------------------------ settings and helpers
def test_v4l2_applies_format_size_rate_and_one_frame_buffer(v4l2_world):
    import cv2

    v4l2_world.add("/dev/v4l/by-id/usb-cam-video-index0")
    c = cfg(device="/dev/v4l/by-id/usb-cam-video-index0", width=800, height=600, fps=25, fourcc="MJPG",
            read_timeout_s=0.7)
    with open_camera(c) as cam:
        assert cam.read(1.0) is not None
    cap = v4l2_world.last_capture
    # no open parameters (OpenCV's V4L2 backend refuses any, and the capture stays closed);
    # the read timeout is select()'s, from the environment, in whole seconds
    assert cap.api == cv2.CAP_V4L2 and cap.params == []
    assert os.environ["OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT"] == "1"
    p = cap.props
    assert p[cv2.CAP_PROP_FOURCC] == cv2.VideoWriter_fourcc(*"MJPG")
    assert (p[cv2.CAP_PROP_FRAME_WIDTH], p[cv2.CAP_PROP_FRAME_HEIGHT], p[cv2.CAP_PROP_FPS]) == (800, 600, 25)
    assert p[cv2.CAP_PROP_BUFFERSIZE] == 1


def test_a_webcam_mode_the_device_lacks_is_said_with_the_mode_it_gives(v4l2_world, caplog):
    """Asked for 1920x1080 at 60 fps, a webcam that has 640x480 at 30 and 1280x720 at 30 gives
    640x480 at 30 (OpenCV's set() returns True all the same): a warning at open names both
    modes and the keys, once (not at each reconnect); the frames are the device's. It was
    silent: the configured rate set the rig's sync window and the calibration's size was
    taken for the frames'."""
    dev = v4l2_world.add(0, width=640, height=480, fps=30.0)
    dev.modes = [(640, 480, 30.0), (1280, 720, 30.0)]
    with open_camera(cfg(width=1920, height=1080, fps=60)) as cam:
        f = cam.read(1.0)
        assert f is not None and f.image_bgr.shape[:2] == (480, 640)
        dev.unplug()
        dev.replug()
        read_frames(cam, 3)
        assert cam.stats.reconnects >= 1
    (w,) = warnings_of(caplog, "asked for 1920x1080 at 60 fps")
    assert "the device gives 640x480 at 30 fps" in w.getMessage() and "width, height and fps" in w.getMessage()
    caplog.clear()
    with open_camera(cfg(width=1280, height=720, fps=30)) as cam:  # a mode it has: no word
        assert cam.read(1.0).image_bgr.shape[:2] == (720, 1280)
    assert not warnings_of(caplog, "asked for")


def test_kernel_timestamp_conversion_and_backoff():
    from mocapd.drivers.cameras.base import Backoff
    from mocapd.drivers.cameras.v4l2 import device_ms_to_monotonic_ns

    host = 5_000_000_000
    assert device_ms_to_monotonic_ns(4990.0, host) == 4_990_000_000      # kernel time on our clock
    assert device_ms_to_monotonic_ns(1.7e12, host) == host                # another clock: host time
    assert device_ms_to_monotonic_ns(None, host) == host
    b = Backoff(0.05, 0.3)
    delays = [b.next_delay() for _ in range(6)]
    assert delays == [0.05, 0.1, 0.2, 0.3, 0.3, 0.3]
    b.reset()
    assert b.next_delay() == 0.05


def test_a_stalled_webcam_frees_the_device_for_the_reconnect(v4l2_world):
    """A UVC device that stops sending buffers: the read waits in select() (10 s by
    OpenCV's default) and the grabber thread could not be joined, so the old capture stayed
    open and every reconnect found the device busy (audit). The select timeout now follows
    read_timeout_s, and the grabber releases its own capture when its read returns."""
    d = v4l2_world.add(0)
    with open_camera(cfg(read_timeout_s=0.5)) as cam:
        assert cam.read(1.0) is not None and d.handles == 1
        d.stalled = True
        t0 = time.monotonic()
        while time.monotonic() - t0 < 6.0 and d.opens < 2:
            cam.read(0.2)
        d.stalled = False
        assert d.opens >= 2  # reconnected within ~2 select timeouts, not 10 s
        f = None
        t0 = time.monotonic()
        while f is None and time.monotonic() - t0 < 10.0:
            f = cam.read(0.5)
        assert f is not None and d.handles == 1  # the stalled capture was released
    t0 = time.monotonic()
    while d.handles and time.monotonic() - t0 < 10.0:
        time.sleep(0.05)
    assert d.handles == 0


def test_an_oak_lost_as_its_pipeline_starts_is_retried(oak_world, monkeypatch):
    """The device is found but goes while its pipeline starts (XLink: not found): a device
    fault of this camera (DeviceIOError naming the pipeline's start, kept as its last error),
    retried within open_timeout_s; the next attempt's pipeline runs and frames come."""
    dai = sys.modules["depthai"]
    real, calls = dai.Pipeline.start, []

    def start(self):
        calls.append(1)
        if len(calls) == 1:
            raise dai.XLinkError("X_LINK_DEVICE_NOT_FOUND")
        return real(self)

    monkeypatch.setattr(dai.Pipeline, "start", start)
    with open_camera(cfg("oak", open_timeout_s=10.0)) as cam:
        assert len(read_frames(cam, 5, timeout_s=10.0)) == 5
        assert len(calls) == 2 and cam.stats.open_attempts == 2 and oak_world.pipelines_started == 1
        assert "pipeline did not start: X_LINK_DEVICE_NOT_FOUND" in cam.stats.last_error


class _ThrowingCapture:
    """A cv2.VideoCapture whose backend throws (as OpenCV's do on a device that went away)."""

    def __init__(self, *a, opened=True):
        self.released = False
        self._opened = opened

    def isOpened(self):
        return self._opened

    def read(self):
        raise __import__("cv2").error("lost")

    def retrieve(self):
        raise __import__("cv2").error("lost")

    def grab(self):
        raise __import__("cv2").error("lost")

    def release(self):
        self.released = True


def test_a_capture_whose_backend_throws_is_a_device_io_error_not_a_cv2_error():
    """A read the backend throws on is a DeviceIOError naming the device (the camera reconnects
    on it), not a cv2.error out of the camera thread; a grab that throws is the end."""
    from mocapd.daemon.errors import DeviceIOError
    from mocapd.drivers.cameras.cv2_capture import Capture

    cap = Capture(_ThrowingCapture(), "v4l2 3")
    with pytest.raises(DeviceIOError, match="v4l2 3: read failed: .*lost"):
        cap.read()
    with pytest.raises(DeviceIOError, match="v4l2 3: retrieve failed: .*lost"):
        cap.retrieve()
    assert cap.grab() is False


def test_a_device_that_throws_or_stays_closed_at_open_is_not_available_and_released(monkeypatch):
    import cv2

    from mocapd.drivers.cameras import cv2_capture

    monkeypatch.setattr(cv2_capture, "device_present", lambda d: True)
    monkeypatch.setenv("OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT", "2")

    def throws(*a):
        raise cv2.error("VIDIOC_REQBUFS: Device or resource busy")

    monkeypatch.setattr(cv2_capture, "VideoCapture", throws)
    kw = dict(width=160, height=120, fps=30, fourcc="MJPG", read_timeout_s=1.0)
    with pytest.raises(DeviceNotAvailable, match="v4l2 0: .*Device or resource busy"):
        cv2_capture.open_device("0", **kw)
    made = []
    monkeypatch.setattr(cv2_capture, "VideoCapture",
                        lambda *a: made.append(_ThrowingCapture(opened=False)) or made[-1])
    with pytest.raises(DeviceNotAvailable, match="v4l2 /dev/video7: cannot open"):
        cv2_capture.open_device("/dev/video7", **kw)
    assert made[0].released


def test_a_missing_device_is_named_when_the_device_list_cannot_be_read(monkeypatch):
    from mocapd.drivers.cameras import cv2_capture

    def unreadable():
        raise PermissionError(13, "Permission denied", "/dev/v4l/by-id")

    monkeypatch.setattr(cv2_capture, "device_present", lambda d: False)
    monkeypatch.setattr(cv2_capture, "list_devices", unreadable)
    with pytest.raises(DeviceNotAvailable, match=r"v4l2 2: no such device \(/dev/video2; no video device is present"):
        cv2_capture.open_device(2, width=160, height=120, fps=30, fourcc="MJPG", read_timeout_s=1.0)


@pytest.mark.parametrize(("env", "want"), [("3", 3.0), ("0", 1.0), ("soon", 10.0), (None, 10.0)])
def test_the_select_timeout_in_effect_is_the_environments_else_opencvs_default(monkeypatch, env, want):
    from mocapd.drivers.cameras import cv2_capture

    monkeypatch.setenv(cv2_capture.V4L_SELECT_TIMEOUT_ENV, "x")
    if env is None:
        monkeypatch.delenv(cv2_capture.V4L_SELECT_TIMEOUT_ENV)
    else:
        monkeypatch.setenv(cv2_capture.V4L_SELECT_TIMEOUT_ENV, env)
    assert cv2_capture.select_timeout_in_effect() == want


def test_an_oak_calibration_of_an_odd_coefficient_count_is_padded_to_opencvs_14(oak_world):
    """The device calibration may hold a coefficient count OpenCV takes no model of (6 here):
    it is padded with zeros to the 14 of the rational + tilt model, the coefficients kept."""
    import numpy as np

    oak_world.dist = [-0.1, 0.02, 0.001, -0.001, 0.003, 0.0004]
    with open_camera(cfg("oak", width=160, height=120)) as cam:
        f = cam.read(2.0)
    assert f is not None and f.camera_model.dist.shape == (14,)
    assert np.allclose(f.camera_model.dist, oak_world.dist + [0.0] * 8)
