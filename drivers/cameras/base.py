"""The camera source base class (a template method, after python-can's ``BusABC``).

The public :meth:`CameraSource.read` does timeouts, staleness, reconnecting
and error reporting once, for every driver; a driver writes only
``_open_internal``, ``_read_internal`` and ``_close_internal``.

Failure model (one place, every kind):

- ``_open_internal`` raises :class:`DeviceNotAvailable` (nothing there) or
  :class:`DeviceIOError`; :meth:`open` retries with bounded exponential
  back-off until ``open_timeout_s`` and then raises ``DeviceNotAvailable``
  naming the last reason.
- ``_read_internal`` raises :class:`DeviceIOError` when the device failed, or
  returns ``None`` when no frame arrived yet. A frame whose device timestamp
  equals the previous one (or, without device timestamps, whose pixels are
  identical) is *stale*: it is not delivered. No fresh frame for
  ``read_timeout_s`` counts as a failure too.
- After a failure the source closes the device and reconnects on its own, with
  back-off capped at ``reconnect_max_s``. The failure is logged once as a
  warning (with the reason); retries log at debug level; the recovery is
  logged once. ``stats`` counts all of it.
"""

from __future__ import annotations

import abc
import hashlib
import logging
import threading
import time
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, NamedTuple

import cv2
import numpy as np

from mocapd.daemon.errors import DeviceError, DeviceIOError, DeviceNotAvailable
from mocapd.drivers.frame import Frame

if TYPE_CHECKING:  # pragma: no cover
    from mocapd.calibration.camera import CameraModel
    from mocapd.daemon.config import CameraConfig

log = logging.getLogger("mocapd.cameras")


class RawFrame(NamedTuple):
    """What a driver hands the base class.

    image_bgr: (H, W, 3) uint8; timestamp_ns: host monotonic ns at capture;
    device_ts: the device's own frame time (any unit) for stale detection, or
    None; depth_m: optional (H, W) float32 metres; meta: driver facts.
    """

    image_bgr: np.ndarray
    timestamp_ns: int
    device_ts: float | int | tuple | None = None
    depth_m: np.ndarray | None = None
    meta: dict | None = None


class EndOfStream(Exception):
    """Raised by a finite source's ``_read_internal`` when it has no more frames."""


@dataclass
class CameraStats:
    """Counters of one source (read them, never write them)."""

    frames: int = 0
    timeouts: int = 0
    stale: int = 0
    failures: int = 0
    reconnects: int = 0
    open_attempts: int = 0
    last_error: str | None = None
    connected: bool = False
    last_frame_ns: int | None = None

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class Backoff:
    """Bounded exponential back-off: ``initial_s * factor**n`` capped at ``max_s``."""

    initial_s: float = 0.05
    max_s: float = 5.0
    factor: float = 2.0
    _n: int = field(default=0, repr=False)

    def next_delay(self) -> float:
        d = min(self.max_s, self.initial_s * self.factor**self._n)
        self._n += 1
        return d

    def reset(self) -> None:
        self._n = 0


def _rotate(img: np.ndarray, deg: int) -> np.ndarray:
    if deg == 90:
        return cv2.rotate(img, cv2.ROTATE_90_CLOCKWISE)
    if deg == 180:
        return cv2.rotate(img, cv2.ROTATE_180)
    if deg == 270:
        return cv2.rotate(img, cv2.ROTATE_90_COUNTERCLOCKWISE)
    return img


def _digest(img: np.ndarray) -> bytes:
    # a sparse sample is enough to tell a frozen buffer from a live sensor
    return hashlib.blake2b(np.ascontiguousarray(img[::7, ::5]).tobytes(), digest_size=16).digest()


class CameraSource(abc.ABC):
    """One camera. ``open()``, ``read(timeout) -> Frame | None``, ``close()``.

    ``name`` is the configured name; ``camera_model`` the calibration given at
    construction, or one the driver found (OAK: its EEPROM), or a pinhole model
    from ``hfov_deg``. ``stats`` counts frames, failures and reconnects.
    Finite sources (files, replay) set ``at_end`` when they are done.
    Safe to close twice; a context manager; warns when dropped without close.
    """

    kind: ClassVar[str] = "?"
    #: whether identical pixels count as stale when no device timestamp is given
    detect_identical_frames: ClassVar[bool] = True
    #: whether a failed open is worth retrying: a device may come back (unplugged, busy),
    #: a file that is missing or does not decode will not; False makes :meth:`open` fail at
    #: once and tells the pipeline that this source is finished, not down
    retry_open: ClassVar[bool] = True

    def __init__(self, cfg: CameraConfig, camera_model: CameraModel | None = None):
        self.cfg = cfg
        self.name = cfg.name
        self._given_model = camera_model
        self._device_model: CameraModel | None = None
        self.stats = CameraStats()
        self.at_end = False
        self._lock = threading.RLock()
        self._connected = False
        self._ever_opened = False
        self._closed = False
        self._seq = 0
        # [[cameras]] time_offset_ms: added to each frame's stamp (a live camera's: 0 or less,
        # the moment its frames show before their stamps; file sources apply their own on
        # their timeline, :class:`~mocapd.drivers.cameras.files._TimelineSource`)
        self._stamp_shift_ns = int(round(float(getattr(cfg, "time_offset_ms", 0.0) or 0.0) * 1e6))
        self._backoff = Backoff(0.05, cfg.reconnect_max_s)
        self._next_attempt = 0.0
        self._failing_since: float | None = None
        self._last_device_ts: Any = None
        self._last_digest: bytes | None = None
        self._last_fresh = 0.0
        self._up_since = 0.0

    # ---------------------------------------------------------------- model
    @property
    def camera_model(self) -> CameraModel | None:
        """Calibration of this camera: given > from the device > from ``hfov_deg``."""
        if self._given_model is not None:
            return self._given_model
        if self._device_model is not None:
            return self._device_model
        return None

    def _fov_model(self, size_wh: tuple[int, int]) -> CameraModel:
        from mocapd.calibration.camera import CameraModel

        return CameraModel.from_fov(self.name, size_wh, self.cfg.hfov_deg)

    # ---------------------------------------------------------- driver API
    @abc.abstractmethod
    def _open_internal(self) -> None:
        """Open the device once. Raise DeviceNotAvailable / DeviceIOError."""

    @abc.abstractmethod
    def _read_internal(self, timeout: float) -> RawFrame | None:
        """Wait at most ``timeout`` s for the next frame. Raise DeviceIOError on failure,
        EndOfStream at the end of a finite source; return None when nothing arrived."""

    @abc.abstractmethod
    def _close_internal(self) -> None:
        """Release the device; must not raise."""

    def _waiting_on_schedule(self) -> bool:
        """True while the source holds its next frame back on purpose (a file played at its
        recorded timing): no frame then is not a fault, however long the gap."""
        return False

    # -------------------------------------------------------------- public
    def open(self) -> CameraSource:
        """Open the device, retrying with back-off for at most ``open_timeout_s``.

        Raises DeviceNotAvailable (with the last reason) when it never opens; a source
        that is not worth retrying (``retry_open`` false: a file) raises at the first failure."""
        with self._lock:
            if self._closed:
                raise DeviceError(f"camera {self.name}: already closed")
            if self._connected:
                return self
            deadline = time.monotonic() + self.cfg.open_timeout_s
            backoff = Backoff(0.05, min(1.0, self.cfg.reconnect_max_s))
            while True:
                try:
                    self._attempt_open()
                    return self
                except (DeviceNotAvailable, DeviceIOError) as e:
                    if not self.retry_open:
                        raise DeviceNotAvailable(f"camera {self.name} ({self.kind}) cannot be opened: {e}") from e
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise DeviceNotAvailable(
                            f"camera {self.name} ({self.kind}) did not open within "
                            f"{self.cfg.open_timeout_s:g} s after {self.stats.open_attempts} attempt(s): {e}"
                        ) from e
                    time.sleep(min(left, backoff.next_delay()))

    def _attempt_open(self) -> None:
        self.stats.open_attempts += 1
        try:
            self._open_internal()
        except (DeviceNotAvailable, DeviceIOError) as e:
            self.stats.last_error = str(e)
            self._safe_close_internal()
            raise
        self._connected = True
        self.stats.connected = True
        self._ever_opened = True
        # the last device time / digest survive a reopen: a hung device that hands
        # back the same buffer after reconnecting is still stale
        self._last_fresh = self._up_since = time.monotonic()

    def read(self, timeout: float) -> Frame | None:
        """The next fresh frame, or None when none arrived within ``timeout`` s.

        Never raises for a device fault (the source reconnects on its own and
        reports it once); raises DeviceError only when used after ``close()``
        or before ``open()``."""
        with self._lock:
            if self._closed:
                raise DeviceError(f"camera {self.name}: read after close")
            if not self._ever_opened:
                raise DeviceError(f"camera {self.name}: read before open")
            if self.at_end:
                return None
            deadline = time.monotonic() + max(0.0, timeout)
            while True:
                now = time.monotonic()
                left = deadline - now
                if not self._connected:
                    if not self._try_reconnect(deadline):
                        return None
                    continue
                try:
                    raw = self._read_internal(max(0.0, left))
                except EndOfStream:
                    self.at_end = True
                    return None
                except DeviceIOError as e:
                    if not self.retry_open:
                        # a file: opening it again would play it again from its first frame,
                        # for ever where the fault is in the file; the pipeline ends the camera
                        self.stats.failures += 1
                        self.stats.last_error = str(e)
                        raise
                    self._fail(str(e))
                    continue
                now = time.monotonic()
                if raw is None:
                    self.stats.timeouts += 1
                elif self._is_stale(raw):
                    self.stats.stale += 1
                else:
                    self._last_fresh = now
                    if self._failing_since is not None and now - self._up_since >= self.cfg.read_timeout_s:
                        log.warning("camera %s (%s) recovered after %.2f s", self.name, self.kind,
                                    now - self._failing_since)
                        self._failing_since = None
                        self._backoff.reset()
                    return self._deliver(raw)
                if now - self._last_fresh > self.cfg.read_timeout_s and not self._waiting_on_schedule():
                    why = "frames frozen (stale)" if self.stats.stale else "no frame"
                    self._fail(f"{why} for {now - self._last_fresh:.2f} s (read_timeout_s {self.cfg.read_timeout_s:g})")
                    continue
                if now >= deadline:
                    return None

    def close(self) -> None:
        """Release the device. Safe to call more than once."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._connected = False
            self.stats.connected = False
            self._safe_close_internal()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> CameraSource:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_ever_opened", False) and not getattr(self, "_closed", True):
            warnings.warn(f"camera {self.name!r} was never closed", ResourceWarning, stacklevel=2)
            try:
                self.close()
            except Exception:  # noqa: BLE001 - finaliser must not raise
                pass

    # ------------------------------------------------------------ helpers
    def _safe_close_internal(self) -> None:
        try:
            self._close_internal()
        except Exception as e:  # noqa: BLE001 - a failing release must not hide the cause
            log.debug("camera %s: error while releasing: %s", self.name, e)

    def _fail(self, reason: str) -> None:
        """A device fault: report once, release, schedule the reconnect."""
        self.stats.failures += 1
        self.stats.last_error = reason
        if self._failing_since is None:
            self._failing_since = time.monotonic()
            log.warning("camera %s (%s) failed: %s; reconnecting with back-off (max %g s)",
                        self.name, self.kind, reason, self.cfg.reconnect_max_s)
        else:
            log.debug("camera %s: still failing: %s", self.name, reason)
        self._connected = False
        self.stats.connected = False
        self._safe_close_internal()
        self._next_attempt = time.monotonic() + self._backoff.next_delay()

    def _try_reconnect(self, deadline: float) -> bool:
        """Reconnect attempts that are due before ``deadline`` (a bounded loop);
        when none succeeds, wait out the deadline and return False."""
        while True:
            now = time.monotonic()
            if self._next_attempt > deadline:
                left = deadline - now
                if left > 0:
                    time.sleep(left)
                return False
            if self._next_attempt > now:
                time.sleep(self._next_attempt - now)
            try:
                self._attempt_open()
            except (DeviceNotAvailable, DeviceIOError) as e:
                log.debug("camera %s: reconnect failed: %s", self.name, e)
                self._next_attempt = time.monotonic() + self._backoff.next_delay()
                continue
            self.stats.reconnects += 1
            log.debug("camera %s: reopened, waiting for a fresh frame", self.name)
            return True

    def _is_stale(self, raw: RawFrame) -> bool:
        if raw.device_ts is not None:
            stale = self._last_device_ts is not None and raw.device_ts == self._last_device_ts
            self._last_device_ts = raw.device_ts
            return stale
        if not self.detect_identical_frames:
            return False
        d = _digest(raw.image_bgr)
        stale = d == self._last_digest
        self._last_digest = d
        return stale

    def _deliver(self, raw: RawFrame) -> Frame:
        img = raw.image_bgr
        depth = raw.depth_m
        if self.cfg.rotate:
            img = _rotate(img, self.cfg.rotate)
            if depth is not None:
                depth = _rotate(depth, self.cfg.rotate)
        model = self.camera_model
        if model is None:
            model = self._fov_model((img.shape[1], img.shape[0]))
            self._device_model = model
        seq = self._seq
        self._seq += 1
        self.stats.frames += 1
        ts = int(raw.timestamp_ns) + self._stamp_shift_ns
        self.stats.last_frame_ns = ts
        return Frame(camera=self.name, image_bgr=img, timestamp_ns=ts, seq=seq,
                     depth_m=depth, camera_model=model, meta=dict(raw.meta or {}))

    def __repr__(self) -> str:
        state = "closed" if self._closed else ("open" if self._connected else "down")
        return f"<{type(self).__name__} {self.name!r} {state}>"
