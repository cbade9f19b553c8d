"""Luxonis OAK cameras through the depthai v3 API (``kind = "oak"``).

Every depthai call of mocapd is in this module (the vendor seam; tests put a
fake ``depthai`` module with the v3 shape in ``sys.modules``). The pipeline:

- a ``Camera`` node on ``CAM_A`` (colour), ``build()`` then
  ``requestOutput((w, h), BGR888i, fps=...)`` and a small non-blocking output
  queue (``createOutputQueue(maxSize=2, blocking=False)``, read with
  ``tryGet`` and a bounded ``get(timeout)``);
- with ``depth = true``: two ``Camera`` nodes on ``CAM_B`` / ``CAM_C`` into a
  ``StereoDepth`` whose depth is aligned to the colour output itself (Luxonis' v3
  pattern: on RVC2 the colour output links to ``stereo.inputAlignTo``; on RVC4, which has
  no on-node alignment, an ``ImageAlign`` node takes the depth and aligns it to the colour
  output); stereo depth comes out undistorted, so it matches an undistorted colour image
  (see the calibration below). Each colour frame
  carries the nearest depth frame (uint16 mm → ``Frame.depth_m`` float32 m);
- intrinsics and distortion from ``device.readCalibration()`` at the output
  size (used unless the rig calibration gives this camera). Without a rig calibration,
  the output is undistorted on the device with depth, or for a lens calibrated as other
  than ``Perspective`` (fisheye: the pinhole model would misread its four coefficients),
  and reported with zero distortion and the device's camera matrix at the output size
  (depthai's undistortion is taken to keep the camera matrix: not checked on a device);
- ``ImgFrame.getTimestamp()`` is on depthai's host clock (``dai.Clock``);
  the offset to ``time.monotonic_ns()`` is measured at start-up, so frame
  times are host monotonic ns;
- a device given by IP (PoE) is opened by ``dai.Device(ip)``, whose search lasts depthai's
  ``DEPTHAI_SEARCH_TIMEOUT``: set (unless the environment has it) to the first camera's
  ``open_timeout_s`` (1 to 10 s, depthai's own), so one attempt keeps to its bound;
- an X_LINK error (or any depthai runtime error, or ``QueueException`` from a
  queue depthai closed) while reading is a device failure: the base class
  closes the pipeline and rebuilds it with back-off.
"""

from __future__ import annotations

import datetime
import ipaddress
import logging
import os
import time
from collections import deque

import numpy as np

from mocapd.daemon.errors import DeviceIOError, DeviceNotAvailable
from mocapd.drivers.cameras.base import CameraSource, RawFrame

log = logging.getLogger("mocapd.cameras")

STEREO_SIZE = (640, 400)
#: depthai's search time for a device given by name or IP (ms; read once per process, at its
#: first search; default 10 s)
SEARCH_TIMEOUT_ENV = "DEPTHAI_SEARCH_TIMEOUT"


def _import_depthai():
    try:
        import depthai
    except ImportError as e:
        raise DeviceNotAvailable(f"the depthai library is not installed ({e}); pip install depthai") from e
    return depthai


def timedelta_to_ns(td: datetime.timedelta) -> int:
    """A depthai timestamp (timedelta) as integer ns, without float rounding."""
    return ((td.days * 86400 + td.seconds) * 1_000_000 + td.microseconds) * 1000


def _is_ip(name: str) -> bool:
    """An IP address, not a USB port name: depthai names a USB device by its port path
    ("1.3", "1.1.2"), which has dots too but is no address."""
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


class OakCamera(CameraSource):
    """An OAK device: ``device`` is its MXID, its IP (PoE) or the USB port name depthai lists
    (``1.3``; default: the first one found)."""

    kind = "oak"

    def __init__(self, cfg, camera_model=None):
        super().__init__(cfg, camera_model)
        self._dai = None
        self._device = None
        self._pipeline = None
        self._q_color = None
        self._q_depth = None
        self._depth_buf: deque = deque(maxlen=4)
        self._offset_ns = 0
        self.builds = 0

    # ------------------------------------------------------------- open
    def _open_internal(self) -> None:
        dai = self._dai = _import_depthai()
        # what a lost device raises while reading: X_LINK errors (RuntimeError subclasses)
        # and, once depthai has closed the queues, MessageQueue.QueueException
        self._vendor_errors = (RuntimeError, getattr(dai.MessageQueue, "QueueException", RuntimeError))
        c = self.cfg
        want = None if c.device in (None, "") else str(c.device)
        try:
            if want is not None and _is_ip(want):      # a PoE device by IP: no discovery list
                # depthai searches for it for its search time, 10 s by default: one attempt of
                # a 5 s open_timeout_s took 10 s, each reconnect of a lost PoE OAK as long. The
                # first camera's open_timeout_s (1 to 10 s: depthai's own), unless the user's
                # environment sets it (booting and connecting have timeouts of their own)
                os.environ.setdefault(SEARCH_TIMEOUT_ENV, str(round(min(max(c.open_timeout_s, 1.0), 10.0) * 1000)))
                self._device = dai.Device(want)
            else:
                # discovery is quick; dai.Device() itself would search for ~10 s, past open_timeout_s
                listed = dai.Device.getAllAvailableDevices()
                found = [d for d in listed if want is None or want in (d.getDeviceId(), d.name)]
                if not found:
                    # (the ones there: a mistyped MXID, or another OAK's, is seen at once)
                    there = ", ".join(f"{d.getDeviceId()} ({d.name})" for d in listed)
                    raise DeviceNotAvailable(f"oak {want or '(any)'}: no such device available "
                                             f"(unplugged, or in use by another process)"
                                             + (f"; available: {there}" if there else ""))
                self._device = dai.Device(found[0])
        except RuntimeError as e:
            raise DeviceNotAvailable(f"oak {want or '(any)'}: {e}") from e
        try:
            self._build(dai)
        except RuntimeError as e:
            raise DeviceIOError(f"oak {self.name}: pipeline did not start: {e}") from e

    def _build(self, dai) -> None:
        c = self.cfg
        size = (c.width, c.height)
        calib = self._device.readCalibration() if self._given_model is None else None
        # an undistorted colour output: needed for aligned depth, and for a lens the pinhole
        # model cannot describe. With the rig's own calibration the image stays raw (that
        # calibration describes it; aligned depth is then off by the lens distortion)
        undistort = calib is not None and (
            bool(c.depth)
            or calib.getDistortionModel(dai.CameraBoardSocket.CAM_A) != dai.CameraModel.Perspective
        )
        p = self._pipeline = dai.Pipeline(self._device)
        cam = p.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_A)
        colour = cam.requestOutput(size, dai.ImgFrame.Type.BGR888i, fps=c.fps, enableUndistortion=undistort)
        self._q_color = colour.createOutputQueue(maxSize=2, blocking=False)
        self._q_depth = None
        if c.depth:
            left = p.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_B)
            right = p.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_C)
            stereo = p.create(dai.node.StereoDepth).build(
                left.requestOutput(STEREO_SIZE, fps=c.fps), right.requestOutput(STEREO_SIZE, fps=c.fps))
            if self._device.getPlatform() == dai.Platform.RVC4:
                align = p.create(dai.node.ImageAlign)
                stereo.depth.link(align.input)
                colour.link(align.inputAlignTo)
                depth_out = align.outputAligned
            else:
                colour.link(stereo.inputAlignTo)
                depth_out = stereo.depth
            self._q_depth = depth_out.createOutputQueue(maxSize=4, blocking=False)
        if calib is not None:
            self._device_model = self._read_model(calib, dai, undistorted=undistort)
        p.start()
        self.builds += 1
        self._offset_ns = time.monotonic_ns() - timedelta_to_ns(dai.Clock.now())
        self._depth_buf.clear()

    def _read_model(self, calib, dai, undistorted: bool = False):
        from mocapd.calibration.camera import CameraModel

        c = self.cfg
        K = np.asarray(calib.getCameraIntrinsics(dai.CameraBoardSocket.CAM_A, c.width, c.height), float)
        if undistorted:
            dist = np.zeros(5)
        else:
            dist = np.asarray(calib.getDistortionCoefficients(dai.CameraBoardSocket.CAM_A), float).ravel()
            if dist.size not in (4, 5, 8, 12, 14):
                dist = np.resize(dist, 14) if dist.size > 14 else np.concatenate([dist, np.zeros(14 - dist.size)])
        if c.rotate:
            log.warning("camera %s: rotate=%d with the device calibration; give a rig calibration for "
                        "the rotated image", self.name, c.rotate)
        return CameraModel(self.name, K, dist, (c.width, c.height))

    # ------------------------------------------------------------- read
    def _read_internal(self, timeout: float) -> RawFrame | None:
        if self._q_color is None:
            raise DeviceIOError(f"oak {self.name}: not open")
        try:
            msg = self._newest(self._q_color)
            if msg is None:
                msg = self._q_color.get(datetime.timedelta(seconds=max(0.0, timeout)))
                if msg is None:
                    return None
            img = msg.getCvFrame()
            ts_ns = timedelta_to_ns(msg.getTimestamp()) + self._offset_ns
            depth = self._depth_for(ts_ns) if self._q_depth is not None else None
        except self._vendor_errors as e:
            raise DeviceIOError(f"oak {self.name}: device lost ({type(e).__name__}: {e})") from e
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        seq = msg.getSequenceNum()
        meta = {"device_seq": seq, "device_ts_ns": ts_ns}
        if depth is not None and depth.shape != img.shape[:2]:
            import cv2

            depth = cv2.resize(depth, (img.shape[1], img.shape[0]), interpolation=cv2.INTER_NEAREST)
        # stale check on (pipeline build, sequence number): the number restarts at 0 with
        # each rebuilt pipeline, where a bare number could equal the last one before the loss
        return RawFrame(np.ascontiguousarray(img), ts_ns, (self.builds, seq), depth, meta)

    @staticmethod
    def _newest(q):
        last = None
        while True:
            m = q.tryGet()
            if m is None:
                return last
            last = m

    def _depth_for(self, ts_ns: int) -> np.ndarray | None:
        """The depth frame nearest the colour time (within one frame period)."""
        period = 1e9 / self.cfg.fps
        while True:
            m = self._q_depth.tryGet()
            if m is None:
                break
            self._depth_buf.append((timedelta_to_ns(m.getTimestamp()) + self._offset_ns, m))
        if not self._depth_buf or max(t for t, _ in self._depth_buf) < ts_ns - period / 2:
            m = self._q_depth.get(datetime.timedelta(seconds=period / 1e9))
            if m is not None:
                self._depth_buf.append((timedelta_to_ns(m.getTimestamp()) + self._offset_ns, m))
        if not self._depth_buf:
            return None
        t, m = min(self._depth_buf, key=lambda tm: abs(tm[0] - ts_ns))
        if abs(t - ts_ns) > period:
            return None
        mm = np.asarray(m.getFrame())
        return (mm.astype(np.float32) * 1e-3).reshape(mm.shape[:2])

    # ------------------------------------------------------------ close
    def _close_internal(self) -> None:
        p, self._pipeline = self._pipeline, None
        d, self._device = self._device, None
        self._q_color = self._q_depth = None
        for what, fn in (("pipeline", getattr(p, "stop", None)), ("device", getattr(d, "close", None))):
            if fn is None:
                continue
            try:
                fn()
            except Exception as e:  # noqa: BLE001 - release must not raise
                log.debug("oak %s: %s close: %s", self.name, what, e)
