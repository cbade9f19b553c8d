"""Tests that a mutation audit of drivers/cameras, drivers/recording.py and drivers/frame.py found
missing: each one fails when the behaviour it names is broken (a frame lost, duplicated or
mis-stamped, a damaged recording read as whole, a camera fault that is no longer retried or
reported once, a colour order swapped, a bad input accepted), and the expectations come from
independent facts (the MCAP specification, OpenCV's / depthai's documented behaviour, timings
computed by hand), not from our own code's output.

The source base class is driven on a virtual clock (``time.monotonic`` / ``sleep`` replaced in
``mocapd.drivers.cameras.base``), so back-off and recovery timing are exact and do not depend
on how loaded the machine is.
"""

from __future__ import annotations

import base64
import contextlib
import datetime
import json
import logging
import struct
import sys
import time
import types

import cv2
import numpy as np
import pytest

from mocapd.daemon.config import CameraConfig
from mocapd.daemon.errors import DeviceIOError, DeviceNotAvailable
from mocapd.drivers.cameras import base as cam_base
from mocapd.drivers.cameras import open_camera
from mocapd.drivers.cameras.base import CameraSource, RawFrame
from mocapd.drivers.cameras.grouping import FrameGrouper
from mocapd.drivers.frame import Frame
from tests.camera_fakes import (
    FakeOakWorld,
    FakeV4L2World,
    PacingSpy,
    assert_caught_up,
    make_fake_depthai,
    timed_read,
    wait_until,
)

MS = 1_000_000


# ======================================================================== Frame
def test_frame_refuses_images_that_are_not_hwc_bgr_uint8_and_names_the_shape():
    ok = np.zeros((4, 6, 3), np.uint8)
    for bad in (np.zeros((4, 6), np.uint8), np.zeros((4, 6, 4), np.uint8), np.zeros((4, 6, 3), np.float32),
                np.zeros((4, 6, 3), np.uint16)):
        with pytest.raises(ValueError, match="image_bgr"):
            Frame("a", bad, 0)
    with pytest.raises(ValueError, match=r"depth_m must be \(4, 6\)"):
        Frame("a", ok, 0, depth_m=np.zeros((4, 7), np.float32))
    f = Frame("a", ok, 5, depth_m=np.ones((4, 6), np.float32))
    assert f.size_wh == (6, 4)


def test_frame_arrays_are_read_only_and_the_callers_buffer_is_left_alone():
    img = np.zeros((4, 6, 3), np.uint8)
    depth = np.ones((4, 6), np.float32)
    f = Frame("a", img, 0, depth_m=depth)
    with pytest.raises(ValueError):
        f.image_bgr[0, 0, 0] = 1
    with pytest.raises(ValueError):
        f.depth_m[0, 0] = 2.0
    img[0, 0, 0] = 9  # the driver's own buffer stays writable
    assert img.flags.writeable and depth.flags.writeable


# ================================================================ base, virtual clock
class VirtualClock:
    """``time`` for the base class: ``sleep`` advances the clock, nothing else does."""

    LIMIT_S = 120.0  # no test here needs more: a read that never returns fails instead of hanging

    def __init__(self, t0: float = 1000.0):
        self.t = self.t0 = t0

    def monotonic(self) -> float:
        return self.t

    def monotonic_ns(self) -> int:
        return int(round(self.t * 1e9))

    def sleep(self, s: float) -> None:
        self.t += max(0.0, s)
        if self.t - self.t0 > self.LIMIT_S:
            raise AssertionError(f"virtual clock ran past {self.LIMIT_S:g} s: a wait that never ends")


class FlakyDevice:
    """A device whose every connection delivers ``plan[k]`` frames (None: for ever), then the
    read fails as a pulled USB cable does; ``present`` false: unplugged (reads fail, it does
    not open). ``frozen``: the
    driver keeps handing back its last buffer with the same device time (also after a reopen:
    a hung sensor)."""

    def __init__(self, clock: VirtualClock, plan, fps: float = 50.0):
        self.clock, self.plan, self.period = clock, list(plan), 1.0 / fps
        self.present = True
        self.frozen = False
        self.opens: list[float] = []   # clock time of every open attempt
        self.n = 0                     # frames made so far (device time = n)
        self.last: RawFrame | None = None
        self.left: int | None = None   # frames this connection still gives


class FlakyCamera(CameraSource):
    kind = "flaky"

    def __init__(self, cfg, dev: FlakyDevice):
        super().__init__(cfg)
        self.dev = dev

    def _open_internal(self) -> None:
        d = self.dev
        d.opens.append(d.clock.t)
        if not d.present:
            raise DeviceNotAvailable("flaky: no such device")
        d.left = d.plan.pop(0) if d.plan else None

    def _read_internal(self, timeout: float):
        d = self.dev
        d.clock.sleep(d.period)
        if not d.present:
            raise DeviceIOError("flaky: read failed (device unplugged)")
        if d.frozen and d.last is not None:
            return d.last
        if d.left is not None:
            if d.left <= 0:
                raise DeviceIOError("flaky: read failed (device disconnected)")
            d.left -= 1
        d.n += 1
        img = np.zeros((8, 8, 3), np.uint8)
        img[0, 0, 0] = d.n % 256
        d.last = RawFrame(img, d.clock.monotonic_ns(), d.n)
        return d.last

    def _close_internal(self) -> None:
        pass


@pytest.fixture
def clock(monkeypatch):
    c = VirtualClock()
    monkeypatch.setattr(cam_base, "time", types.SimpleNamespace(monotonic=c.monotonic, sleep=c.sleep,
                                                                 monotonic_ns=c.monotonic_ns))
    return c


def flaky_cfg(**kw):
    base = dict(name="cam", kind="fake", read_timeout_s=0.5, open_timeout_s=0.5, reconnect_max_s=0.4)
    base.update(kw)
    return CameraConfig(**base)


def run_for(cam, clock, seconds, step=0.05):
    """read(step) until ``seconds`` of virtual time have passed: the frames delivered."""
    got, t_end = [], clock.t + seconds
    while clock.t < t_end:
        f = cam.read(step)
        if f is not None:
            got.append(f)
    return got


def camera_warnings(caplog, text):
    return [r for r in caplog.records if r.levelno >= logging.WARNING and text in r.getMessage()]


def test_reconnect_back_off_doubles_from_50_ms_to_the_cap_and_restarts_after_a_recovery(clock):
    """Back-off 0.05 s doubling, capped at reconnect_max_s (0.4 here), measured between the
    reconnect attempts; once the source has recovered, the next fault starts again at 0.05 s
    (a camera that failed once long ago must not wait reconnect_max_s after every blip)."""
    dev = FlakyDevice(clock, [None] * 5)
    cam = FlakyCamera(flaky_cfg(), dev).open()
    try:
        for _ in range(2):
            assert len(run_for(cam, clock, 0.2)) >= 3
            fail_at = clock.t
            dev.present = False
            run_for(cam, clock, 2.0)                     # 2 s down: attempts at the back-off times
            attempts = [t for t in dev.opens if t > fail_at - 0.1]
            gaps = np.diff(attempts)
            assert np.allclose(gaps[:4], [0.1, 0.2, 0.4, 0.4], atol=1e-6), gaps
            assert 0.05 - 1e-6 <= attempts[0] - fail_at <= 0.05 + dev.period + 1e-6
            dev.present = True
            assert len(run_for(cam, clock, 1.5)) > 20    # back, and up for > read_timeout_s
            assert cam.stats.connected
    finally:
        cam.close()


def test_a_flapping_device_is_one_failure_and_one_recovery(clock, caplog):
    """A device that reconnects, gives a frame and drops again, three times over: one warning
    for the failure and one for the recovery, the latter only once fresh frames have flowed
    for read_timeout_s (architecture: "a flapping device stays one report")."""
    caplog.set_level(logging.DEBUG, logger="mocapd.cameras")
    dev = FlakyDevice(clock, [5, 1, 1, 1, None])
    cam = FlakyCamera(flaky_cfg(), dev).open()
    try:
        got = run_for(cam, clock, 3.0)
    finally:
        cam.close()
    assert cam.stats.failures == 4 and cam.stats.reconnects == 4
    assert [f.seq for f in got] == list(range(len(got))) and len(got) > 50
    assert len(camera_warnings(caplog, "failed")) == 1
    rec = camera_warnings(caplog, "recovered")
    assert len(rec) == 1


def test_a_frozen_device_stays_stale_across_reconnects(clock):
    """A hung sensor hands back its last buffer with the same device time, also after the
    source reopened it: nothing of it is delivered, however often it reconnects (the last
    device time survives a reconnect)."""
    dev = FlakyDevice(clock, [None] * 10)
    cam = FlakyCamera(flaky_cfg(), dev).open()
    try:
        assert len(run_for(cam, clock, 0.3)) >= 5
        dev.frozen = True
        assert run_for(cam, clock, 3.0) == []
        assert cam.stats.reconnects >= 3 and cam.stats.stale > 50
        assert "stale" in cam.stats.last_error
        dev.frozen = False
        assert len(run_for(cam, clock, 0.5)) > 5
    finally:
        cam.close()


def test_read_returns_within_its_timeout_while_no_frame_comes(clock):
    class Silent(FlakyCamera):
        def _read_internal(self, timeout):
            self.dev.clock.sleep(max(timeout, 0.001))   # nothing comes: the wait runs out (a poll: 1 ms)
            if self.dev.clock.t - t0 > 1.0:    # (a read that never returns: fail, do not hang)
                raise AssertionError(f"read(0.2) still waiting after {self.dev.clock.t - t0:.1f} s")
            return None

    cam = Silent(flaky_cfg(read_timeout_s=5.0), FlakyDevice(clock, [])).open()
    try:
        t0 = clock.t
        assert cam.read(0.2) is None
        assert clock.t - t0 == pytest.approx(0.2, abs=1e-6)
        assert cam.stats.timeouts >= 1 and cam.stats.failures == 0
    finally:
        cam.close()


# ================================================================ V4L2 / OpenCV seam
@pytest.fixture
def v4l2_world(monkeypatch):
    return FakeV4L2World().install(monkeypatch)


def v4l2_cfg(**kw):
    base = dict(name="cam", kind="v4l2", device=0, width=160, height=120, fps=50, read_timeout_s=0.3,
                open_timeout_s=0.5, reconnect_max_s=0.2)
    base.update(kw)
    return CameraConfig(**base)


def test_an_unplugged_webcam_fails_at_once_with_the_read_error_not_after_the_read_timeout(v4l2_world, caplog):
    """The grabber thread's failed read is the failure (with OpenCV's reason), reported when
    it happens: not, read_timeout_s (5 s here) later, as "no frame"."""
    caplog.set_level(logging.INFO, logger="mocapd.cameras")
    dev = v4l2_world.add(0)
    cam = open_camera(v4l2_cfg(read_timeout_s=5.0)).open()
    try:
        assert cam.read(2.0) is not None
        dev.unplug()
        assert wait_until(lambda: (cam.read(0.05), cam.stats.failures)[1] >= 1, timeout=3.0)
    finally:
        cam.close()
    msgs = [r.getMessage() for r in camera_warnings(caplog, "failed")]
    assert len(msgs) == 1 and "read returned no frame" in msgs[0]


def test_a_device_index_given_as_text_opens_that_index(v4l2_world):
    """``device = "0"`` in a TOML config is the index 0 (/dev/video0), as OpenCV takes it."""
    v4l2_world.add(0)
    with open_camera(v4l2_cfg(device="0")) as cam:
        assert cam.read(2.0) is not None
    assert v4l2_world.last_capture._dev is v4l2_world.devices[0]


def test_select_timeout_is_whole_seconds_not_below_the_read_timeout():
    from mocapd.drivers.cameras.cv2_capture import select_timeout_s

    assert [select_timeout_s(t) for t in (0.05, 0.3, 1.0, 1.2, 2.5, 3.0)] == [1, 1, 1, 2, 3, 3]


class _StubCap:
    """A VideoCapture whose read() returns ``img`` (what OpenCV gives for a 4-channel or grey
    stream) and no buffer time (CAP_PROP_POS_MSEC 0, as OpenCV reports when it has none)."""

    def __init__(self, img, pos_ms=0.0):
        self.img, self.pos_ms = img, pos_ms

    def read(self):
        return True, self.img.copy()

    def get(self, prop):
        return self.pos_ms if prop == cv2.CAP_PROP_POS_MSEC else 0.0

    def release(self):
        pass


def test_four_channel_and_grey_captures_come_out_in_bgr_order():
    """OpenCV's BGRA (B, G, R, A) drops the alpha and keeps B, G, R in place; grey is copied to
    all three channels."""
    from mocapd.drivers.cameras.cv2_capture import Capture

    bgra = np.zeros((2, 3, 4), np.uint8)
    bgra[..., 0], bgra[..., 1], bgra[..., 2], bgra[..., 3] = 10, 20, 30, 255
    img, dev_ms, _ = Capture(_StubCap(bgra), "stub").read()
    assert img.shape == (2, 3, 3) and img[0, 0].tolist() == [10, 20, 30]
    assert dev_ms is None                                  # POS_MSEC 0 = no buffer time
    grey = np.full((2, 3), 77, np.uint8)
    img, _, _ = Capture(_StubCap(grey, pos_ms=12.5), "stub").read()
    assert img.shape == (2, 3, 3) and (img == 77).all()


def test_a_read_that_returns_false_is_a_device_error_even_with_a_stale_image():
    """cv2.VideoCapture.read() → (False, img) is a failed read (some backends hand back the
    previous buffer with it): an error, never a frame."""
    from mocapd.drivers.cameras.cv2_capture import Capture

    class Failing(_StubCap):
        def read(self):
            return False, self.img.copy()

    with pytest.raises(DeviceIOError, match="stub: read returned no frame"):
        Capture(Failing(np.zeros((2, 2, 3), np.uint8)), "stub").read()


# ================================================================ OAK / depthai v3
@pytest.fixture
def oak_world(monkeypatch):
    world = FakeOakWorld()
    dai = make_fake_depthai(world)
    monkeypatch.setitem(sys.modules, "depthai", dai)
    world.dai = dai
    return world


def oak_cfg(**kw):
    base = dict(name="oak", kind="oak", width=160, height=120, fps=50, read_timeout_s=0.5, open_timeout_s=0.3,
                reconnect_max_s=0.2)
    base.update(kw)
    return CameraConfig(**base)


def _open_among_two(oak_world, monkeypatch, device):
    """Open ``device`` with two OAKs listed ("1.1" another, "1.3" the world's own): the first
    ``Device(...)`` call's arguments, and the world's DeviceInfo."""
    dai = oak_world.dai
    other = dai.DeviceInfo("1.1", "18443010D1AE7A1200")
    mine = dai.DeviceInfo("1.3", oak_world.mxid)
    monkeypatch.setattr(dai.Device, "getAllAvailableDevices", staticmethod(lambda: [other, mine]))
    opened = []
    real_init = dai.Device.__init__

    def init(self, *args):
        opened.append(args)
        real_init(self, *args)

    monkeypatch.setattr(dai.Device, "__init__", init)
    with open_camera(oak_cfg(device=device)) as cam:
        assert cam.read(1.0) is not None
    return opened, mine


def test_oak_opens_the_device_named_by_its_mxid_among_several(oak_world, monkeypatch):
    """depthai: ``Device(deviceInfo)`` opens that device, ``Device()`` whichever comes first. With
    two OAKs attached the configured MXID picks the right one."""
    opened, mine = _open_among_two(oak_world, monkeypatch, oak_world.mxid)
    assert opened and opened[0] and opened[0][0] is mine, opened


def test_oak_by_usb_port_name_is_found_by_discovery_not_taken_for_an_ip(oak_world, monkeypatch):
    """depthai names a USB OAK by its port path ("1.3"): dotted, but no address. It is looked up
    in the discovery list by name and opened by its DeviceInfo; ``Device("1.3")`` is not tried."""
    opened, mine = _open_among_two(oak_world, monkeypatch, "1.3")
    assert opened and opened[0] and opened[0][0] is mine, opened


def test_oak_by_ip_opens_a_poe_device_that_discovery_does_not_list(oak_world, monkeypatch):
    """A PoE OAK on another subnet is not in the discovery broadcast's list; depthai opens it
    by its IP (``Device("192.168.1.44")``)."""
    oak_world.mxid = "192.168.1.44"        # the fake's Device(str) accepts its own id: here the IP
    monkeypatch.setattr(oak_world.dai.Device, "getAllAvailableDevices", staticmethod(lambda: []))
    with open_camera(oak_cfg(device="192.168.1.44")) as cam:
        assert cam.read(1.0) is not None


def test_a_poe_oak_that_is_not_there_is_searched_for_no_longer_than_open_timeout_s(oak_world, monkeypatch):
    """depthai searches for a device given by IP for its search time (10 s by default): one
    attempt of a 2 s open_timeout_s took 10 s, and each reconnect of a lost PoE OAK as long.
    The search time is the camera's open_timeout_s (the user's DEPTHAI_SEARCH_TIMEOUT wins)."""
    monkeypatch.setenv("DEPTHAI_SEARCH_TIMEOUT", "")  # (so that the one the driver sets is undone after)
    monkeypatch.delenv("DEPTHAI_SEARCH_TIMEOUT")
    cam = open_camera(oak_cfg(device="192.168.1.44", open_timeout_s=2.0))
    try:
        with pytest.raises(DeviceNotAvailable, match="192.168.1.44"):
            cam.open()
    finally:
        cam.close()
    assert oak_world.searches and max(oak_world.searches) == 2000


def test_an_oak_that_is_listed_but_busy_is_not_available_and_retried(oak_world, monkeypatch):
    """depthai raises RuntimeError from ``Device(...)`` for a device another process holds
    (X_LINK_DEVICE_ALREADY_IN_USE): that is DeviceNotAvailable, retried until open_timeout_s,
    naming the reason, never a RuntimeError out of open()."""
    def busy(self, *args):
        raise RuntimeError("Failed to connect to device, error message: X_LINK_DEVICE_ALREADY_IN_USE")

    monkeypatch.setattr(oak_world.dai.Device, "__init__", busy)
    cam = open_camera(oak_cfg())
    try:
        with pytest.raises(DeviceNotAvailable, match="ALREADY_IN_USE") as ei:
            cam.open()
        assert "did not open within 0.3 s" in str(ei.value) and cam.stats.open_attempts >= 2
    finally:
        cam.close()


def test_depthai_timestamps_convert_to_integer_ns_exactly():
    from mocapd.drivers.cameras.oak import timedelta_to_ns

    td = datetime.timedelta(days=3, seconds=7, microseconds=123456)
    assert timedelta_to_ns(td) == ((3 * 86400 + 7) * 10**6 + 123456) * 1000
    assert timedelta_to_ns(datetime.timedelta(0)) == 0


def test_oak_hands_out_the_newest_queued_frame_not_the_oldest(oak_world):
    """After the reader was busy for several frame periods the non-blocking queue holds a
    backlog; the source drains it (tryGet) and delivers the newest frame, so latency stays one
    frame (the older ones are dropped)."""
    import time

    with open_camera(oak_cfg()) as cam:
        first = cam.read(1.0)
        assert first is not None
        time.sleep(10 / oak_world.fps)                    # busy for 10 frame periods
        f = cam.read(1.0)
        assert f is not None and f.meta["device_seq"] - first.meta["device_seq"] >= 2


class _DepthMsg:
    def __init__(self, t_ns, mm):
        self._t, self._mm = datetime.timedelta(microseconds=t_ns / 1000), mm

    def getTimestamp(self):
        return self._t

    def getFrame(self):
        return self._mm


class _Queue:
    def __init__(self, msgs):
        self.msgs = list(msgs)

    def tryGet(self):
        return self.msgs.pop(0) if self.msgs else None

    def get(self, timeout=None):
        return self.tryGet()


def test_oak_depth_is_paired_only_within_one_frame_period(oak_world):
    """Colour at t carries the depth frame nearest t; a depth frame more than one frame period
    (20 ms at 50 fps) away belongs to another instant and is not attached (None)."""
    from mocapd.drivers.cameras.oak import OakCamera

    cam = OakCamera(oak_cfg(depth=True))
    cam._offset_ns = 0
    t = 10_000 * MS
    cam._q_depth = _Queue([_DepthMsg(t - 30 * MS, np.full((2, 2), 1000, np.uint16))])
    assert cam._depth_for(t) is None                                  # 30 ms off: no depth
    cam._depth_buf.clear()
    cam._q_depth = _Queue([_DepthMsg(t - 30 * MS, np.full((2, 2), 1000, np.uint16)),
                           _DepthMsg(t + 4 * MS, np.full((2, 2), 2500, np.uint16))])
    d = cam._depth_for(t)
    assert d is not None and np.allclose(d, 2.5)                      # the nearest, in metres


# ================================================================ rotation
def test_rotate_turns_image_and_depth_clockwise_together():
    """``rotate`` turns each frame clockwise (config: "rotate frames clockwise by this many
    degrees"); the depth map turns with it, so it stays aligned pixel for pixel (90: a 96x72
    image becomes 72x96, and so does its depth)."""
    def first(rotate):
        cfg = CameraConfig(name="s", kind="synthetic", path="toy", width=96, height=72, realtime=False,
                           depth=True, rotate=rotate)
        with open_camera(cfg) as cam:
            return cam.read(1.0)

    f0 = first(0)
    assert f0.depth_m is not None and (f0.depth_m > 0).any()
    for deg, k in ((90, -1), (180, 2), (270, 1)):     # np.rot90 turns counter-clockwise for k > 0
        f = first(deg)
        assert np.array_equal(f.image_bgr, np.rot90(f0.image_bgr, k)), deg
        assert np.array_equal(f.depth_m, np.rot90(f0.depth_m, k)), deg


# ================================================================ files
class _ScriptedVideo:
    """cv2.VideoCapture on a container that gives each frame's time (CAP_PROP_POS_MSEC after
    the read, as OpenCV's FFmpeg backend does; 0 where the container has none), its rate
    and its announced frame count; ``decodes`` frames decode, then read() returns False."""

    def __init__(self, pos_ms, fps=30.0, count=None, decodes=None):
        self.pos_ms, self.fps = list(pos_ms), fps
        self.count = len(self.pos_ms) if count is None else count
        self.decodes = len(self.pos_ms) if decodes is None else decodes
        self.i = -1

    def isOpened(self):
        return True

    def read(self):
        if self.i + 1 >= self.decodes:
            return False, None
        self.i += 1
        return True, np.full((8, 8, 3), self.i % 256, np.uint8)

    def grab(self):
        ok, _ = self.read()
        return ok

    def retrieve(self):
        return (True, np.full((8, 8, 3), self.i % 256, np.uint8)) if self.i >= 0 else (False, None)

    def get(self, prop):
        if prop == cv2.CAP_PROP_POS_MSEC:
            return self.pos_ms[self.i] if 0 <= self.i < len(self.pos_ms) else 0.0
        if prop == cv2.CAP_PROP_FPS:
            return self.fps
        if prop == cv2.CAP_PROP_FRAME_COUNT:
            return float(self.count)
        return 0.0

    def release(self):
        pass


def _install_video(monkeypatch, tmp_path, **kw):
    from mocapd.drivers.cameras import cv2_capture

    path = tmp_path / "v.mp4"
    path.write_bytes(b"\0" * 16)        # open_file checks that the file exists
    monkeypatch.setattr(cv2_capture, "VideoCapture", lambda *a, **k: _ScriptedVideo(**kw))
    return path


def test_video_frame_times_follow_the_container_and_never_go_back(monkeypatch, tmp_path):
    """A variable-rate container (0, 100, 200 ms; then a frame without a time; then 400 ms): the
    container's times where they move forward; the frame without one is stamped after its
    predecessor, never at index / fps = 100 ms (a time going back breaks grouping and fitting)."""
    from mocapd.drivers.cameras.cv2_capture import VideoReader

    path = _install_video(monkeypatch, tmp_path, pos_ms=[0.0, 100.0, 200.0, 0.0, 400.0])
    pts = [t for _, t, _ in VideoReader(path)]
    assert pts[:3] == [0, 100 * MS, 200 * MS] and pts[4] == 400 * MS
    assert 200 * MS < pts[3] < 400 * MS
    assert all(b > a for a, b in zip(pts, pts[1:], strict=False))


def test_a_variable_rate_video_read_late_judges_each_frame_by_its_own_time(monkeypatch, tmp_path):
    """A variable-rate video played in real time and read late: whether a frame is past its
    time was judged on a guess, the last frame's time + one period, so the first frame after
    a pause in the recording (0, 33, 67 ms, then 1000 ms) was skipped as 40 ms late though it
    was due a second later; its own time, known once grabbed, decides. On a virtual clock."""
    from mocapd.drivers.cameras import files

    c = VirtualClock()
    fake_time = types.SimpleNamespace(monotonic=c.monotonic, sleep=c.sleep, monotonic_ns=c.monotonic_ns)
    monkeypatch.setattr(cam_base, "time", fake_time)
    monkeypatch.setattr(files, "time", fake_time)
    path = _install_video(monkeypatch, tmp_path, pos_ms=[0.0, 1000 / 30, 2000 / 30, 1000.0, 1000 + 1000 / 30,
                                                                  1000 + 2000 / 30])
    with open_camera(CameraConfig(name="v", kind="video", path=str(path), realtime=True, fps=30)) as cam:
        first = cam.read(1.0)
        c.sleep(0.14)                                 # frames 1 and 2 are more than a period past
        f = cam.read(2.0)
        g = cam.read(2.0)
    # then the sparse grid of files.SPARSE_STRIDE periods for a second: 4 (slot 31) is off it
    assert [f.meta["index"], g.meta["index"]] == [3, 5] and cam.late_skipped == 3
    assert f.timestamp_ns - first.timestamp_ns == 1000 * MS       # delivered when its time came
    assert int(f.image_bgr[0, 0, 0]) == 3 and int(g.image_bgr[0, 0, 0]) == 5   # the frames named


def test_a_video_one_frame_short_is_whole_two_short_is_incomplete(monkeypatch, tmp_path):
    """OpenCV's frame count is an estimate for some containers: one frame short of it is not
    reported; two or more is (``incomplete`` names where decoding stopped)."""
    for decodes, note in ((9, False), (8, True)):
        path = _install_video(monkeypatch, tmp_path, pos_ms=[i * 1000 / 30 for i in range(10)], decodes=decodes)
        with open_camera(CameraConfig(name="v", kind="video", path=str(path), realtime=False)) as cam:
            n = 0
            while cam.read(1.0) is not None:
                n += 1
            assert n == decodes
            if note:
                assert "after 8 of 10 frames" in cam.incomplete
            else:
                assert cam.incomplete is None


def _image_folder(folder, n, bad=()):
    folder.mkdir()
    for i in range(n):
        p = folder / f"f{i:03d}.png"
        if i in bad:
            p.write_bytes(b"not a png")
        else:
            cv2.imwrite(str(p), np.full((6, 8, 3), 10 * i, np.uint8))
    return folder


def test_image_folder_frames_sit_at_index_over_fps_from_the_epoch_and_a_bad_image_keeps_its_slot(tmp_path):
    """Image i is at epoch + i / fps (25 fps: 40 ms apart, the first at the epoch itself); an
    image that does not decode is skipped, counted once, and the next one keeps its own time."""
    from mocapd.drivers.cameras import sync_timelines

    folder = _image_folder(tmp_path / "imgs", 5, bad={2})
    cam = open_camera(CameraConfig(name="i", kind="images", path=str(folder), realtime=False, fps=25)).open()
    try:
        epoch = sync_timelines([cam])
        frames = [cam.read(1.0) for _ in range(4)]
        assert cam.read(0.1) is None and cam.at_end
    finally:
        cam.close()
    assert [f.meta["index"] for f in frames] == [0, 1, 3, 4]
    assert [f.timestamp_ns - epoch for f in frames] == [0, 40 * MS, 120 * MS, 160 * MS]
    assert [f.meta["pts_ns"] for f in frames] == [0, 40 * MS, 120 * MS, 160 * MS]
    assert cam.skipped == 1


def test_a_file_played_at_recorded_timing_honours_the_read_timeout(tmp_path, monkeypatch):
    """At 1 fps the next image is due 1 s after the first: read(0.1) returns None after 0.1 s
    (the caller's timeout), not after sleeping to the frame; the frame comes at its time. On a
    virtual clock shared by the base class and the file source."""
    from mocapd.drivers.cameras import files

    c = VirtualClock()
    fake_time = types.SimpleNamespace(monotonic=c.monotonic, sleep=c.sleep, monotonic_ns=c.monotonic_ns)
    monkeypatch.setattr(cam_base, "time", fake_time)
    monkeypatch.setattr(files, "time", fake_time)
    folder = _image_folder(tmp_path / "imgs", 3)
    cam = open_camera(CameraConfig(name="i", kind="images", path=str(folder), realtime=True, fps=1,
                                   read_timeout_s=0.05)).open()
    try:
        f0 = cam.read(1.0)
        t0 = c.t
        assert f0 is not None and f0.timestamp_ns == c.monotonic_ns()
        assert cam.read(0.1) is None
        assert c.t - t0 == pytest.approx(0.1, abs=1e-6)
        f1 = cam.read(2.0)
        assert f1 is not None and f1.timestamp_ns - f0.timestamp_ns == 1_000_000_000
        assert c.monotonic_ns() == f1.timestamp_ns          # delivered when its time came
        assert cam.stats.failures == 0
    finally:
        cam.close()


# ================================================================ grouping
IMG = np.zeros((4, 4, 3), np.uint8)


def fr(cam, t_ms, seq=0):
    return Frame(cam, IMG, int(t_ms * MS), seq)


def test_a_set_is_stamped_with_the_mean_capture_time_of_its_frames():
    g = FrameGrouper(["a", "b", "c"], tolerance_ms=8, max_wait_ms=40)
    for cam, t in (("a", 100), ("b", 104), ("c", 103)):
        g.push(fr(cam, t), now_ns=110 * MS)
    (s,) = g.poll(now_ns=111 * MS)
    assert s.complete and s.timestamp_ns == (100 + 104 + 103) * MS // 3
    g.push(fr("a", 133), now_ns=140 * MS)
    g.push(fr("c", 135), now_ns=140 * MS)
    (s,) = g.poll(now_ns=200 * MS)                     # b a gap: the mean of the two present
    assert s.gaps == ["b"] and s.timestamp_ns == 134 * MS


def test_frames_exactly_the_tolerance_apart_form_one_set():
    """``sync_tolerance_ms``: "frames within this of each other form one set" (8 ms included)."""
    g = FrameGrouper(["a", "b"], tolerance_ms=8, max_wait_ms=40)
    g.push(fr("a", 100), now_ns=100 * MS)
    g.push(fr("b", 108), now_ns=108 * MS)
    (s,) = g.poll(now_ns=109 * MS)
    assert s.complete


def test_a_frame_delivered_twice_is_late_not_a_second_set():
    """A camera that hands on the same capture again (same timestamp) after its set went out:
    dropped as late and counted, never a duplicate frame in a later set."""
    g = FrameGrouper(["a", "b"], tolerance_ms=5, max_wait_ms=40)
    g.push(fr("a", 100, seq=1), now_ns=100 * MS)
    g.push(fr("b", 100, seq=1), now_ns=100 * MS)
    assert len(g.poll(now_ns=101 * MS)) == 1
    g.push(fr("a", 100, seq=1), now_ns=102 * MS)
    assert g.stats["late"] == 1 and g.drops["late:a"] == 1
    assert g.flush() == []


def test_a_full_camera_queue_drops_its_oldest_frame_and_counts_it():
    """max_pending 3: the 4th and 5th frames of a camera nobody polls push out the two oldest,
    each counted as overflow for that camera; a frame arriving out of order into a full queue
    is the oldest and is the one dropped, never the newest."""
    g = FrameGrouper(["a", "b"], tolerance_ms=5, max_wait_ms=10, max_pending=3)
    for i in range(5):
        g.push(fr("a", 33 * i, seq=i), now_ns=33 * i * MS)
    assert g.stats["overflow"] == 2 and g.drops["overflow:a"] == 2 and g.drops["overflow:b"] == 0
    assert [s.frames["a"].seq for s in g.flush()] == [2, 3, 4]
    g = FrameGrouper(["a"], tolerance_ms=5, max_wait_ms=10, max_pending=3)
    for t in (33, 66, 99, 0):                          # the frame at 0 comes last
        g.push(fr("a", t), now_ns=100 * MS)
    assert g.drops["overflow:a"] == 1
    assert [s.frames["a"].timestamp_ns // MS for s in g.flush()] == [33, 66, 99]


# ================================================================ MCAP recordings
def _plain_mcap(path, n, *, period_ns=33_333_333, crcs=True, chunk_size=1 << 20, extra=None):
    """``n`` small JSON messages on /A/image in uncompressed chunks (compression ""), written by
    the mcap library; ``extra(w, sid, ch, i, t)`` may add messages after message i."""
    from mcap.writer import CompressionType, Writer

    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=chunk_size, compression=CompressionType.NONE, enable_crcs=crcs)
        w.start(profile="", library="test")
        sid = w.register_schema("foxglove.CompressedImage", "jsonschema", b"{}")
        ch = w.register_channel("/A/image", "json", sid)
        for i in range(n):
            t = i * period_ns
            w.add_message(ch, log_time=t, publish_time=t, data=json.dumps({"seq": i, "pad": "x" * 40}).encode())
            if extra is not None:
                extra(w, sid, ch, i, t)
        w.finish()


def _chunks(path):
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        return sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


def test_a_chunk_whose_crc_does_not_match_is_damaged_not_read_as_whole(tmp_path):
    """MCAP: a Chunk's ``uncompressed_crc`` is the CRC-32 of its records; a mismatch means the
    chunk is corrupt. In an uncompressed chunk a flipped byte inside a message's payload still
    parses, so only the CRC tells: the chunk is skipped and named, the file is not complete.
    A CRC of 0 means "not computed" (the spec): such a file reads whole."""
    from mocapd.drivers.recording import read_recording

    path = tmp_path / "p.mcap"
    _plain_mcap(path, 30, chunk_size=600)
    chunks = _chunks(path)
    assert len(chunks) >= 3
    c = chunks[1]
    data = bytearray(path.read_bytes())
    i = data.index(b"xxxxxxxx", c.chunk_start_offset)       # a payload byte inside that chunk
    assert i < c.chunk_start_offset + c.chunk_length
    data[i] = ord("y")
    path.write_bytes(bytes(data))
    r = read_recording(path, images=False)
    assert not r.complete and len(r.report.damaged) == 1 and f"byte {c.chunk_start_offset}" in r.report.damaged[0]
    assert r.report.topics["/A/image"] < 30 and r.lost_bytes == c.chunk_length
    nocrc = tmp_path / "nocrc.mcap"
    _plain_mcap(nocrc, 30, chunk_size=600, crcs=False)
    r = read_recording(nocrc, images=False)
    assert r.complete and r.report.topics["/A/image"] == 30


def test_a_cut_in_the_last_message_counts_the_whole_messages_before_it(tmp_path):
    """Ten messages in one uncompressed chunk, the file cut in the middle of the tenth: the
    partial chunk held nine whole messages (Message records, not the Schema and Channel
    records before them), lost up to the chunk's end time (message 9's)."""
    from mocapd.drivers.recording import read_recording

    path = tmp_path / "p.mcap"
    _plain_mcap(path, 10)
    (c,) = _chunks(path)
    data = path.read_bytes()
    msg_record = 9 + 2 + 4 + 8 + 8 + len(json.dumps({"seq": 9, "pad": "x" * 40}))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: c.chunk_start_offset + c.chunk_length - msg_record // 2])
    r = read_recording(cut, images=False)
    rep = r.report
    assert not r.complete and "ends inside a record" in rep.error and rep.messages == 0
    assert rep.lost_messages == 9
    assert rep.lost_until_ns == 9 * 33_333_333
    assert rep.read_bytes == c.chunk_start_offset


def test_a_file_without_its_closing_magic_is_not_complete(tmp_path):
    """MCAP ends with the magic after the Footer; a file missing it was not finished."""
    from mocapd.drivers.recording import read_recording

    path = tmp_path / "p.mcap"
    _plain_mcap(path, 5)
    data = path.read_bytes()
    assert data.endswith(b"\x89MCAP0\r\n")
    path.write_bytes(data[:-8] + b"\0" * 8)
    r = read_recording(path, images=False)
    assert not r.complete and "closing magic" in r.report.error
    assert r.report.topics["/A/image"] == 5


def _jpeg_payload(img, t, seq, fmt="jpeg"):
    ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", img)
    assert ok
    return {"timestamp": {"sec": t // 10**9, "nsec": t % 10**9}, "frame_id": "A", "format": fmt, "seq": seq,
            "data": base64.b64encode(buf.tobytes()).decode()}


@contextlib.contextmanager
def _image_take(path, topics, start_ns: int):
    """An MCAP take as the recorder writes it (zstd chunks, the CompressedImage schema, the
    ``mocapd`` start metadata): yields (writer, {topic: channel id}); finished on exit."""
    from mcap.writer import CompressionType, Writer

    from mocapd.drivers.recording import SCHEMAS

    with open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile="", library="test")
        sid = w.register_schema("foxglove.CompressedImage", "jsonschema",
                                json.dumps(SCHEMAS["foxglove.CompressedImage"]).encode())
        ch = {t: w.register_channel(t, "json", sid) for t in topics}
        w.add_metadata("mocapd", {"start_monotonic_ns": str(start_ns)})
        yield w, ch
        w.finish()


def _take_with_depth(path, n, depth_shape=(32, 32), bad_depth=(), depth_time=None):
    """/A/image 32x32 JPEG and /A/depth 16-bit PNG (mm) at the same times, written by the mcap
    library as the recorder lays them out (each depth message right after its image). The depth
    messages of ``bad_depth`` carry data that is not a PNG or, with ``depth_time``, these time
    fields in place of their ``timestamp`` (their PNG stays whole)."""
    with _image_take(path, ("/A/image", "/A/depth"), 0) as (w, ch):
        img_ch, dep_ch = ch["/A/image"], ch["/A/depth"]
        for i in range(n):
            t = i * 33_333_333
            w.add_message(img_ch, log_time=t, publish_time=t,
                          data=json.dumps(_jpeg_payload(np.full((32, 32, 3), 20 * i, np.uint8), t, i)).encode())
            mm = np.full(depth_shape, 1000 + 100 * i, np.uint16)
            p = _jpeg_payload(mm, t, i, fmt="png")
            if i in bad_depth and depth_time is not None:
                del p["timestamp"]
                p.update(depth_time)
            elif i in bad_depth:
                p["data"] = base64.b64encode(b"not a png").decode()
            w.add_message(dep_ch, log_time=t, publish_time=t, data=json.dumps(p).encode())


def test_replayed_frames_carry_their_recorded_depth_in_metres(tmp_path):
    path = tmp_path / "d.mcap"
    _take_with_depth(path, 4)
    with open_camera(CameraConfig(name="A", kind="mcap", path=str(path), realtime=False)) as cam:
        got = [cam.read(1.0) for _ in range(4)]
        assert cam.read(0.1) is None
    for i, f in enumerate(got):
        assert f.depth_m is not None and np.allclose(f.depth_m, (1000 + 100 * i) / 1000), i


def test_a_recording_read_late_in_real_time_skips_frames_undecoded_with_their_depth(tmp_path, monkeypatch):
    """Played in real time and read late, a recording drops the frames past their time as a
    file does (files._TimelineSource._late): their images are not decoded, their depth goes
    with them, and the frame delivered next carries its own depth."""
    from mocapd.drivers.cameras import files, mcap_replay

    monkeypatch.setattr(files, "MAX_SKIP_RUN_NS", 10**10)  # (the cap on a run: test_cameras_contract)
    monkeypatch.setattr(files, "time", pacing := PacingSpy())
    path = tmp_path / "d.mcap"
    _take_with_depth(path, 12)                        # (its images are 20 * seq: 12 at most)
    decoded = []
    dec = mcap_replay.decode_image
    monkeypatch.setattr(mcap_replay, "decode_image", lambda p: decoded.append(p["seq"]) or dec(p))
    with open_camera(CameraConfig(name="A", kind="mcap", path=str(path), realtime=True)) as cam:
        first = cam.read(1.0)
        time.sleep(4.5 * 0.0333)                      # 4 more frames come due meanwhile
        reads = [timed_read(cam, pacing) for _ in range(2)]
    (f, _, _, skipped, _), (g, *_) = reads
    i, j = f.meta["recorded_seq"], g.meta["recorded_seq"]
    # j is i + 1 unless the read of f took a frame period too long
    assert i >= 4 and skipped == i - 1 and j == 2 + cam.late_skipped
    for read in reads:
        assert_caught_up(read, first.timestamp_ns, 33_333_333)
    assert decoded == [0, i, j] and cam.skipped == cam.skipped_depth == 0
    for fr in (first, f, g):
        k = fr.meta["recorded_seq"]
        assert np.allclose(fr.depth_m, (1000 + 100 * k) / 1000), k


def test_a_recording_sparser_than_its_period_plays_a_frame_a_slot_of_the_sparse_grid_every_pass(
        tmp_path, monkeypatch):
    """A recording whose frames are sparser than its period (mocapd's own live takes drop
    frames), looped in real time while another source of its timeline keeps falling behind
    (the timeline plays the sparse grid): only frames at an exact multiple of the grid were
    played, each other skipped however early, so once the loop offset moved the frames off
    the grid a pass played none (live: 93 frames on the first pass, ~4 on the second, the
    camera down for ~30 s). Now the first frame of each slot of the grid is played: one a
    slot, every pass, each when its time comes. On a virtual clock."""
    from mocapd.drivers.cameras import files

    c = VirtualClock()
    fake_time = types.SimpleNamespace(monotonic=c.monotonic, sleep=c.sleep, monotonic_ns=c.monotonic_ns)
    monkeypatch.setattr(cam_base, "time", fake_time)
    monkeypatch.setattr(files, "time", fake_time)
    period = 33_333_333
    path = tmp_path / "r.mcap"
    with _image_take(path, ("/A/image",), 0) as (w, ch):
        for i in range(6):  # a 30 fps camera that recorded every other frame
            t = 2 * i * period
            w.add_message(ch["/A/image"], log_time=t, publish_time=t,
                          data=json.dumps(_jpeg_payload(np.full((8, 8, 3), 20 * i, np.uint8), t, i)).encode())
    data = path.read_bytes()
    (summary_start,) = struct.unpack_from("<Q", data, len(data) - 8 - 20)  # the Footer's
    path.write_bytes(data[:summary_start])  # cut off, as the live take: its period is fps's
    tl = files.Timeline(epoch_ns=(epoch := c.monotonic_ns()))
    got = []
    with open_camera(CameraConfig(name="A", kind="mcap", path=str(path), realtime=True, loop=True,
                                  fps=30)) as cam:  # fmt: skip
        cam.join_timeline(tl)
        for _ in range(18):
            tl.fell_behind(False)  # the other source: the grid stays at SPARSE_STRIDE periods
            f = cam.read(1.0)
            assert f is not None and tl.stride(c.monotonic_ns()) == files.SPARSE_STRIDE == 2
            assert f.timestamp_ns == c.monotonic_ns() == epoch + f.meta["pts_ns"]  # at its time
            got.append((cam.loops, round(f.meta["pts_ns"] / period)))
    # each pass 11 periods on (the last frame + a period); a pass's first frame shares the
    # slot of two periods with the last one before it on odd passes: skipped there
    assert got == [*((0, k) for k in range(0, 11, 2)), *((1, k) for k in range(13, 22, 2)),
                   *((2, k) for k in range(22, 33, 2)), (3, 35)]  # fmt: skip
    assert cam.late_skipped == 2 and cam.incomplete is not None


def test_a_depth_message_that_does_not_decode_costs_the_depth_not_the_frame(tmp_path):
    """The frame plays without depth; ``skipped`` counts frames, and no frame was skipped;
    ``skipped_depth`` counts the depth image."""
    path = tmp_path / "d.mcap"
    _take_with_depth(path, 4, bad_depth={1})
    with open_camera(CameraConfig(name="A", kind="mcap", path=str(path), realtime=False)) as cam:
        got = [cam.read(1.0) for _ in range(4)]
        assert cam.skipped == 0 and cam.skipped_depth == 1
    assert [f.meta["recorded_seq"] for f in got] == [0, 1, 2, 3]
    assert got[1].depth_m is None and got[2].depth_m is not None


def test_a_depth_map_of_another_size_is_left_out_not_fatal_to_the_read(tmp_path):
    """A depth image that does not match its colour frame's size (a foreign writer, a
    resolution change) cannot be attached to it: the frames are read without it, the rest of
    the recording is not lost."""
    from mocapd.drivers.recording import read_recording

    path = tmp_path / "d.mcap"
    _take_with_depth(path, 3, depth_shape=(16, 16))
    r = read_recording(path)
    assert r.complete and len(r.frames["A"]) == 3 and all(f.depth_m is None for f in r.frames["A"])


def test_a_depth_map_with_colour_channels_costs_the_depth_not_the_rest_of_the_take(tmp_path, caplog):
    """A 3-channel PNG of the frame's size on /A/depth (a foreign writer): it was attached as
    depth, the Frame refused its (H, W, 3) shape and the ValueError left read(), so the
    pipeline ended the camera there. Now the frames play without it. It was then dropped
    unnamed and uncounted (read_recording names it in bad_messages): each is named once, as a
    depth message that does not decode is, and counted in ``skipped_depth``, also when the
    take loops."""
    path = tmp_path / "d.mcap"
    _take_with_depth(path, 3, depth_shape=(32, 32, 3))
    caplog.set_level(logging.WARNING, logger="mocapd.cameras")
    with open_camera(CameraConfig(name="A", kind="mcap", path=str(path), realtime=False)) as cam:
        got = [cam.read(1.0) for _ in range(3)]
        assert cam.read(0.1) is None and cam.at_end and cam.skipped == 0 and cam.skipped_depth == 3
    assert [f.meta["recorded_seq"] for f in got] == [0, 1, 2]
    assert all(f.depth_m is None for f in got)
    named = camera_warnings(caplog, "/A/depth message")
    assert len(named) == 3 and all("3 channels, not one" in r.getMessage() for r in named)
    assert [f"(seq {i})" in r.getMessage() for i, r in enumerate(named)] == [True] * 3
    caplog.clear()
    with open_camera(CameraConfig(name="A", kind="mcap", path=str(path), realtime=False, loop=True)) as cam:
        got = [cam.read(1.0) for _ in range(9)]  # three passes
        assert cam.skipped_depth == 3 and all(f.depth_m is None for f in got)
    assert len(camera_warnings(caplog, "/A/depth message")) == 3


def test_a_depth_map_of_another_size_than_its_frame_is_named_and_counted(tmp_path, caplog):
    """A 16-bit depth PNG of 24x16 beside 32x32 frames: no depth per pixel of the frame, so the
    frame plays without it, as before; it had been dropped unnamed and uncounted. Now it is named
    once and counted in ``skipped_depth``, as a depth image that does not decode is."""
    path = tmp_path / "d.mcap"
    _take_with_depth(path, 3, depth_shape=(16, 24))
    caplog.set_level(logging.WARNING, logger="mocapd.cameras")
    with open_camera(CameraConfig(name="A", kind="mcap", path=str(path), realtime=False)) as cam:
        got = [cam.read(1.0) for _ in range(3)]
        assert cam.read(0.1) is None and cam.skipped == 0 and cam.skipped_depth == 3
    assert all(f.depth_m is None for f in got)
    named = camera_warnings(caplog, "/A/depth message")
    assert len(named) == 3 and all("a 24x16 depth image for a 32x32 frame" in r.getMessage() for r in named)


@pytest.mark.parametrize("stamp", [{"timestamp_ns": "soon"}, {"timestamp_ns": 2**70}, {"timestamp": {"sec": 0}}],
                         ids=["not a number", "outside int64", "no nsec"])
def test_a_depth_message_whose_time_does_not_read_is_named_and_counted(tmp_path, caplog, stamp):
    """A depth message whose time does not read did not pair with its frame, and was then passed
    over as a message of another topic: dropped unnamed and uncounted (read_recording names it
    in bad_messages). Now it is named once, as a depth image that does not decode is, and counted
    in ``skipped_depth``, also when the take loops; its frame plays, without depth."""
    from mocapd.drivers.recording import read_recording

    path = tmp_path / "d.mcap"
    _take_with_depth(path, 3, bad_depth={1}, depth_time=stamp)
    caplog.set_level(logging.WARNING, logger="mocapd.cameras")
    with open_camera(CameraConfig(name="A", kind="mcap", path=str(path), realtime=False)) as cam:
        got = [cam.read(1.0) for _ in range(3)]
        assert cam.read(0.1) is None and cam.skipped == 0 and cam.skipped_depth == 1
    assert [f.meta["recorded_seq"] for f in got] == [0, 1, 2]
    assert [f.depth_m is None for f in got] == [False, True, False]
    named = camera_warnings(caplog, "/A/depth message")
    assert len(named) == 1 and "/A/depth message at 0.033 s (seq 1) does not decode" in named[0].getMessage()
    caplog.clear()
    with open_camera(CameraConfig(name="A", kind="mcap", path=str(path), realtime=False, loop=True)) as cam:
        got = [cam.read(1.0) for _ in range(9)]  # three passes
        assert cam.skipped_depth == 1 and [f.depth_m is None for f in got] == [False, True, False] * 3
    assert len(camera_warnings(caplog, "/A/depth message")) == 1
    r = read_recording(path)  # the same message, named the same way there
    assert len(r.report.bad_messages) == 1 and r.report.bad_messages[0].startswith("/A/depth at 0.033 s: ")
    assert [f.depth_m is None for f in r.frames["A"]] == [False, True, False]


def test_a_depth_message_without_a_time_pairs_with_its_frame_by_its_log_time(tmp_path):
    """A depth message with no time in its payload: read_recording takes its log time (as for a
    frame) and puts it on its frame; replay took 0, so that frame played without it, unnamed.
    Now replay pairs it by its log time too."""
    from mocapd.drivers.recording import read_recording

    path = tmp_path / "d.mcap"
    _take_with_depth(path, 3, bad_depth={1}, depth_time={})
    with open_camera(CameraConfig(name="A", kind="mcap", path=str(path), realtime=False)) as cam:
        got = [cam.read(1.0) for _ in range(3)]
        assert cam.read(0.1) is None and cam.skipped == 0 and cam.skipped_depth == 0
    assert got[1].depth_m is not None and np.allclose(got[1].depth_m, 1.1)
    r = read_recording(path)
    assert not r.report.bad_messages and np.allclose(r.frames["A"][1].depth_m, 1.1)


@pytest.mark.parametrize("stamp", ['"timestamp_ns": Infinity', '"timestamp": {"sec": 1e400, "nsec": 0}',
                                   '"timestamp_ns": 1180591620717411303424'])
def test_a_frame_time_that_is_no_int64_nanosecond_count_is_skipped_and_the_take_plays_on(tmp_path, stamp):
    """JSON reads Infinity and 1e400 as float infinity: int() raised OverflowError, which left
    read() and ended the camera at that frame. A time of 2^70 ns was passed on: it overflowed
    the jump gate's int64 arithmetic (the fusion thread ended) and every later frame was "out of
    order". Each is a frame that does not decode: skipped, named, counted; the frames after it
    keep their times."""
    path = tmp_path / "t.mcap"
    with _image_take(path, ("/A/image",), 0) as (w, ch):
        for i in range(4):
            t = i * 33_333_333
            data = json.dumps(_jpeg_payload(np.full((32, 32, 3), 20 * i, np.uint8), t, i))
            if i == 1:
                data = data[:-1] + ", " + stamp + "}" if "_ns" in stamp else data.replace(
                    '"timestamp": {"sec": 0, "nsec": 33333333}', stamp)
            w.add_message(ch["/A/image"], log_time=t, publish_time=t, data=data.encode())
    with open_camera(CameraConfig(name="A", kind="mcap", path=str(path), realtime=False)) as cam:
        got = [cam.read(1.0) for _ in range(3)]
        assert cam.read(0.1) is None and cam.at_end and cam.skipped == 1
    assert [f.meta["recorded_seq"] for f in got] == [0, 2, 3]
    assert [f.meta["recorded_ts_ns"] for f in got] == [0, 66_666_666, 99_999_999]


def test_a_new_camera_model_mid_take_is_recorded_and_replayed_from_then_on(tmp_path):
    """foxglove.CameraCalibration is written whenever a frame's model is new (a re-calibration,
    a zoom): both are in the file, and the replay's frames carry the model of their time."""
    from mocapd.calibration.camera import CameraModel
    from mocapd.drivers.recording import McapRecorder, iter_recording

    m1 = CameraModel.from_fov("a", (32, 24), 60.0)
    m2 = CameraModel.from_fov("a", (32, 24), 40.0)
    path = tmp_path / "m.mcap"
    with McapRecorder(path) as rec:
        for i in range(4):
            img = np.full((24, 32, 3), 30 * i, np.uint8)
            rec.write_frame(Frame("a", img, 10**9 + i * 33_333_333, i, camera_model=m1 if i < 2 else m2))
    infos = [m.payload for m in iter_recording(path, topics={"/a/calibration"})]
    assert [round(p["K"][0], 6) for p in infos] == [round(m1.K[0, 0], 6), round(m2.K[0, 0], 6)]
    with open_camera(CameraConfig(name="a", kind="mcap", path=str(path), realtime=False)) as cam:
        fx = [cam.read(1.0).camera_model.K[0, 0] for _ in range(4)]
    assert np.allclose(fx, [m1.K[0, 0]] * 2 + [m2.K[0, 0]] * 2)


def test_a_looping_source_longer_than_the_rig_loop_never_starts_its_next_pass_before_its_end(
        monkeypatch, tmp_path):
    """A video of unknown length (8 frames, no frame count) looping beside a folder of 5 images:
    the rig's loop is 5 frames long, but the video's second pass starts where its first pass
    ended (8 frames on), never inside it: its frame times keep increasing."""
    from mocapd.drivers.cameras import sync_timelines

    period = round(1e9 / 30)
    path = _install_video(monkeypatch, tmp_path, pos_ms=[i * 1000 / 30 for i in range(8)], count=0)
    folder = _image_folder(tmp_path / "imgs", 5)
    vid = open_camera(CameraConfig(name="v", kind="video", path=str(path), realtime=False, loop=True)).open()
    img = open_camera(CameraConfig(name="i", kind="images", path=str(folder), realtime=False, loop=True,
                                   fps=30)).open()
    try:
        sync_timelines([vid, img])
        pts = [vid.read(1.0).meta["pts_ns"] for _ in range(10)]
        img_pts = [img.read(1.0).meta["pts_ns"] for _ in range(6)]
    finally:
        vid.close()
        img.close()
    assert all(b > a for a, b in zip(pts, pts[1:], strict=False)), pts
    assert pts[8] == round(7 * 1000 / 30 * 1e6) + period       # its own end: last pts + a period
    assert img_pts[5] == round(4e9 / 30) + period              # the folder wraps at its own end


def _two_camera_take(path):
    """Cameras A and B of one take, written as a recorder does when B's frames reach it later
    than A's: A's frame at 1.000 s is the first message (the stored start), B's frame of 0.990 s
    comes after it in the file."""
    with _image_take(path, ("/A/image", "/B/image"), 10**9) as (w, ch):
        for i in range(4):
            for c, t0 in (("A", 1_000_000_000), ("B", 990_000_000)):
                t = t0 + i * 33_333_333
                p = _jpeg_payload(np.full((16, 16, 3), 40 * i, np.uint8), t, i)
                p["frame_id"] = c
                w.add_message(ch[f"/{c}/image"], log_time=t, publish_time=t, data=json.dumps(p).encode())


def test_the_cameras_of_a_recording_replay_with_their_recorded_offset(tmp_path):
    """B's frames were captured 10 ms before A's: replayed on one timeline they stay 10 ms
    apart (the stored start is within START_SLACK_NS of B's first frame, so both count from it),
    not shifted onto each other."""
    from mocapd.drivers.cameras import sync_timelines

    path = tmp_path / "ab.mcap"
    _two_camera_take(path)
    cams = [open_camera(CameraConfig(name=c, kind="mcap", path=str(path), realtime=False)).open() for c in "AB"]
    try:
        sync_timelines(cams)
        a, b = ([cam.read(1.0) for _ in range(4)] for cam in cams)
    finally:
        for cam in cams:
            cam.close()
    assert [fa.timestamp_ns - fb.timestamp_ns for fa, fb in zip(a, b, strict=True)] == [10_000_000] * 4
    assert [f.meta["pts_ns"] for f in a] == [i * 33_333_333 for i in range(4)]


def test_a_replay_of_such_a_take_records_every_frame(tmp_path):
    """B's first frame lies 10 ms before the take's start, so a lossless replay stamps it -10 ms:
    handed to the MCAP writer (unsigned times) it made the close fail and the replay's whole
    recording was lost (a footer-less file, no message). It is recorded at 0, as its payload's
    time already was, with a warning, and every frame of both cameras is there."""
    from mocapd.daemon.replay import replay_config, run_replay
    from mocapd.drivers.recording import read_recording

    path = tmp_path / "ab.mcap"
    _two_camera_take(path)
    run_replay(replay_config([path], outputs=False), fast=True, out_recording=tmp_path / "out.mcap")
    r = read_recording(tmp_path / "out.mcap")
    assert r.complete and {k: len(v) for k, v in r.frames.items()} == {"A": 4, "B": 4}
    assert [f.timestamp_ns for f in r.frames["B"]][:2] == [0, 23_333_333]


def test_after_a_damaged_first_chunk_the_frames_keep_their_schema_and_are_read(tmp_path):
    """The first chunk carries the Schema and Channel records; skipped, they come from the
    summary section, and a Channel names its schema by id, so the schemas must be known first:
    else every image lost its schema (foxglove.CompressedImage) and read_recording found no frame."""
    from mocapd.daemon.config import RecordingConfig
    from mocapd.drivers.recording import McapRecorder, read_recording

    path = tmp_path / "c.mcap"
    with McapRecorder(path, RecordingConfig(chunk_bytes=3000)) as rec:
        for i in range(40):
            rec.write_frame(Frame("a", np.random.default_rng(i).integers(0, 255, (24, 32, 3), dtype=np.uint8),
                                  10**9 + i * 33_333_333, i))
    first = _chunks(path)[0]
    data = bytearray(path.read_bytes())
    data[first.chunk_start_offset + first.chunk_length - 20] ^= 0xFF
    path.write_bytes(bytes(data))
    r = read_recording(path)
    assert len(r.report.damaged) == 1
    n = r.report.topics["/a/image"]
    assert 0 < n < 40 and len(r.frames.get("a", [])) == n


def _wall_clock_start_take(path, n, t0_ns, start_ns):
    with _image_take(path, ("/A/image",), start_ns) as (w, ch):
        for i in range(n):
            t = t0_ns + i * 33_333_333
            w.add_message(ch["/A/image"], log_time=t, publish_time=t,
                          data=json.dumps(_jpeg_payload(np.full((16, 16, 3), 40 * i, np.uint8), t, i)).encode())


def test_a_looped_recording_with_a_wall_clock_start_keeps_playing_from_its_first_frame(tmp_path):
    """A file whose stored start is on another clock (a wall-clock start, file-time frames)
    plays from its first frame; the loop's second pass must too, not jump to a time counted
    from the stored start."""
    path = tmp_path / "w.mcap"
    _wall_clock_start_take(path, 4, t0_ns=10**9, start_ns=1_700_000_000 * 10**9)
    with open_camera(CameraConfig(name="A", kind="mcap", path=str(path), realtime=False, loop=True)) as cam:
        pts = [cam.read(1.0).meta["pts_ns"] for _ in range(8)]
    assert pts == [i * 33_333_333 for i in range(8)]


def test_a_source_whose_first_frame_lies_after_the_start_is_due_at_once_when_it_opens_the_timeline(
        tmp_path, monkeypatch):
    """A recording's camera whose first frame is 0.5 s after the recording's start (pts 0.5 s),
    the first source on the shared timeline: that frame is due now (the epoch is set from it),
    stamped now, not 0.5 s in the future. On a virtual clock."""
    from mocapd.drivers.cameras import files

    c = VirtualClock()
    fake_time = types.SimpleNamespace(monotonic=c.monotonic, sleep=c.sleep, monotonic_ns=c.monotonic_ns)
    monkeypatch.setattr(cam_base, "time", fake_time)
    monkeypatch.setattr(files, "time", fake_time)
    path = tmp_path / "late.mcap"
    _wall_clock_start_take(path, 3, t0_ns=1_500_000_000, start_ns=1_000_000_000)
    cam = open_camera(CameraConfig(name="A", kind="mcap", path=str(path), realtime=True)).open()
    try:
        t_open = c.monotonic_ns()
        f = cam.read(1.0)
        assert f.meta["pts_ns"] == 500_000_000
        assert f.timestamp_ns == t_open and c.monotonic_ns() == t_open
        f2 = cam.read(1.0)
        assert f2.timestamp_ns - f.timestamp_ns == 33_333_333
    finally:
        cam.close()


def _small_take(path, n, period_ns=40_000_000, **writer_kw):
    """``n`` 8x8 JPEG frames on /A/image ``period_ns`` apart from 0, written by the mcap library
    (``writer_kw``: its Writer's options, e.g. no statistics in the summary)."""
    from mcap.writer import Writer

    from mocapd.drivers.recording import SCHEMAS

    with open(path, "wb") as fh:
        w = Writer(fh, **writer_kw)
        w.start(profile="", library="test")
        sid = w.register_schema("foxglove.CompressedImage", "jsonschema",
                                json.dumps(SCHEMAS["foxglove.CompressedImage"]).encode())
        ch = w.register_channel("/A/image", "json", sid)
        w.add_metadata("mocapd", {"start_monotonic_ns": "0"})
        for i in range(n):
            t = i * period_ns
            w.add_message(ch, log_time=t, publish_time=t,
                          data=json.dumps(_jpeg_payload(np.full((8, 8, 3), 9 * i, np.uint8), t, i)).encode())
        w.finish()
    return path


def _cut_at_the_summary(path):
    """The file up to its summary: every chunk whole, no summary, no footer (a take cut off
    as its recorder finished)."""
    data = path.read_bytes()
    summary_start = struct.unpack_from("<Q", data, len(data) - 8 - 29 + 9)[0]
    path.write_bytes(data[:summary_start])


@pytest.mark.parametrize("how", ["cut", "no statistics"])
def test_a_recording_without_a_summary_has_no_length_and_loops_at_the_configured_rate(tmp_path, how):
    """A take whose summary does not give its frame period (cut off before it, or written
    without statistics) announces no length and wraps one ``fps`` period after its last
    frame (as a live take cut off does: see the sparse-grid test above), the frames of each
    pass at their recorded spacing."""
    from mocapd.drivers.cameras.mcap_replay import McapCamera

    path = _small_take(tmp_path / "t.mcap", 3, use_statistics=how == "cut")
    if how == "cut":
        _cut_at_the_summary(path)
    cfg = CameraConfig(name="A", kind="mcap", path=str(path), realtime=False, loop=True, fps=10)
    assert McapCamera(cfg).span_ns() is None  # (asked before the open, as a rig's timeline may)
    with open_camera(cfg) as cam:
        pts = [cam.read(1.0).meta["pts_ns"] // 1_000_000 for _ in range(7)]
        assert (cam.incomplete is not None) == (how == "cut")
    assert pts == [0, 40, 80, 180, 220, 260, 360]


def test_a_recordings_length_is_its_summarys_and_a_one_frame_one_loops_at_the_configured_rate(tmp_path):
    """span_ns (asked before the open too, as a rig's timeline may) is the summary's last
    message + one frame period; one message gives no spacing: the config's fps."""
    from mocapd.drivers.cameras.mcap_replay import McapCamera

    path = _small_take(tmp_path / "three.mcap", 3)
    assert McapCamera(CameraConfig(name="A", kind="mcap", path=str(path), fps=10)).span_ns() == 120_000_000
    path = _small_take(tmp_path / "t.mcap", 1)
    cfg = CameraConfig(name="A", kind="mcap", path=str(path), realtime=False, loop=True, fps=10)
    assert McapCamera(cfg).span_ns() is None
    with open_camera(cfg) as cam:
        assert [cam.read(1.0).meta["pts_ns"] for _ in range(3)] == [0, 100_000_000, 200_000_000]


def test_a_file_that_is_not_an_mcap_fails_the_camera_open_naming_it(tmp_path):
    path = tmp_path / "take.mcap"
    path.write_bytes(b"a text file, not a recording")
    with pytest.raises(DeviceNotAvailable, match=rf"camera A: {path} is not an MCAP file"):
        open_camera(CameraConfig(name="A", kind="mcap", path=str(path), realtime=False)).open()


def test_a_looping_recording_damaged_between_passes_is_a_named_device_error(tmp_path):
    """The file is overwritten while it plays (a new take recorded to the same path, half
    written): the rewind's read names the file and what is wrong with it, as the open does."""
    path = _small_take(tmp_path / "t.mcap", 3)
    with open_camera(CameraConfig(name="A", kind="mcap", path=str(path), realtime=False, loop=True)) as cam:
        assert [cam.read(1.0).meta["recorded_seq"] for _ in range(3)] == [0, 1, 2]
        path.write_bytes(b"\x89MCAP0\r")  # cut inside its magic
        with pytest.raises(DeviceNotAvailable, match=rf"camera A: {path} is not an MCAP file"):
            cam.read(1.0)
