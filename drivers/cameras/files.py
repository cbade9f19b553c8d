"""Video files (``kind = "video"``) and image folders (``kind = "images"``).

Both play on a timeline ``t0 + pts``: ``t0`` is the host monotonic time of the
first frame (shared by all file-like sources open at the same time, see
``_SharedEpoch``), ``pts`` the frame's time in the file (a video's own frame times
when the container gives them, else index / fps). With
``realtime = true`` a frame is delivered when its time comes (the recorded
timing); with ``realtime = false`` as fast as the reader asks, still stamped
on the same timeline, so several files of one take stay in step for the
frame grouper. ``loop = true`` starts again at the end and keeps the timeline
running; the sources of one rig (``sync_timelines``) wrap together, every loop the length
of the longest of them (``span_ns``), so a camera one frame short of the others stays in
step instead of running a frame ahead after each wrap.

A file that is missing or does not decode (not a video, cut off before its index, no
frame decodes) fails ``open()`` at once with DeviceNotAvailable (``retry_open`` is
false: a file does not come back like an unplugged camera). A video that decodes only
in part plays what decodes; at its end ``incomplete`` says where it stopped (fewer
frames than the container announces) and a warning is logged once.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from mocapd.daemon.errors import DeviceIOError, DeviceNotAvailable
from mocapd.drivers.cameras import cv2_capture
from mocapd.drivers.cameras.base import CameraSource, EndOfStream, RawFrame

IMAGE_SUFFIXES = cv2_capture.IMAGE_SUFFIXES

log = logging.getLogger("mocapd.cameras")


class _SharedEpoch:
    """One timeline for the file-like sources that are open at the same time.

    The first of them to read sets the epoch; the others join it, so the frames of
    one instant of a take carry one timestamp however far apart the sources were
    started (a late one catches up). When the last of them closes, the next
    source starts a new timeline. ``set_epoch`` overrides it per source."""

    _lock = threading.Lock()
    _members: set[int] = set()
    _epoch: int | None = None
    _spans: dict[int, int] = {}  # looping members: their length (span_ns), for one loop length

    @classmethod
    def join(cls, src, first_pts_ns: int, span_ns: int | None = None) -> int:
        with cls._lock:
            if cls._epoch is None:
                cls._epoch = time.monotonic_ns() - first_pts_ns
            cls._members.add(id(src))
            if span_ns:
                cls._spans[id(src)] = int(span_ns)
            return cls._epoch

    @classmethod
    def measured(cls, src, span_ns: int) -> None:
        """A looping member's own length, measured at the end of its first pass: it replaces
        the announced one (a container's frame count is an estimate)."""
        with cls._lock:
            if id(src) in cls._spans:
                cls._spans[id(src)] = int(span_ns)

    @classmethod
    def loop_span(cls) -> int | None:
        """The longest length of the looping sources on this timeline (None: none known)."""
        with cls._lock:
            return max(cls._spans.values(), default=None)

    @classmethod
    def leave(cls, src) -> None:
        with cls._lock:
            cls._members.discard(id(src))
            cls._spans.pop(id(src), None)
            if not cls._members:
                cls._epoch = None


class _TimelineSource(CameraSource):
    """Shared pacing of finite sources: subclasses give ``_next_image() -> (img, pts_ns, meta)``
    and raise EndOfStream at their end (``_rewind()`` starts again). The timeline is the
    shared one of the sources open together, unless :meth:`set_epoch` gives another."""

    detect_identical_frames = False  # a file may repeat a frame on purpose

    def __init__(self, cfg, camera_model=None):
        super().__init__(cfg, camera_model)
        #: why the source ended before the end its file announces (None: it did not)
        self.incomplete: str | None = None
        self._t0: int | None = None
        self._loop_offset_ns = 0
        self._last_pts_ns = 0
        #: one loop's length on the rig's shared timeline (None: this source's own length)
        self.loop_span_ns: int | None = None
        self._on_shared_epoch = False
        self._pending: RawFrame | None = None
        self.loops = 0

    def set_epoch(self, epoch_ns: int) -> None:
        """Put this source on a shared timeline (frame time = ``epoch_ns + pts``); call
        before the first read. :func:`mocapd.drivers.cameras.sync_timelines` does it
        for all the sources of one rig, so several files of one take stay in step."""
        self._t0 = int(epoch_ns)

    def close(self) -> None:
        super().close()
        _SharedEpoch.leave(self)

    def span_ns(self) -> int | None:
        """The source's length in time (its last frame's pts + one frame period), where it is
        known before playing (None: not known). Subclasses give it."""
        return None

    def _next_image(self) -> tuple[np.ndarray, int, dict]:  # pragma: no cover - abstract
        raise NotImplementedError

    def _rewind(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _frame_period_ns(self) -> int:
        return int(round(1e9 / self.cfg.fps))

    def _waiting_on_schedule(self) -> bool:
        return self._pending is not None and bool(self.cfg.realtime)

    def _read_internal(self, timeout: float) -> RawFrame | None:
        if self._pending is None:
            try:
                img, pts, meta = self._next_image()
            except EndOfStream:
                if not self.cfg.loop:
                    raise
                # the rig's loop: every looping source of one timeline wraps with the longest of
                # them (sync_timelines gives the span; the daemon's sources, each opened by its
                # own worker, meet in _SharedEpoch); never before this source's own end (a file
                # one frame longer than its container announced)
                own = self._last_pts_ns + self._frame_period_ns()
                if self._on_shared_epoch and self.loops == 0:
                    _SharedEpoch.measured(self, own)  # (a single camera then wraps at its own end)
                span = self.loop_span_ns if self.loop_span_ns is not None else (
                    _SharedEpoch.loop_span() if self._on_shared_epoch else None)
                if span is not None:
                    self._loop_offset_ns = max(self._loop_offset_ns + span, own)
                else:
                    self._loop_offset_ns = own
                self.loops += 1
                self._rewind()
                img, pts, meta = self._next_image()
            pts += self._loop_offset_ns
            self._last_pts_ns = pts
            if self._t0 is None:
                self._t0 = _SharedEpoch.join(self, pts, self.span_ns() if self.cfg.loop else None)
                self._on_shared_epoch = True
            meta = {**meta, "pts_ns": pts}
            self._pending = RawFrame(img, self._t0 + pts, None, None, meta)
        raw = self._pending
        if self.cfg.realtime:
            wait = (raw.timestamp_ns - time.monotonic_ns()) / 1e9
            if wait > timeout:
                time.sleep(max(0.0, timeout))
                return None
            if wait > 0:
                time.sleep(wait)
        self._pending = None
        return raw


class VideoFileCamera(_TimelineSource):
    """A video file decoded by OpenCV; ``path`` is the file.

    ``open()`` decodes the first frame, so a file that opens but holds no decodable
    frame fails there (DeviceNotAvailable), not on every read."""

    kind = "video"
    retry_open = False

    def __init__(self, cfg, camera_model=None):
        super().__init__(cfg, camera_model)
        self._reader: cv2_capture.VideoReader | None = None
        self._first: tuple[int, int, np.ndarray] | None = None
        self._fps = cfg.fps
        self.frame_count: int | None = None

    def _open_internal(self) -> None:
        if self._reader is not None:
            return
        reader = cv2_capture.VideoReader(self.cfg.path, default_fps=self.cfg.fps)
        try:
            first = reader.read()
        except DeviceIOError as e:
            reader.close()
            raise DeviceNotAvailable(f"{e}") from e
        if first is None:
            reader.close()
            raise DeviceNotAvailable(f"video {self.cfg.path}: no decodable frame")
        self._reader, self._first = reader, first
        self._fps = reader.fps
        self.frame_count = reader.frame_count

    def _frame_period_ns(self) -> int:
        return int(round(1e9 / self._fps))

    def span_ns(self) -> int | None:
        n = self.frame_count
        return None if not n else n * self._frame_period_ns()

    def _next_image(self):
        if self._reader is None:
            raise DeviceIOError(f"camera {self.name}: not open")
        r, self._first = self._first, None
        if r is None:
            try:
                r = self._reader.read()
            except DeviceIOError as e:
                raise DeviceIOError(f"camera {self.name}: {e}") from e
        if r is None:
            self._check_complete()
            raise EndOfStream()
        i, pts, img = r
        return img, pts, {"index": i}

    def _check_complete(self) -> None:
        """At the end: fewer frames decoded than the container announces means the file is
        cut off or corrupt from there on (one frame short is tolerated: OpenCV's count is
        an estimate for some containers)."""
        n, total = self._reader.index, self.frame_count
        if self.loops or self.incomplete is not None or total is None or n >= total - 1:
            return
        self.incomplete = (f"video {self.cfg.path}: decoding stopped after {n} of {total} frames "
                           f"(the file is cut off or corrupt from frame {n} on)")
        log.warning("camera %s: %s", self.name, self.incomplete)

    def _rewind(self) -> None:
        self._close_internal()
        self._open_internal()

    def _close_internal(self) -> None:
        reader, self._reader = self._reader, None
        self._first = None
        if reader is not None:
            reader.close()


class ImageFolderCamera(_TimelineSource):
    """A folder of images in natural name order (numbers by value: frame2 before frame10), one frame per image at ``fps``."""

    kind = "images"
    retry_open = False

    def __init__(self, cfg, camera_model=None):
        super().__init__(cfg, camera_model)
        self.files: list[Path] = []
        self._index = 0
        #: images skipped because they do not decode
        self.skipped = 0

    def _open_internal(self) -> None:
        folder = Path(self.cfg.path)
        if not folder.is_dir():
            raise DeviceNotAvailable(f"camera {self.name}: image folder {folder} does not exist")
        self.files = cv2_capture.list_images(folder)
        if not self.files:
            raise DeviceNotAvailable(f"camera {self.name}: no images ({', '.join(IMAGE_SUFFIXES)}) in {folder}")

    def _next_image(self):
        while True:
            if self._index >= len(self.files):
                raise EndOfStream()
            i = self._index
            p = self.files[i]
            self._index += 1
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if img is not None:
                return img, int(round(i * 1e9 / self.cfg.fps)), {"index": i, "file": p.name}
            # one bad image costs its own slot on the timeline, not the rest of the folder
            if not self.loops:
                self.skipped += 1
                log.warning("camera %s: image %s does not decode; skipped", self.name, p)

    def span_ns(self) -> int | None:
        return len(self.files) * self._frame_period_ns() if self.files else None

    def _rewind(self) -> None:
        self._index = 0

    def _close_internal(self) -> None:
        pass
