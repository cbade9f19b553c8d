"""Camera sources, registered by kind and imported lazily.

``open_camera(cfg)`` imports only the module of ``cfg.kind`` (a webcam config
never imports depthai) and turns an import failure into DeviceNotAvailable.
Every source has the same small interface (:class:`CameraSource`):
``open()``, ``read(timeout) -> Frame | None``, ``close()`` (idempotent), a
context manager, ``name``, ``camera_model``, ``stats``.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from mocapd.daemon.errors import ConfigError, DeviceNotAvailable
from mocapd.drivers.cameras.base import CameraSource, CameraStats, EndOfStream, RawFrame

if TYPE_CHECKING:  # pragma: no cover
    from mocapd.calibration.camera import CameraModel
    from mocapd.daemon.config import CameraConfig

#: kind -> (module, class); modules are imported only when their kind is opened
KINDS: dict[str, tuple[str, str]] = {
    "v4l2": ("mocapd.drivers.cameras.v4l2", "V4L2Camera"),
    "oak": ("mocapd.drivers.cameras.oak", "OakCamera"),
    "video": ("mocapd.drivers.cameras.files", "VideoFileCamera"),
    "images": ("mocapd.drivers.cameras.files", "ImageFolderCamera"),
    "mcap": ("mocapd.drivers.cameras.mcap_replay", "McapCamera"),
    "synthetic": ("mocapd.drivers.cameras.synthetic", "SyntheticCamera"),
    "fake": ("mocapd.drivers.cameras.fake", "FakeCamera"),
}


def camera_class(kind: str) -> type[CameraSource]:
    """The source class of ``kind`` (imports its module). Raises ConfigError for an
    unknown kind, DeviceNotAvailable when the driver's library is missing."""
    try:
        mod_name, cls_name = KINDS[kind]
    except KeyError:
        raise ConfigError(f"unknown camera kind {kind!r} (known: {', '.join(KINDS)})") from None
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as e:
        raise DeviceNotAvailable(f"camera kind {kind!r} is not available: {e}") from e
    return getattr(mod, cls_name)


def open_camera(cfg: CameraConfig, camera_model: CameraModel | None = None, *, start: bool = False,
                **kwargs) -> CameraSource:
    """The camera source of ``cfg`` (not yet opened unless ``start``; use it as a
    context manager or call ``.open()``). ``camera_model``: the rig calibration of
    this camera, if any; extra keyword arguments go to the driver."""
    src = camera_class(cfg.kind)(cfg, camera_model, **kwargs)
    return src.open() if start else src


def sync_timelines(sources, epoch_ns: int | None = None) -> int:
    """Put every file-like source (video, images, mcap, synthetic, fake) on one new timeline
    (:class:`mocapd.drivers.cameras.files.Timeline`): one start, so their frames of the same
    instant carry the same timestamp, and (``loop``) one loop length, the longest source's.
    Call after opening and before the first read; returns the epoch (monotonic ns)."""
    import time

    from mocapd.drivers.cameras.files import Timeline

    epoch = time.monotonic_ns() if epoch_ns is None else int(epoch_ns)
    timeline = Timeline(epoch)
    for s in sources:
        if hasattr(s, "join_timeline"):
            s.join_timeline(timeline)
    return epoch


__all__ = ["sync_timelines", "KINDS", "CameraSource", "CameraStats", "EndOfStream", "RawFrame", "camera_class", "open_camera"]
