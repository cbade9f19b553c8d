"""MCAP recordings: frames, calibration, keypoints and poses, readable after a crash.

Writing (:class:`McapRecorder`): one MCAP file per session, written with the
``mcap`` library, zstd chunks capped by ``chunk_bytes`` *and* by
``chunk_seconds`` (a background flusher closes a chunk that has been open that
long, even when no more messages come), so a crash loses at most about one
``chunk_seconds`` of data. Messages are JSON with JSON schemas so the file
opens in Foxglove:

========================  ============================  ==========================
topic                     schema                        payload
========================  ============================  ==========================
``/<camera>/image``       ``foxglove.CompressedImage``  JPEG frame (+ ``seq``)
``/<camera>/depth``       ``foxglove.CompressedImage``  16-bit PNG, millimetres
``/<camera>/calibration`` ``foxglove.CameraCalibration`` K, D, P of the camera
``/calibration``          ``mocapd.Calibration``        every camera, with R, t
``/<camera>/keypoints``   ``mocapd.Keypoints2p5D``      uv, rel. depth, conf
``/<camera>/mask``        ``foxglove.CompressedImage``  person mask, 8-bit PNG (optional)
``/<camera>/annotations`` ``foxglove.ImageAnnotations`` the keypoints drawn on the image
``/keypoints3d``          ``mocapd.Keypoints3D``        xyz (m), conf, views
``/pose``                 ``mocapd.SmplPose``           SMPL pose, shape, joints
``/skeleton``             ``foxglove.FrameTransforms``  one transform per joint
========================  ============================  ==========================

Every project payload carries a ``kind`` string (plain data, never a class
path). Message times (log and publish time, and each payload's timestamp) are
the capture times: host ``time.monotonic_ns()`` for live cameras, the file's
own time for a replay (``mocapd replay --out-recording``). The ``mocapd``
metadata record is written just before the first message and holds the start
on the messages' clock (``start_monotonic_ns``: the writer's ``start_ns``, else
the first message's time; a replay's recording is given 0, the rig's time 0,
``mocapd record`` of file cameras their timeline's epoch (of live ones: when it began, before
they opened, less the most negative ``time_offset_ms``), and the daemon's the rig's time 0 as it
knows it at the first message, ``Pipeline._live_recording_start``; ``clock`` says ``monotonic`` when that is within 5 s
of this host's monotonic clock, else ``file``) and the wall-clock time
(``start_unix_ns``) for tools that want dates. A calibration written without a
time gets the recording's time: the first message's (it is still written
first), or the latest one's.

Reading (:func:`read_recording`, :func:`iter_recording`) walks the file record
by record and stops at the first incomplete or corrupt record, so a file cut
short by a crash replays up to its last whole chunk; ``lost_bytes`` says how
much was left unread and ``lost_messages`` how many whole messages the partial
chunk held (a lower bound). A chunk whose content is damaged (a CRC mismatch) while
its record's length still leads to the next record is skipped and named in
``damaged``; the chunks after it are read (one flipped byte costs one chunk, ~0.5 s,
not the rest of the take). :func:`read_recording` skips a message that does not decode
(a frame, depth image, mask, keypoints or pose: not an image, not JSON, a field missing
or of the wrong type, a time that is no int64 nanosecond count) with a warning, naming it (topic, log time, why) in the report's
``bad_messages``, as replay skips a bad frame; a ``/calibration`` that does not decode
raises RecordingError naming the file, the message and what is wrong (every frame of the
take would read as uncalibrated: a refinement would say "no calibration").
"""

from __future__ import annotations

import base64
import dataclasses
import io
import json
import logging
import struct
import threading
import time
import warnings
import weakref
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from mocapd.daemon.errors import RecordingError

if TYPE_CHECKING:  # pragma: no cover
    from mocapd.calibration.camera import CameraModel
    from mocapd.daemon.config import RecordingConfig
    from mocapd.drivers.frame import Frame
    from mocapd.fitting.types import BodyPose, Keypoints2p5D, Keypoints3D

log = logging.getLogger("mocapd.recording")

MAGIC = b"\x89MCAP0\r\n"
TOPIC_CALIBRATION = "/calibration"
TOPIC_KEYPOINTS3D = "/keypoints3d"
TOPIC_POSE = "/pose"
TOPIC_SKELETON = "/skeleton"
#: a stored start may lie this much after the earliest message (another camera's frame
#: was written first); further is a start on another clock (see ``Recording.start_ns``)
START_SLACK_NS = 1_000_000_000


def image_topic(camera: str) -> str:
    return f"/{camera}/image"


def depth_topic(camera: str) -> str:
    return f"/{camera}/depth"


def keypoints_topic(camera: str) -> str:
    return f"/{camera}/keypoints"


def mask_topic(camera: str) -> str:
    return f"/{camera}/mask"


def camera_info_topic(camera: str) -> str:
    return f"/{camera}/calibration"


def annotations_topic(camera: str) -> str:
    return f"/{camera}/annotations"


def skeleton_topic(pose_topic: str) -> str:
    return TOPIC_SKELETON if pose_topic == TOPIC_POSE else f"{pose_topic}/skeleton"


# ------------------------------------------------------------------- schemas
_TIME = {"type": "object", "title": "time", "properties": {
    "sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_NUMS = {"type": "array", "items": {"type": ["number", "null"]}}
_COLOR = {"title": "foxglove.Color", "type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}


def _nested(depth: int) -> dict:
    s: dict = {"type": ["number", "null"]}
    for _ in range(depth):
        s = {"type": "array", "items": s}
    return s


def _kind(k: str) -> dict:
    return {"type": "string", "const": k}


SCHEMAS: dict[str, dict] = {
    # Foxglove's own schemas (the fields Foxglove reads; extra fields are allowed)
    "foxglove.CompressedImage": {
        "title": "foxglove.CompressedImage", "description": "A compressed image", "type": "object",
        "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"},
            "data": {"type": "string", "contentEncoding": "base64"}, "format": {"type": "string"},
            "seq": {"type": "integer"}}},
    "foxglove.CameraCalibration": {
        "title": "foxglove.CameraCalibration", "description": "Camera calibration parameters", "type": "object",
        "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"}, "width": {"type": "integer", "minimum": 0},
            "height": {"type": "integer", "minimum": 0}, "distortion_model": {"type": "string"},
            "D": {"type": "array", "items": {"type": "number"}},
            "K": {"type": "array", "items": {"type": "number"}, "minItems": 9, "maxItems": 9},
            "R": {"type": "array", "items": {"type": "number"}, "minItems": 9, "maxItems": 9},
            "P": {"type": "array", "items": {"type": "number"}, "minItems": 12, "maxItems": 12}}},
    "foxglove.FrameTransforms": {
        "title": "foxglove.FrameTransforms", "description": "An array of FrameTransform messages", "type": "object",
        "properties": {"transforms": {"type": "array", "items": {
            "title": "foxglove.FrameTransform", "type": "object", "properties": {
                "timestamp": _TIME, "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
                "translation": {"title": "foxglove.Vector3", "type": "object", "properties": {
                    k: {"type": "number"} for k in "xyz"}},
                "rotation": {"title": "foxglove.Quaternion", "type": "object", "properties": {
                    k: {"type": "number"} for k in "xyzw"}}}}}}},
    "foxglove.ImageAnnotations": {
        "title": "foxglove.ImageAnnotations", "description": "Array of annotations for a 2D image", "type": "object",
        "properties": {
            "circles": {"type": "array", "items": {"type": "object"}},
            "points": {"type": "array", "items": {
                "title": "foxglove.PointsAnnotation", "type": "object", "properties": {
                    "timestamp": _TIME, "type": {"type": "integer", "description": "0 unknown, 1 points, "
                                                 "2 line loop, 3 line strip, 4 line list"},
                    "points": {"type": "array", "items": {"type": "object", "properties": {
                        "x": {"type": "number"}, "y": {"type": "number"}}}},
                    "outline_color": _COLOR, "outline_colors": {"type": "array", "items": _COLOR},
                    "fill_color": _COLOR, "thickness": {"type": "number"}}}},
            "texts": {"type": "array", "items": {"type": "object"}}}},
    # the project's schemas
    "mocapd.Calibration": {
        "title": "mocapd.Calibration", "type": "object",
        "description": "Camera rig: K (3x3 px), dist (OpenCV), R, t world->camera (m), size [w, h]",
        "properties": {"kind": _kind("mocapd.calibration"), "cameras": {"type": "array", "items": {
            "type": "object", "properties": {
                "name": {"type": "string"}, "size": {"type": "array", "items": {"type": "integer"}},
                "K": _nested(2), "dist": _NUMS, "R": _nested(2), "t": _NUMS}}}}},
    "mocapd.Keypoints2p5D": {
        "title": "mocapd.Keypoints2p5D", "type": "object",
        "description": "26 Halpe keypoints of one camera: uv_px (26x2), rel_depth (26), conf (26)",
        "properties": {"kind": _kind("mocapd.keypoints2p5d"), "timestamp": _TIME, "timestamp_ns": {"type": "integer"},
                       "camera": {"type": "string"}, "seq": {"type": "integer"}, "uv_px": _nested(2),
                       "rel_depth": _NUMS, "conf": _NUMS, "world_m": _nested(2), "presence": {"type": ["number", "null"]}}},
    "mocapd.Keypoints3D": {
        "title": "mocapd.Keypoints3D", "type": "object",
        "description": "26 Halpe keypoints in metres in `frame`, conf (26), per-view uv (C x 26 x 2)",
        "properties": {"kind": _kind("mocapd.keypoints3d"), "timestamp": _TIME, "timestamp_ns": {"type": "integer"},
                       "frame": {"type": "string"}, "seq": {"type": "integer"}, "xyz_m": _nested(2), "conf": _NUMS,
                       "cameras": {"type": "array", "items": {"type": "string"}}, "uv_px": _nested(3),
                       "uv_conf": _nested(2)}},
    "mocapd.SmplPose": {
        "title": "mocapd.SmplPose", "type": "object",
        "description": "SMPL-layout pose: pose_aa (24x3 rad, local axis-angle), betas (10), trans_m (3), scale",
        "properties": {"kind": _kind("mocapd.smpl_pose"), "timestamp": _TIME, "timestamp_ns": {"type": "integer"},
                       "frame": {"type": "string"}, "seq": {"type": "integer"}, "tracking": {"type": "string"},
                       "pose_aa": _nested(2), "betas": _NUMS, "trans_m": _NUMS, "scale": {"type": ["number", "null"]},
                       "joints_m": _nested(2), "keypoints_m": _nested(2)}},
}


# ----------------------------------------------------------------- encoding
def _time(ns: int) -> dict:
    ns = max(0, int(ns))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _arr(a) -> Any:
    """numpy → nested lists, non-finite values as null (JSON has no NaN)."""
    if a is None:
        return None
    a = np.asarray(a, dtype=np.float64)
    out = a.tolist()
    if np.isfinite(a).all():
        return out

    def fix(x):
        if isinstance(x, list):
            return [fix(v) for v in x]
        return x if np.isfinite(x) else None

    return fix(out)


def _num(x) -> float | None:
    """A scalar for JSON: non-finite as null."""
    x = float(x)
    return x if np.isfinite(x) else None


def _unnum(x) -> float:
    """A JSON scalar back (null = NaN)."""
    return float("nan") if x is None else float(x)


def _np(x, shape=None) -> np.ndarray:
    """JSON lists (null = NaN) → float64 array."""
    a = np.array(x, dtype=np.float64) if x is not None else None
    if a is not None and shape is not None:
        a = a.reshape(shape)
    return a


def calibration_payload(cams: dict[str, CameraModel]) -> dict:
    return {"kind": "mocapd.calibration", "cameras": [
        {"name": n, "size": list(c.size_wh), "K": _arr(c.K), "dist": _arr(c.dist), "R": _arr(c.R), "t": _arr(c.t)}
        for n, c in cams.items()]}


def camera_info_payload(c: CameraModel, ts_ns: int) -> dict:
    d = list(map(float, c.dist))
    model = "plumb_bob" if len(d) <= 5 else "rational_polynomial"
    d = (d + [0.0] * 5)[:5] if model == "plumb_bob" else (d + [0.0] * 8)[:8]
    K = c.K.ravel().tolist()
    P = [K[0], K[1], K[2], 0.0, K[3], K[4], K[5], 0.0, K[6], K[7], K[8], 0.0]
    return {"timestamp": _time(ts_ns), "frame_id": c.name, "width": c.size_wh[0], "height": c.size_wh[1],
            "distortion_model": model, "D": d, "K": K, "R": np.eye(3).ravel().tolist(), "P": P}


def annotations_payload(kp: Keypoints2p5D, min_conf: float = 0.3) -> dict:
    """foxglove.ImageAnnotations of 2D keypoints: the confident points and the Halpe
    bones between them, drawn over ``/<camera>/image`` in Foxglove's Image panel."""
    from mocapd.fitting.types import HALPE_BONES

    ts = _time(kp.timestamp_ns)
    ok = np.isfinite(kp.uv_px).all(1) & (kp.conf >= min_conf)
    pts = [{"x": float(x), "y": float(y)} for (x, y), g in zip(kp.uv_px, ok, strict=True) if g]
    lines = [{"x": float(kp.uv_px[i, 0]), "y": float(kp.uv_px[i, 1])}
             for a, b in HALPE_BONES if ok[a] and ok[b] for i in (a, b)]
    green = {"r": 0.1, "g": 1.0, "b": 0.3, "a": 1.0}
    return {"circles": [], "texts": [], "points": [
        {"timestamp": ts, "type": 4, "points": lines, "outline_color": {"r": 1.0, "g": 0.8, "b": 0.1, "a": 1.0},
         "thickness": 2.0},
        {"timestamp": ts, "type": 1, "points": pts, "outline_color": green, "fill_color": green,
         "thickness": 4.0}]}


def skeleton_payload(pose: BodyPose, prefix: str = "") -> dict:
    """foxglove.FrameTransforms of the SMPL kinematic tree: each joint's frame
    relative to its parent (root relative to ``pose.frame``)."""
    from scipy.spatial.transform import Rotation

    from mocapd.fitting.types import SMPL_JOINTS, SMPL_PARENTS

    R_local = Rotation.from_rotvec(np.array(pose.pose_aa, dtype=np.float64)).as_matrix()
    R_glob = np.empty_like(R_local)
    ts = _time(pose.timestamp_ns)
    out = []
    for j, p in enumerate(SMPL_PARENTS):
        if p < 0:
            R_glob[j] = R_local[j]
            parent, t = pose.frame, pose.joints_m[0]
        else:
            R_glob[j] = R_glob[p] @ R_local[j]
            parent, t = prefix + SMPL_JOINTS[p], R_glob[p].T @ (pose.joints_m[j] - pose.joints_m[p])
        q = Rotation.from_matrix(R_local[j]).as_quat()  # x, y, z, w
        out.append({"timestamp": ts, "parent_frame_id": parent, "child_frame_id": prefix + SMPL_JOINTS[j],
                    "translation": dict(zip("xyz", map(float, t), strict=True)),
                    "rotation": dict(zip("xyzw", map(float, q), strict=True))})
    return {"transforms": out}


# ------------------------------------------------------------------- writer
class McapRecorder:
    """Write one recording. Thread-safe; lossless (every call is written or raises).

    ``path``: the .mcap file (folders are created). ``cfg``: jpeg quality,
    chunk caps, whether frames are recorded. ``start_ns``: the recording's start
    on its messages' clock, when the writer knows it, or a callable asked for it just before
    the first message is written (the daemon's: a file timeline's epoch is known only at the
    first frame; it may return None); else the first message's
    time (``start_monotonic_ns`` is None until then). Raises RecordingError when
    the file cannot be written. Use as a context manager or call :meth:`close`.
    """

    #: a start within this of ``time.monotonic_ns()`` is on this host's monotonic clock
    LIVE_CLOCK_NS = 5_000_000_000

    def __init__(self, path: str | Path, cfg: RecordingConfig | None = None, *,
                 metadata: dict[str, str] | None = None,
                 start_ns: int | Callable[[], int | None] | None = None):
        from mcap.writer import CompressionType, Writer

        from mocapd.daemon.config import RecordingConfig

        self.cfg = cfg or RecordingConfig()
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as e:
            raise RecordingError(f"cannot create recording {self.path}: {e}") from e
        try:
            self._w = Writer(self._f, chunk_size=self.cfg.chunk_bytes, compression=CompressionType.ZSTD)
            self._w.start(profile="", library="mocapd")
            self._f.flush()  # (the header on disk: a full disk is the recording's fault, named, at once)
        except OSError as e:
            try:
                self._f.close()
            except OSError:
                pass
            raise RecordingError(f"cannot create recording {self.path}: {e}") from e
        self._start_fn = start_ns if callable(start_ns) else None
        self.start_monotonic_ns: int | None = None if start_ns is None or callable(start_ns) else int(start_ns)
        self._extra_meta = dict(metadata or {})
        self._meta_written = False
        self._clamped = 0  # messages before time 0, recorded at 0 (_add_locked)
        self._last_ns: int | None = None  # the latest message time written
        self._untimed_calibration: dict | None = None  # written with the first message's time
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._camera_info: dict[str, CameraModel] = {}
        self.counts: Counter = Counter()
        self._lock = threading.Lock()
        self._pending_since: float | None = None
        self._flush_failures = 0  # the flusher's refused flushes in a row (_flush_loop)
        self._closed = False
        self._stop = threading.Event()
        self._w.flush()
        # the flusher holds only a weak reference, so a dropped recorder is finalised (and closed)
        self._flusher = threading.Thread(target=McapRecorder._flush_loop, args=(weakref.ref(self), self._stop,
                                         max(0.01, self.cfg.chunk_seconds / 4)), name="mcap-flush", daemon=True)
        self._flusher.start()

    # ----------------------------------------------------------- plumbing
    def _channel(self, topic: str, schema: str) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            sid = self._schemas.get(schema)
            if sid is None:
                sid = self._w.register_schema(schema, "jsonschema", json.dumps(SCHEMAS[schema]).encode())
                self._schemas[schema] = sid
            ch = self._w.register_channel(topic, "json", sid)
            self._channels[topic] = ch
        return ch

    def _write_metadata_locked(self, first_ns: int) -> None:
        """The ``mocapd`` metadata record, once, before the first message: the start on
        the messages' clock (the writer's ``start_ns``, else ``first_ns``)."""
        if self._meta_written:
            return
        if self.start_monotonic_ns is None and self._start_fn is not None:
            start = self._start_fn()
            self.start_monotonic_ns = None if start is None else int(start)
        if self.start_monotonic_ns is None:
            self.start_monotonic_ns = int(first_ns)
        live = abs(self.start_monotonic_ns - time.monotonic_ns()) < self.LIVE_CLOCK_NS
        meta = {"start_monotonic_ns": str(self.start_monotonic_ns), "start_unix_ns": str(time.time_ns()),
                "clock": "monotonic" if live else "file", "format": "mocapd-recording-1"}
        meta.update(self._extra_meta)
        try:
            self._w.add_metadata("mocapd", meta)
        except OSError as e:
            raise RecordingError(f"writing {self.path}: {e}") from e
        self._meta_written = True
        pending, self._untimed_calibration = self._untimed_calibration, None
        if pending is not None:  # the calibration given before any time was known
            self._write_calibration_locked(pending, int(first_ns))

    def _encode(self, topic: str, payload: dict) -> bytes:
        try:
            return json.dumps(payload, separators=(",", ":"), allow_nan=False).encode()
        except (TypeError, ValueError) as e:  # a NaN or foreign value a payload builder let through
            raise RecordingError(f"recording {self.path}: cannot encode a message on {topic}: {e}") from e

    def _write(self, topic: str, schema: str, payload: dict, t_ns: int) -> None:
        data = self._encode(topic, payload)
        with self._lock:
            if self._closed:
                raise RecordingError(f"recording {self.path} is closed")
            self._write_metadata_locked(t_ns)
            self._add_locked(topic, schema, data, t_ns)

    def _add_locked(self, topic: str, schema: str, data: bytes, t_ns: int) -> None:
        if int(t_ns) < 0:
            # MCAP times are unsigned: handed on, one such message made the writer's close fail
            # and the whole file was lost (replaying a take whose camera's first frame was
            # captured just before the take's start, which that camera's pts count back from).
            # It is recorded at 0, as its payload's time already is (_time)
            if not self._clamped:
                log.warning("recording %s: messages before time 0 (%s at %.3f s) are recorded at 0",
                            self.path, topic, int(t_ns) / 1e9)
            self._clamped += 1
            t_ns = 0
        try:
            ch = self._channel(topic, schema)
            self._w.add_message(ch, log_time=int(t_ns), data=data, publish_time=int(t_ns))
        except OSError as e:
            raise RecordingError(f"writing {self.path}: {e}") from e
        self._last_ns = int(t_ns) if self._last_ns is None else max(self._last_ns, int(t_ns))
        self.counts[topic] += 1
        now = time.monotonic()
        if self._pending_since is None:
            self._pending_since = now
        elif now - self._pending_since >= self.cfg.chunk_seconds:
            self._flush_locked()

    def _write_calibration_locked(self, cams: dict[str, CameraModel], ts: int) -> None:
        self._add_locked(TOPIC_CALIBRATION, "mocapd.Calibration",
                         self._encode(TOPIC_CALIBRATION, calibration_payload(cams)), ts)
        for name, c in cams.items():
            self._camera_info[name] = c
            topic = camera_info_topic(name)
            self._add_locked(topic, "foxglove.CameraCalibration", self._encode(topic, camera_info_payload(c, ts)), ts)

    def _flush_locked(self) -> None:
        self._w.flush()
        self._pending_since = None
        if self._flush_failures:  # (the flusher's refusals were logged: say that it ended)
            log.warning("recording %s: flushes again (after %d refused)", self.path, self._flush_failures)
            self._flush_failures = 0

    @staticmethod
    def _flush_loop(ref, stop: threading.Event, period: float) -> None:
        """Close a chunk that has been open for ``chunk_seconds``, also when no more writes come."""
        while not stop.wait(period):
            self = ref()
            if self is None:
                return
            with self._lock:
                if self._closed:
                    return
                if self._pending_since is not None and time.monotonic() - self._pending_since >= self.cfg.chunk_seconds:
                    try:
                        self._flush_locked()
                    except OSError as e:  # reported on the next write / close
                        # (tried again every tick: the first refusal and every 100th are logged,
                        # not 8 a second into a journal on the full disk)
                        self._flush_failures += 1
                        if self._flush_failures == 1:
                            log.error("recording %s: flush failed: %s (retried)", self.path, e)
                        elif self._flush_failures % 100 == 0:
                            log.error("recording %s: %d flushes refused so far, latest: %s", self.path,
                                      self._flush_failures, e)
            del self

    # ------------------------------------------------------------- public
    def write_frame(self, frame: Frame) -> None:
        """The frame as JPEG on ``/<camera>/image`` (+ depth as 16-bit PNG, + the
        camera's calibration when it is new). No-op when ``cfg.frames`` is false."""
        if not self.cfg.frames:
            return
        ok, jpg = cv2.imencode(".jpg", frame.image_bgr, [cv2.IMWRITE_JPEG_QUALITY, self.cfg.jpeg_quality])
        if not ok:
            raise RecordingError(f"cannot JPEG-encode a frame of {frame.camera}")
        ts = frame.timestamp_ns
        cm = frame.camera_model
        if cm is not None and self._camera_info.get(frame.camera) is not cm:
            self._camera_info[frame.camera] = cm
            self._write(camera_info_topic(frame.camera), "foxglove.CameraCalibration",
                        camera_info_payload(cm, ts), ts)
        self._write(image_topic(frame.camera), "foxglove.CompressedImage",
                    {"timestamp": _time(ts), "frame_id": frame.camera, "format": "jpeg", "seq": frame.seq,
                     "data": base64.b64encode(jpg.tobytes()).decode("ascii")}, ts)
        if frame.depth_m is not None:
            mm = np.clip(np.nan_to_num(frame.depth_m * 1000.0, nan=0.0), 0, 65535).astype(np.uint16)
            ok, png = cv2.imencode(".png", mm)
            if ok:
                self._write(depth_topic(frame.camera), "foxglove.CompressedImage",
                            {"timestamp": _time(ts), "frame_id": frame.camera, "format": "png", "seq": frame.seq,
                             "data": base64.b64encode(png.tobytes()).decode("ascii")}, ts)

    def write_calibration(self, cams: dict[str, CameraModel], timestamp_ns: int | None = None) -> None:
        """The rig on ``/calibration`` and each camera on ``/<camera>/calibration``.

        Without ``timestamp_ns`` it takes the recording's time: the latest message's,
        or, before any message, the first message's (it is still written first), so a
        replay's recording stays on the file's clock."""
        with self._lock:
            if self._closed:
                raise RecordingError(f"recording {self.path} is closed")
            if timestamp_ns is None:
                if not self._meta_written and self.start_monotonic_ns is None:
                    self._untimed_calibration = dict(cams)
                    self._camera_info.update(cams)  # frames need not repeat it
                    return
                ts = self._last_ns if self._last_ns is not None else self.start_monotonic_ns
            else:
                ts = int(timestamp_ns)
            self._write_metadata_locked(ts)
            self._write_calibration_locked(cams, ts)

    def write_keypoints(self, kp: Keypoints2p5D) -> None:
        self._write(keypoints_topic(kp.camera), "mocapd.Keypoints2p5D", {
            "kind": "mocapd.keypoints2p5d", "timestamp": _time(kp.timestamp_ns), "timestamp_ns": kp.timestamp_ns,
            "camera": kp.camera, "seq": kp.seq, "uv_px": _arr(kp.uv_px), "rel_depth": _arr(kp.rel_depth),
            "conf": _arr(kp.conf), "world_m": _arr(kp.world_m), "presence": _num(kp.presence)}, kp.timestamp_ns)
        self._write(annotations_topic(kp.camera), "foxglove.ImageAnnotations", annotations_payload(kp),
                    kp.timestamp_ns)
        if kp.mask is not None:  # the person mask, for the offline refinement (A-NeRF)
            m8 = (np.clip(np.nan_to_num(np.asarray(kp.mask, np.float32)), 0.0, 1.0) * 255 + 0.5).astype(np.uint8)
            ok, png = cv2.imencode(".png", m8)
            if not ok:
                raise RecordingError(f"cannot PNG-encode a person mask of {kp.camera}")
            self._write(mask_topic(kp.camera), "foxglove.CompressedImage",
                        {"timestamp": _time(kp.timestamp_ns), "frame_id": kp.camera, "format": "png",
                         "seq": kp.seq, "data": base64.b64encode(png.tobytes()).decode("ascii")}, kp.timestamp_ns)

    def write_keypoints3d(self, kp: Keypoints3D) -> None:
        self._write(TOPIC_KEYPOINTS3D, "mocapd.Keypoints3D", {
            "kind": "mocapd.keypoints3d", "timestamp": _time(kp.timestamp_ns), "timestamp_ns": kp.timestamp_ns,
            "frame": kp.frame, "seq": kp.seq, "xyz_m": _arr(kp.xyz_m), "conf": _arr(kp.conf),
            "cameras": list(kp.cameras), "uv_px": _arr(kp.uv_px), "uv_conf": _arr(kp.uv_conf)}, kp.timestamp_ns)

    def write_pose(self, pose: BodyPose, topic: str = TOPIC_POSE) -> None:
        """The pose on ``topic`` and its joint frames on the matching skeleton topic."""
        self._write(topic, "mocapd.SmplPose", {
            "kind": "mocapd.smpl_pose", "timestamp": _time(pose.timestamp_ns), "timestamp_ns": pose.timestamp_ns,
            "frame": pose.frame, "seq": pose.seq, "tracking": pose.tracking, "pose_aa": _arr(pose.pose_aa),
            "betas": _arr(pose.betas), "trans_m": _arr(pose.trans_m), "scale": _num(pose.scale),
            "joints_m": _arr(pose.joints_m), "keypoints_m": _arr(pose.keypoints_m)}, pose.timestamp_ns)
        if pose.is_finite() and np.isfinite(pose.joints_m).all():
            prefix = "" if topic == TOPIC_POSE else topic.strip("/").replace("/", "_") + "/"
            self._write(skeleton_topic(topic), "foxglove.FrameTransforms", skeleton_payload(pose, prefix),
                        pose.timestamp_ns)

    def flush(self) -> None:
        """Close the open chunk and push it to the file now."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Finish the file (summary, footer). Safe to call twice."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._stop.set()
            try:
                try:  # (the metadata: for a recording without a message)
                    self._write_metadata_locked(time.monotonic_ns())
                    self._w.finish()
                finally:  # a failed close is not retried: the file is closed whatever happened
                    self._f.close()
            except OSError as e:
                raise RecordingError(f"closing {self.path}: {e}") from e

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        if not getattr(self, "_closed", True):
            warnings.warn(f"recording {self.path} was never closed", ResourceWarning, stacklevel=2)
            try:
                self.close()
            except Exception:  # noqa: BLE001 - a finaliser must not raise
                pass


# ------------------------------------------------------------------- reader
@dataclass(frozen=True)
class RecordedMessage:
    topic: str
    schema: str
    log_time_ns: int
    payload: dict


@dataclass
class ScanReport:
    """How a read went: ``complete`` = the footer was reached with nothing damaged on the
    way; ``lost_bytes`` unread at the end plus those of damaged chunks; ``lost_messages``
    whole messages seen in the partial chunk (a lower bound); ``damaged``: the chunks whose
    content did not decode (a CRC mismatch, say) while their record's frame held, skipped so
    that the chunks after them are read; ``error`` names what stopped the read early, or
    the first damage; ``bad_messages``: see :func:`read_recording` (``complete`` is about
    the file's records, not their payloads)."""

    size_bytes: int = 0
    read_bytes: int = 0
    complete: bool = False
    messages: int = 0
    lost_messages: int = 0
    lost_until_ns: int | None = None
    error: str | None = None
    metadata: dict[str, dict] = field(default_factory=dict)
    topics: Counter = field(default_factory=Counter)   # messages per topic, filtered or not
    damaged: list[str] = field(default_factory=list)
    skipped_bytes: int = 0
    #: messages read whole whose payload did not decode, skipped by read_recording:
    #: "<topic> at <log time> s: <why>"
    bad_messages: list[str] = field(default_factory=list)

    @property
    def lost_bytes(self) -> int:
        return self.size_bytes - self.read_bytes + self.skipped_bytes

    @property
    def truncated(self) -> bool:
        """Not read whole: cut short, or with a damaged chunk skipped (``damaged``)."""
        return not self.complete


_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_METADATA = 1, 2, 3, 4, 5, 6, 0x0C
_OP_ATTACHMENT = 0x09


def _partial_chunk_messages(body: bytes) -> tuple[int, int | None]:
    """Whole Message records in the readable start of a cut-off chunk, and its end time."""
    try:
        start, end, _usize, _crc, clen = struct.unpack_from("<QQQII", body, 0)
        off = 32 + clen + 8
        comp = body[32:32 + clen].decode()
        data = body[off:]
        if comp == "zstd":
            import zstandard

            data = zstandard.ZstdDecompressor().decompressobj().decompress(data)
        elif comp:
            return 0, end
    except Exception:  # noqa: BLE001 - best effort on a broken tail
        return 0, None
    n, i = 0, 0
    while i + 9 <= len(data):
        op, ln = struct.unpack_from("<BQ", data, i)
        if i + 9 + ln > len(data):
            break
        n += op == _OP_MESSAGE
        i += 9 + ln
    return n, end


def _chunk_span(body: bytes) -> str:
    """" (messages t0–t1 s)" from a chunk record's own header, "" where it does not read."""
    try:
        start, end = struct.unpack_from("<QQ", body, 0)
    except struct.error:
        return ""
    return f" (messages {start * 1e-9:.3f}–{end * 1e-9:.3f} s)"


def _summary_records(fh, schemas: dict, channels: dict) -> list:
    """The Schema and Channel records of the summary section of the file open as ``fh`` (the
    read's own handle: the path may name another file by now) that a read has not met (by
    id), schemas first; [] when the file has no readable summary. ``fh``'s position is kept."""
    pos = fh.tell()
    try:
        from mcap.reader import make_reader

        fh.seek(0)  # (the reader checks the magic where the stream stands)
        summ = make_reader(fh).get_summary()
    except Exception as e:  # noqa: BLE001 - a cut or damaged footer: nothing to add
        log.debug("%s: no summary to recover channels from (%s)", getattr(fh, "name", "?"), e)
        return []
    finally:
        fh.seek(pos)
    if summ is None:
        return []
    out = [sc for i, sc in sorted(summ.schemas.items()) if i not in schemas]
    return out + [ch for i, ch in sorted(summ.channels.items()) if i not in channels]


class _Scanner:
    def __init__(self, path: str | Path, topics: set[str] | None = None, raw: bool = False):
        self.path = Path(path)
        self.topics = topics
        self.raw = raw  # yield the mcap library's records as they are (iter_records)
        self.report = ScanReport()

    def __iter__(self) -> Iterator[RecordedMessage]:
        from mcap.data_stream import ReadDataStream
        from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
        from mcap.stream_reader import breakup_chunk

        rep = self.report
        try:
            f = open(self.path, "rb")  # noqa: SIM115
        except OSError as e:
            raise RecordingError(f"cannot open recording {self.path}: {e}") from e
        with f:
            f.seek(0, io.SEEK_END)
            rep.size_bytes = f.tell()
            f.seek(0)
            if f.read(8) != MAGIC:
                raise RecordingError(f"{self.path} is not an MCAP file")
            pos = 8
            schemas: dict[int, str] = {}
            channels: dict[int, tuple[str, str]] = {}

            def handle(records) -> Iterator[RecordedMessage]:
                if self.raw:
                    for r in records:
                        if isinstance(r, Channel):
                            channels[r.id] = (r.topic, "")
                        elif isinstance(r, Message):
                            rep.topics[channels.get(r.channel_id, ("?", ""))[0]] += 1
                            rep.messages += 1
                        yield r
                    return
                for r in records:
                    if isinstance(r, Schema):
                        schemas[r.id] = r.name
                    elif isinstance(r, Channel):
                        channels[r.id] = (r.topic, schemas.get(r.schema_id, ""))
                    elif isinstance(r, Message):
                        topic, schema = channels.get(r.channel_id, ("?", ""))
                        rep.topics[topic] += 1
                        if self.topics is not None and topic not in self.topics:
                            rep.messages += 1
                            continue
                        try:
                            payload = json.loads(r.data)
                        except ValueError:
                            payload = {"_raw": r.data}
                        rep.messages += 1
                        yield RecordedMessage(topic, schema, r.log_time, payload)

            while True:
                hdr = f.read(9)
                if len(hdr) < 9:
                    rep.read_bytes = pos
                    rep.error = "file ends without a footer" if not hdr else "file ends inside a record header"
                    return
                op, length = struct.unpack("<BQ", hdr)
                body = f.read(min(length, rep.size_bytes - pos - 9))
                if len(body) < length:
                    rep.read_bytes = pos
                    rep.error = f"file ends inside a record (opcode {op:#x}, {length} bytes)"
                    if op == _OP_CHUNK:
                        rep.lost_messages, rep.lost_until_ns = _partial_chunk_messages(body)
                    return
                stream = ReadDataStream(io.BytesIO(body))
                try:
                    if op == _OP_CHUNK:
                        chunk = Chunk.read(stream)
                        recs = breakup_chunk(chunk, validate_crc=True)
                    elif op == _OP_SCHEMA:
                        recs = [Schema.read(stream)]
                    elif op == _OP_CHANNEL:
                        recs = [Channel.read(stream)]
                    elif op == _OP_MESSAGE:
                        recs = [Message.read(stream, length)]
                    elif op == _OP_METADATA:
                        m = Metadata.read(stream)
                        rep.metadata[m.name] = dict(m.metadata)
                        recs = [m] if self.raw else []
                    elif self.raw and op == _OP_HEADER:
                        recs = [Header.read(stream)]
                    elif self.raw and op == _OP_ATTACHMENT:
                        recs = [Attachment.read(stream)]
                    else:
                        recs = []
                except Exception as e:  # noqa: BLE001 - a corrupt record ends the readable part
                    if op == _OP_CHUNK and pos + 9 + length < rep.size_bytes:
                        # the record's frame held (its length led here): only its content is
                        # bad. Skip it; the next record starts where the length says
                        what = f"damaged chunk at byte {pos}{_chunk_span(body)}: {e}"
                        rep.damaged.append(what)
                        rep.skipped_bytes += 9 + length
                        rep.error = rep.error or what
                        pos += 9 + length
                        if len(rep.damaged) == 1:
                            # the chunk may have carried the first Schema/Channel records of
                            # the channels used after it: take them from the summary section
                            # (every later message would be "?" and filtered out, the take lost)
                            yield from handle(_summary_records(f, schemas, channels))
                        continue
                    rep.read_bytes = pos
                    rep.error = f"corrupt record at byte {pos} (opcode {op:#x}): {e}"
                    return
                yield from handle(recs)
                pos += 9 + length
                if op == _OP_FOOTER:
                    if f.read(8) == MAGIC:
                        rep.read_bytes = pos + 8
                        rep.complete = not rep.damaged
                    else:
                        rep.read_bytes = pos
                        rep.error = "the closing magic is missing"
                    return


def iter_recording(path: str | Path, topics: set[str] | None = None) -> _Scanner:
    """An iterable of :class:`RecordedMessage` in file order (``topics``: only these);
    after iterating, ``.report`` is the :class:`ScanReport`. Tolerates truncation."""
    return _Scanner(path, topics)


def first_frame_sizes(path: str | Path, names: list[str]) -> dict[str, tuple[int, int]]:
    """Each camera's frame size (w, h) in a recording, from its first image alone (what a
    reader of its keypoints needs without decoding every frame; ``read_recording(images=False)``
    has no frames)."""
    sizes: dict[str, tuple[int, int]] = {}
    for m in iter_recording(path, topics={image_topic(n) for n in names}):
        cam = m.topic.strip("/").split("/")[0]
        if cam not in sizes:
            img = decode_image(m.payload)
            sizes[cam] = (int(img.shape[1]), int(img.shape[0]))
            if len(sizes) == len(names):
                break
    return sizes


def iter_records(path: str | Path) -> _Scanner:
    """The file's records as the ``mcap`` library reads them, in file order and
    unparsed: ``Header``, ``Schema``, ``Channel``, ``Message``, ``Metadata`` and
    ``Attachment`` (those of the summary section too: a schema or channel can come
    twice, with its id), for a copy that keeps every byte (payloads, publish times,
    sequence numbers, foreign schemas). Tolerates truncation and damaged chunks as
    :func:`iter_recording` does; after iterating, ``.report`` is the :class:`ScanReport`."""
    return _Scanner(path, raw=True)


# ------------------------------------------------------------- decoding
#: what a message that does not decode raises: not an image, a payload that is not JSON
#: (``{"_raw": ...}``) or not an object, one without the keys its kind has, or a number JSON
#: reads as infinite where an integer belongs (``int(inf)``: a time, an image size)
UNDECODABLE = (RecordingError, KeyError, TypeError, ValueError, AttributeError, OverflowError, IndexError)


def decode_camera_info(name: str, payload: dict) -> CameraModel:
    """A ``foxglove.CameraCalibration`` payload (what the recorder writes on
    ``/<camera>/calibration``) → the camera's intrinsics (no extrinsics: R = I, t = 0); the
    inverse of :func:`camera_info_payload`."""
    from mocapd.calibration.camera import CameraModel

    K = np.asarray(payload["K"], dtype=np.float64).reshape(3, 3)
    return _usable(CameraModel(name, K, np.asarray(payload.get("D") or [0.0] * 5, dtype=np.float64),
                               (int(payload["width"]), int(payload["height"]))))  # fmt: skip


def decode_calibration(payload: dict) -> dict[str, CameraModel]:
    """A ``mocapd.Calibration`` payload → the cameras. ValueError when one of them is not usable
    (see :func:`_usable`)."""
    from mocapd.calibration.camera import CameraModel

    return {c["name"]: _usable(CameraModel(c["name"], _np(c["K"]), _np(c["dist"]), tuple(c["size"]),
                                           _np(c["R"]), _np(c["t"]))) for c in payload["cameras"]}


def _usable(cam: CameraModel) -> CameraModel:
    """``cam`` when its recorded calibration can be used, else ValueError naming the camera and
    what is wrong: the checks a calibration file gets (a null in K reads as NaN; a zero K, a
    zero size, an R that is no rotation). Taken as it was, a NaN or zero K made every 3D
    keypoint NaN, and a NaN R or t ended triangulation in an SVD that did not converge."""
    from mocapd.calibration.formats import camera_problems

    problems = camera_problems(cam)
    if problems:
        raise ValueError(f"camera {cam.name!r}: " + "; ".join(problems))
    return cam


def decode_image(payload: dict, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    buf = np.frombuffer(base64.b64decode(payload["data"]), np.uint8)
    try:
        img = cv2.imdecode(buf, flags)
    except cv2.error:  # empty data: OpenCV asserts rather than returning None
        img = None
    if img is None:
        raise RecordingError("an image message does not decode")
    return img


def decode_depth(payload: dict) -> np.ndarray:
    """A ``/<camera>/depth`` payload (16-bit PNG, millimetres) → metres, one value per pixel.
    RecordingError for a colour PNG (read_recording and replay skip and name it alike)."""
    mm = decode_image(payload, cv2.IMREAD_UNCHANGED)
    if mm.ndim != 2:  # a colour PNG: no depth per pixel
        raise RecordingError(f"a depth image has {mm.shape[2]} channels, not one")
    return mm.astype(np.float32) * 1e-3


def payload_ns(payload: dict, fallback: int) -> int:
    """A message's capture time (its payload's, else ``fallback``). ValueError for one outside
    0 .. 2^63 - 1 ns (the monotonic clock's int64 nanoseconds): a frame time of 2^70 passed on
    overflowed the jump gate's int64 arithmetic, which ended the pipeline's fusion thread, and
    every later frame of that camera was dropped as out of order."""
    if "timestamp_ns" in payload:
        return _ns(payload["timestamp_ns"])
    t = payload.get("timestamp")
    return _ns(int(t["sec"]) * 1_000_000_000 + int(t["nsec"]) if t else fallback)


def _ns(x) -> int:
    """A recorded time as int64 nanoseconds: ValueError (NaN, out of range) or OverflowError
    (infinite) for one that is none (see :func:`payload_ns`)."""
    ns = int(x)
    if not 0 <= ns < 2**63:
        raise ValueError(f"time {ns} ns is out of range (0 to 2^63 - 1 ns)")
    return ns


def decode_keypoints(p: dict) -> Keypoints2p5D:
    from mocapd.fitting.types import Keypoints2p5D

    return Keypoints2p5D(camera=p["camera"], timestamp_ns=_ns(p["timestamp_ns"]), uv_px=_np(p["uv_px"]),
                         rel_depth=_np(p["rel_depth"]), conf=_np(p["conf"]), world_m=_np(p.get("world_m")),
                         presence=_unnum(p.get("presence", 1.0)), seq=int(p.get("seq", 0)))


def decode_keypoints3d(p: dict) -> Keypoints3D:
    from mocapd.fitting.types import Keypoints3D

    cams = tuple(p.get("cameras") or ())
    uv = _np(p.get("uv_px"))
    return Keypoints3D(timestamp_ns=_ns(p["timestamp_ns"]), xyz_m=_np(p["xyz_m"]), conf=_np(p["conf"]),
                       frame=p.get("frame", "world"), cameras=cams,
                       uv_px=uv.reshape(len(cams), -1, 2) if uv is not None else None,
                       uv_conf=_np(p.get("uv_conf")).reshape(len(cams), -1) if uv is not None else None,
                       seq=int(p.get("seq", 0)))


def decode_pose(p: dict) -> BodyPose:
    from mocapd.fitting.types import BodyPose

    return BodyPose(timestamp_ns=_ns(p["timestamp_ns"]), pose_aa=_np(p["pose_aa"]), betas=_np(p["betas"]),
                    trans_m=_np(p["trans_m"]), scale=_unnum(p["scale"]), joints_m=_np(p["joints_m"]),
                    keypoints_m=_np(p["keypoints_m"]), tracking=p.get("tracking", "tracking"),
                    frame=p.get("frame", "world"), seq=int(p.get("seq", 0)))


@dataclass
class Recording:
    """Everything in a recording, decoded. ``frames[camera]`` in time order;
    ``poses[topic]``; ``report`` says whether the file was whole and what was lost."""

    path: Path
    frames: dict[str, list] = field(default_factory=dict)
    keypoints: dict[str, list] = field(default_factory=dict)
    keypoints3d: list = field(default_factory=list)
    poses: dict[str, list] = field(default_factory=dict)
    calibration: dict = field(default_factory=dict)
    topics: Counter = field(default_factory=Counter)
    report: ScanReport = field(default_factory=ScanReport)
    first_ns: int | None = None  # the earliest message time

    @property
    def lost_bytes(self) -> int:
        return self.report.lost_bytes

    @property
    def lost_messages(self) -> int:
        return self.report.lost_messages

    @property
    def complete(self) -> bool:
        return self.report.complete

    @property
    def cameras(self) -> list[str]:
        return sorted(self.frames)

    @property
    def metadata(self) -> dict[str, dict]:
        return self.report.metadata

    @property
    def start_ns(self) -> int | None:
        """The start on the messages' clock (:func:`start_on_message_clock` of the stored
        ``start_monotonic_ns`` and the earliest message)."""
        m = self.report.metadata.get("mocapd", {})
        start = int(m["start_monotonic_ns"]) if "start_monotonic_ns" in m else None
        if start is None or self.first_ns is None:
            return start
        return start_on_message_clock(start, self.first_ns)


def start_on_message_clock(stored_ns: int | None, first_ns: int) -> int:
    """A recording's start on its messages' clock: the stored ``start_monotonic_ns``, unless
    there is none or it lies more than :data:`START_SLACK_NS` after the first message (files
    ``mocapd replay`` wrote with a wall-clock start and file-time messages): then the first
    message's time."""
    if stored_ns is None or stored_ns - first_ns > START_SLACK_NS:
        return int(first_ns)
    return int(stored_ns)


def read_calibration(path: str | Path) -> dict[str, CameraModel]:
    """The first ``/calibration`` of a recording (the recorder writes it first), without
    reading the rest of the file; ``{}`` when there is none. RecordingError when it does not
    decode (see :func:`_decoded_calibration`)."""
    for m in iter_recording(path, topics={TOPIC_CALIBRATION}):
        return _decoded_calibration(path, m)
    return {}


def _decoded_calibration(path, m: RecordedMessage) -> dict[str, CameraModel]:
    """A ``/calibration`` message's cameras, else RecordingError naming the file, the message
    and what is wrong. Not skipped as a bad frame is: without it every frame of the take reads
    as uncalibrated, and what the reader then says ("no calibration") would be untrue."""
    try:
        return decode_calibration(m.payload)
    except UNDECODABLE as e:
        raise RecordingError(f"{path}: the calibration on {m.topic} at {m.log_time_ns * 1e-9:.3f} s "
                             f"does not decode ({_why(m, e)})") from e


def _why(m: RecordedMessage, e: Exception) -> str:
    """What is wrong with a message, in words (a KeyError's text alone is the key)."""
    if isinstance(m.payload, dict) and "_raw" in m.payload:
        return "the payload is not JSON"
    if isinstance(e, KeyError):
        return f"no {e} field"
    return str(e) if isinstance(e, RecordingError) else f"{type(e).__name__}: {e}"


def recording_cameras(path: str | Path) -> list[str]:
    """Sorted camera names (``/<camera>/image`` topics) of a recording: from the
    summary when the file is whole (fast), else by scanning what is readable."""
    topics = recording_topics(path)
    names = {t.strip("/").split("/")[0] for t in topics
             if len(t.strip("/").split("/")) == 2 and t.endswith("/image")}
    return sorted(names)


def recording_topics(path: str | Path) -> list[str]:
    """Every topic of a recording: from the summary when the file is whole (fast), else by
    scanning what is readable."""
    path = Path(path)
    topics: list[str] = []
    try:
        from mcap.reader import make_reader

        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        if summary is not None:
            topics = [c.topic for c in summary.channels.values()]
    except Exception:  # noqa: BLE001 - a cut-off file has no summary: scan it instead
        topics = []
    if not topics:
        scan = iter_recording(path, topics=set())
        for _ in scan:
            pass
        topics = list(scan.report.topics)
    return topics


def _decode_into(rec: Recording, m: RecordedMessage, images: bool, depth: dict, masks: dict) -> None:
    """One message of :func:`read_recording` into ``rec`` (depth and masks into theirs, to
    be put on their frames and keypoints); one of UNDECODABLE when it does not decode."""
    from mocapd.drivers.frame import Frame

    p = m.payload
    parts = m.topic.strip("/").split("/")
    if m.schema == "foxglove.CompressedImage" and len(parts) == 2 and parts[1] == "image":
        if images:
            cam = parts[0]
            img, ns = decode_image(p), payload_ns(p, m.log_time_ns)
            fr = Frame(camera=cam, image_bgr=img, timestamp_ns=ns, seq=int(p.get("seq", 0)),
                       camera_model=rec.calibration.get(cam))
            rec.frames.setdefault(cam, []).append(fr)  # (decoded first: a bad one leaves no empty list)
    elif m.schema == "foxglove.CompressedImage" and len(parts) == 2 and parts[1] == "depth":
        if images:
            depth[(parts[0], payload_ns(p, m.log_time_ns))] = decode_depth(p)
    elif m.schema == "foxglove.CompressedImage" and len(parts) == 2 and parts[1] == "mask":
        if images:
            mk = decode_image(p, cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255.0
            masks[(parts[0], payload_ns(p, m.log_time_ns))] = mk
    elif m.schema == "mocapd.Keypoints2p5D":
        kp = decode_keypoints(p)
        rec.keypoints.setdefault(kp.camera, []).append(kp)
    elif m.schema == "mocapd.Keypoints3D":
        rec.keypoints3d.append(decode_keypoints3d(p))
    elif m.schema == "mocapd.SmplPose":
        pose = decode_pose(p)
        rec.poses.setdefault(m.topic, []).append(pose)


def read_recording(path: str | Path, *, images: bool = True) -> Recording:
    """Read a whole recording (``images=False``: skip decoding frames). Tolerates a
    truncated file: replays up to the last whole chunk; see ``.report``. A message that does
    not decode is skipped and named in ``.report.bad_messages``, with a warning. Raises
    RecordingError when the file is missing or not MCAP, or its calibration does not decode."""
    from mocapd.drivers.frame import Frame

    rec = Recording(Path(path))
    scan = iter_recording(path)
    depth: dict[tuple[str, int], np.ndarray] = {}
    masks: dict[tuple[str, int], np.ndarray] = {}
    bad = scan.report.bad_messages
    for m in scan:
        rec.topics[m.topic] += 1
        rec.first_ns = m.log_time_ns if rec.first_ns is None else min(rec.first_ns, m.log_time_ns)
        if m.topic == TOPIC_CALIBRATION:
            rec.calibration.update(_decoded_calibration(rec.path, m))
            continue
        try:
            _decode_into(rec, m, images, depth, masks)
        except UNDECODABLE as e:
            # one bad message costs that message, as in replay (not the take)
            bad.append(f"{m.topic} at {m.log_time_ns * 1e-9:.3f} s: {_why(m, e)}")
            if len(bad) <= 5:  # (then only the count: a take of bad frames would flood the log)
                log.warning("recording %s: %s; skipped", rec.path, bad[-1])
    if masks:  # back onto their keypoints (same camera, same capture time)
        for cam, kps in rec.keypoints.items():
            for i, kp in enumerate(kps):
                mk = masks.get((cam, kp.timestamp_ns))
                if mk is not None:
                    kps[i] = dataclasses.replace(kp, mask=mk)
    if depth:
        for cam, frames in rec.frames.items():
            for i, fr in enumerate(frames):
                d = depth.get((cam, fr.timestamp_ns))
                if d is None:
                    continue
                if d.shape != fr.image_bgr.shape[:2]:  # no depth per pixel of its frame: named, as in replay
                    h, w = fr.image_bgr.shape[:2]
                    bad.append(f"{depth_topic(cam)} at {fr.timestamp_ns * 1e-9:.3f} s (its frame's time): a "
                               f"{d.shape[1]}x{d.shape[0]} depth image for a {w}x{h} frame")
                    if len(bad) <= 5:
                        log.warning("recording %s: %s; skipped", rec.path, bad[-1])
                    continue
                frames[i] = Frame(fr.camera, fr.image_bgr, fr.timestamp_ns, fr.seq, d, fr.camera_model, fr.meta)
    rec.report = scan.report
    if len(bad) > 5:
        log.warning("recording %s: %d messages did not decode and were skipped", rec.path, len(bad))
    if not rec.report.complete:
        how = f"has {len(rec.report.damaged)} damaged chunk(s)" if rec.report.damaged else "is truncated"
        log.warning("recording %s %s: %s; read %d messages, lost %d bytes (at least %d messages)",
                    rec.path, how, rec.report.error, rec.report.messages, rec.report.lost_bytes,
                    rec.report.lost_messages)  # fmt: skip
    return rec


__all__ = ["START_SLACK_NS", "McapRecorder", "Recording", "RecordedMessage", "ScanReport", "SCHEMAS", "iter_recording",
           "read_recording", "read_calibration", "recording_cameras", "image_topic", "keypoints_topic", "depth_topic",
           "mask_topic", "camera_info_topic"]
