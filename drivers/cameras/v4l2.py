"""V4L2 webcams through OpenCV (``kind = "v4l2"``).

A grabber thread per camera reads the device continuously (one-frame device
buffer, MJPG) and keeps only the newest frame in a single slot, so ``read``
returns the latest image with bounded latency and honours its timeout even
though ``VideoCapture.read`` blocks. The kernel's buffer timestamp
(``CAP_PROP_POS_MSEC``, CLOCK_MONOTONIC on Linux) is the capture time when it
is on the host monotonic clock; a timestamp that stops moving while ``read``
keeps returning True is a frozen device and counts as stale (see base).
"""

from __future__ import annotations

import logging
import threading

from mocapd.daemon.errors import DeviceIOError
from mocapd.drivers.cameras import cv2_capture
from mocapd.drivers.cameras.base import CameraSource, RawFrame

log = logging.getLogger("mocapd.cameras")


def device_ms_to_monotonic_ns(device_ms: float | None, host_ns: int, max_skew_s: float = 1.0) -> int:
    """The capture time: the kernel buffer time when it is on the host monotonic
    clock (within ``max_skew_s`` of the read), else the host time of the read."""
    if device_ms is None:
        return host_ns
    dev_ns = int(round(device_ms * 1e6))
    if 0 <= host_ns - dev_ns <= max_skew_s * 1e9:
        return dev_ns
    return host_ns


class _Grabber:
    """One capture and the thread that drains it into a single latest-frame slot."""

    def __init__(self, cap: cv2_capture.Capture, name: str):
        self.cap = cap
        self.cond = threading.Condition()
        self.latest: RawFrame | None = None
        self.error: str | None = None
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name=f"v4l2-{name}", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        n = 0
        try:
            while not self.stop.is_set():
                try:
                    img, dev_ms, t_ns = self.cap.read()
                except DeviceIOError as e:
                    with self.cond:
                        self.error = str(e)
                        self.cond.notify_all()
                    return
                n += 1
                raw = RawFrame(img, device_ms_to_monotonic_ns(dev_ms, t_ns), dev_ms, None,
                               {"device_ts_ms": dev_ms, "grab_index": n})
                with self.cond:
                    self.latest = raw
                    self.cond.notify_all()
        finally:
            # the thread that reads releases: a read hung in select() (a frozen UVC device)
            # returns within the select timeout, and the device is free for a reconnect at
            # once, whether or not shutdown() waited that long
            self.cap.release()

    def take(self, timeout: float) -> RawFrame | None:
        with self.cond:
            self.cond.wait_for(lambda: self.latest is not None or self.error is not None, timeout)
            if self.latest is not None:
                raw, self.latest = self.latest, None
                return raw
            if self.error is not None:
                raise DeviceIOError(self.error)
            return None

    def shutdown(self, join_s: float) -> bool:
        """Stop the thread (it releases the capture as it ends). False = still in a read."""
        self.stop.set()
        self.thread.join(join_s)
        return not self.thread.is_alive()


class V4L2Camera(CameraSource):
    """A webcam: ``device`` is an index or a ``/dev/v4l/by-id/...`` path (default 0)."""

    kind = "v4l2"

    def __init__(self, cfg, camera_model=None):
        super().__init__(cfg, camera_model)
        self._grabber: _Grabber | None = None
        self._mode_said = False

    def _open_internal(self) -> None:
        c = self.cfg
        cap = cv2_capture.open_device(0 if c.device is None else c.device, width=c.width, height=c.height,
                                      fps=c.fps, fourcc=c.fourcc, read_timeout_s=c.read_timeout_s)
        self._check_mode(cap)
        self._grabber = _Grabber(cap, self.name)

    def _check_mode(self, cap: cv2_capture.Capture) -> None:
        """Say once when the device gives another size or rate than configured: a UVC driver
        takes the nearest mode it has and OpenCV's set() still returns True, so a 1920x1080 at
        60 fps config ran at 640x480 and 30 fps without a word (the configured rate sets the
        rig's sync window; the frames' own size is used, a calibration of another adapted)."""
        try:
            w, h, fps = cap.mode()
        except Exception:  # noqa: BLE001 - a property the driver does not give: nothing to say
            return
        c = self.cfg
        size_off = w > 0 and h > 0 and (w, h) != (c.width, c.height)
        fps_off = fps > 0 and abs(fps - c.fps) > 0.5
        if (size_off or fps_off) and not self._mode_said:
            self._mode_said = True
            log.warning("camera %s (v4l2 %s): asked for %dx%d at %g fps, the device gives %dx%d at %g fps "
                        "(a mode it does not have); set width, height and fps to one it has (v4l2-ctl "
                        "--list-formats-ext lists them)", self.name, c.device if c.device is not None else 0,
                        c.width, c.height, c.fps, w, h, fps)  # fmt: skip

    def _read_internal(self, timeout: float) -> RawFrame | None:
        if self._grabber is None:
            raise DeviceIOError(f"camera {self.name}: not open")
        return self._grabber.take(timeout)

    def _close_internal(self) -> None:
        g, self._grabber = self._grabber, None
        if g is not None and not g.shutdown(cv2_capture.select_timeout_in_effect() + 0.5):
            log.warning("camera %s: grabber thread did not stop (driver hung); it releases the "
                        "capture when its read returns", self.name)  # fmt: skip
