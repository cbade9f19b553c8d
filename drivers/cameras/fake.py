"""A camera that needs nothing (``kind = "fake"``): a moving test pattern.

Frames are ``width`` x ``height`` BGR with a bright square that moves one step
per frame and the frame index written in the top-left corner; timing is
``fps`` (``realtime = false``: as fast as asked, stamped on the same
timeline). ``seed`` shifts the pattern so several fake cameras differ.
``unplugged`` can be set at run time to simulate a device that vanished.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from mocapd.daemon.errors import DeviceIOError, DeviceNotAvailable
from mocapd.drivers.cameras.base import RawFrame
from mocapd.drivers.cameras.files import _TimelineSource


def pattern_image(width: int, height: int, index: int, seed: int = 0) -> np.ndarray:
    """(H, W, 3) uint8: a gradient, a square moving with ``index`` and the index as text."""
    y, x = np.mgrid[0:height, 0:width]
    img = np.empty((height, width, 3), np.uint8)
    img[..., 0] = (x * 255 // max(1, width - 1)).astype(np.uint8)
    img[..., 1] = (y * 255 // max(1, height - 1)).astype(np.uint8)
    img[..., 2] = (37 * seed) % 256
    s = max(4, min(width, height) // 8)
    cx = (index * 7 + seed * 31) % max(1, width - s)
    cy = (index * 3 + seed * 17) % max(1, height - s)
    img[cy:cy + s, cx:cx + s] = 255
    cv2.putText(img, str(index), (4, max(12, height // 10)), cv2.FONT_HERSHEY_SIMPLEX,
                max(0.3, height / 480), (0, 0, 0), 1, cv2.LINE_AA)
    return img


class FakeCamera(_TimelineSource):
    """The test-pattern camera."""

    kind = "fake"
    detect_identical_frames = True

    def __init__(self, cfg, camera_model=None):
        super().__init__(cfg, camera_model)
        self._index = 0
        self.unplugged = False

    def _open_internal(self) -> None:
        if self.unplugged:
            raise DeviceNotAvailable(f"fake camera {self.name}: unplugged")

    def _read_internal(self, timeout: float) -> RawFrame | None:
        if self.unplugged:
            time.sleep(min(timeout, 0.01))
            raise DeviceIOError(f"fake camera {self.name}: unplugged")
        return super()._read_internal(timeout)

    def _next_image(self):
        i, pts = self._count_frame()
        if self._late(pts):
            return None, pts, {"index": i}
        return pattern_image(self.cfg.width, self.cfg.height, i, self.cfg.seed), pts, {"index": i}

    def _close_internal(self) -> None:
        pass
